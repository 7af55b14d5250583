"""The records of a MoCGPDM training: what :meth:`MoCGPDM.fit` reports
(:class:`MoCGPDMReport`), the exact restart point of a loop (:class:`LoopRecord`), and the
check of the loop counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LoopRecord", "MoCGPDMReport", "check_loop_settings", "copy_report"]


@dataclass
class MoCGPDMReport:
    """What :meth:`MoCGPDM.fit` returns.

    ``losses``: Eq. 18's objective (sum of expert NLLs) after each expert optimization;
    ``loop_seconds``: wall time of each loop (expert optimization + Gibbs + gating);
    ``map_sizes`` / ``dyn_sizes``: expert sizes after each loop's Gibbs sweep(s);
    ``map_changed`` / ``dyn_changed``: fraction of mapping points / trajectories that
    changed expert in each loop; ``gate_objectives``: (mapping, dynamics) mean
    log-probability of the assignments under the gates after each gating optimization;
    ``seconds`` (over every session of a resumed training); ``loops``; ``stop_reason``
    ("converged", "max_loops" or "numerical: ...", "interrupted" after a Ctrl-C,
    "unfinished" in a checkpoint file).
    """

    losses: list = field(default_factory=list)
    loop_seconds: list = field(default_factory=list)
    map_sizes: list = field(default_factory=list)
    dyn_sizes: list = field(default_factory=list)
    map_changed: list = field(default_factory=list)
    dyn_changed: list = field(default_factory=list)
    gate_objectives: list = field(default_factory=list)
    seconds: float = 0.0
    loops: int = 0
    stop_reason: str = ""

    @property
    def final_loss(self) -> float:
        return float(self.losses[-1]) if self.losses else math.nan

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("losses", "loop_seconds", "map_sizes", "dyn_sizes", "map_changed",
                                              "dyn_changed", "gate_objectives", "seconds", "loops", "stop_reason")}


def check_loop_settings(loops, adam_steps, gibbs_sweeps, gating_steps) -> None:
    """ValueError naming the first of :meth:`MixtureTraining.run`'s counts that is not a
    non-negative integer."""
    for name, v in (("loops", loops), ("adam_steps", adam_steps), ("gibbs_sweeps", gibbs_sweeps),
                    ("gating_steps", gating_steps)):
        if int(v) != v or v < 0:
            raise ValueError(f"{name}: expected a non-negative integer, got {v}")


@dataclass(frozen=True)
class LoopRecord:
    """A point a :class:`MixtureTraining` run restarts from exactly: before loop ``loop``
    (0-based; 0 is the start of :meth:`MixtureTraining.run`).

    ``X: (N, d)`` latent points; ``experts``: :func:`expert_arrays` of both mixtures,
    ``n_experts`` their counts; ``z_map: (N,)``, ``z_dyn: (M,)``; ``gate_map``,
    ``gate_dyn``; ``rng_state``: the run's ``bit_generator.state``; ``report``:
    :meth:`MoCGPDMReport.to_dict` so far; ``prev_loss``: the last loop's loss (None
    before the first).
    """

    loop: int
    prev_loss: float | None
    rng_state: dict
    X: np.ndarray
    z_map: np.ndarray
    z_dyn: np.ndarray
    gate_map: np.ndarray
    gate_dyn: np.ndarray
    n_experts: tuple
    experts: dict
    report: dict


def copy_report(report: MoCGPDMReport) -> dict:
    """A deep copy of ``report.to_dict()`` (lists of numbers, lists of lists)."""
    out = {}
    for k, v in report.to_dict().items():
        out[k] = [list(x) if isinstance(x, (list, tuple)) else x for x in v] if isinstance(v, list) else v
    return out
