"""What an NBP run returns: ``Beliefs`` per key with ``NBPDiagnostics``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import gtsam
import numpy as np

from gpfactors.factors.base import key_name
from gpfactors.inference.mixture import GaussianMixture


class NBPDiagnostics(NamedTuple):
    """What an NBP run did.

    iterations : iterations run.
    changes : per iteration, the largest Hellinger distance (in [0, 1]) between a
        variable's moment-matched belief before and after it (inf for the first
        iteration of a loopy schedule, which has no predecessor).
    converged : True when the last change fell below ``tol`` (on a tree: after the one
        exact forward-backward iteration).
    schedule : the schedule used (``"auto"`` resolved).
    tree : whether the graph (without unary factors) is a forest.
    messages : factor-to-variable messages computed.
    seconds : wall-clock time per iteration.
    ess : per message ``(factor index, key)``, the effective sample size
        ``1 / sum_s w_s^2`` of its latest value's normalized component weights (out of
        ``n_particles``; equal weights give n). A message whose ESS is a few percent of
        n is weight-degenerate: its shape rests on a handful of draws.
    fallbacks : how many times a factor message drew one of its other keys from that
        key's fallback density (no other message and no evidence had reached it yet;
        see ``NBPOptions.prior_scale``).
    cliques : ``schedule="bayes_tree"``: one ``bayes_tree.CliqueInfo`` per clique of the
        Bayes tree (keys, dimension, Gaussian or particles, effective sample sizes);
        empty for the other schedules.
    """

    iterations: int
    changes: tuple[float, ...]
    converged: bool
    schedule: str
    tree: bool
    messages: int
    seconds: tuple[float, ...]
    ess: Mapping[tuple[int, int], float] = {}
    fallbacks: int = 0
    cliques: tuple = ()

    def min_ess(self) -> float:
        """The smallest message ESS (inf when no message was computed)."""
        return min(self.ess.values(), default=float("inf"))


class Beliefs(Mapping):
    """Marginal beliefs per key (``beliefs[key]`` is a ``GaussianMixture``; a Pose key's a
    ``ManifoldBelief``) and diagnostics.

    Observed (evidence) keys have no belief. ``diagnostics`` is an ``NBPDiagnostics``;
    ``iterations``, ``changes`` and ``converged`` are shortcuts to it.
    """

    def __init__(self, beliefs: Mapping[int, GaussianMixture], diagnostics: NBPDiagnostics,
                 evidence: Mapping[int, np.ndarray]):
        self._beliefs = dict(beliefs)
        self.diagnostics = diagnostics
        self.evidence = dict(evidence)

    def __getitem__(self, key) -> GaussianMixture:
        key = int(key)
        if key not in self._beliefs:
            what = "an observed (evidence) key" if key in self.evidence else "not a variable of the graph"
            raise KeyError(f"no belief for key {key_name(key)}: {what}")
        return self._beliefs[key]

    def __iter__(self):
        return iter(self._beliefs)

    def __len__(self) -> int:
        return len(self._beliefs)

    @property
    def iterations(self) -> int:
        return self.diagnostics.iterations

    @property
    def changes(self) -> tuple[float, ...]:
        return self.diagnostics.changes

    @property
    def converged(self) -> bool:
        return self.diagnostics.converged

    def modes(self, n_starts: int = 32) -> gtsam.Values:
        """Max-belief estimate ``argmax_x B(x)`` of every key (mean shift), as ``gtsam.Values``."""
        out = gtsam.Values()
        for k, b in self._beliefs.items():
            out.insert(k, b.mode(n_starts=n_starts))
        return out

    def means(self) -> gtsam.Values:
        """Belief mean of every key, as ``gtsam.Values``."""
        out = gtsam.Values()
        for k, b in self._beliefs.items():
            out.insert(k, b.mean())
        return out

    def __repr__(self) -> str:
        d = self.diagnostics
        return (f"Beliefs({len(self)} keys, iterations={d.iterations}, converged={d.converged}, "
                f"schedule={d.schedule!r})")


def gaussian_hellinger(a: GaussianMixture, b: GaussianMixture) -> float:
    """Hellinger distance in [0, 1] between the moment-matched Gaussians of two mixtures."""
    m1, m2 = a.mean(), b.mean()
    s1, s2 = a.covariance(), b.covariance()
    s = 0.5 * (s1 + s2)
    try:
        l1 = np.linalg.slogdet(s1)[1]
        l2 = np.linalg.slogdet(s2)[1]
        ls = np.linalg.slogdet(s)[1]
        dm = m1 - m2
        q = dm @ np.linalg.solve(s, dm)
    except np.linalg.LinAlgError:
        return 1.0
    bc = np.exp(0.25 * l1 + 0.25 * l2 - 0.5 * ls - 0.125 * q)
    return float(np.sqrt(max(0.0, 1.0 - bc)))
