r"""MoCGPDM: mixtures of CGPDM experts (the cloth paper's Secs. 2.2, 3.1-3.3).

One shared latent space ``X: (N, d)`` and two separate mixtures of GP experts over it:

- **mapping** (Eq. 9): expert ``z_map[i]`` explains ``y_i`` from ``x_i`` (RBF-ARD +
  noise kernel, Eqs. 12-13);
- **latent dynamics** (Eq. 10): expert ``z_dyn[m]`` explains the increment
  ``x_{t+1} - x_t`` from ``[x_{t-1}, x_t, u_t]`` (RBF-ARD + linear + noise, Eqs. 14-15);
  the triples move between experts in blocks: by default contiguous segments of 8
  triples of a trajectory (``dyn_segment_length``), or whole trajectories (the paper's
  choice, ``dyn_segment_length=None``; see "Deviation from the paper" below).

The model is made of the same parts as CGPDM (:mod:`gpfactors.models.cloth.latent_model`:
training set, latent points, a mapping and a dynamics predictor), here the two mixtures
(:class:`~gpfactors.models.cloth.mixture_predictor.MixtureGPPredictor`, Eq. 20, with
log-domain gates that fall back to the nearest training input's expert where every
gate underflows — never 0/0). Prediction, the nearest-neighbour latent mapping of new
observations and the factor export are the base's. Training (Sec. 3.3) is
:class:`~gpfactors.models.cloth.mixture_training.MixtureTraining` over the objective of
Eq. 18 (:class:`~gpfactors.models.cloth.mixture_objective.MixtureObjective`); files:
:mod:`gpfactors.models.cloth.model_files`.

Deviation from the paper (the default ``dyn_segment_length=8``): the paper's dynamics
experts hold whole trajectories. Trajectories of one setting overlap in the dynamics
inputs, so whole-trajectory experts cannot be told apart by the gates (every dynamics
expert keeps a non-negligible gate at every query) and an expert of a few
trajectories generalizes poorly to a new swing. Segment experts hold one region of the
input space from many trajectories, so the gates become local and the held-out
rollouts more accurate; segments much longer than 8 are no more local than whole
trajectories. Measurements: BENCHMARKS.md, section cloth_accuracy (segment experts).

Second deviation, at prediction only (the default ``min_gate=0.3``): Eq. 20 sums every
expert. Here an expert whose gate is below 0.3 at the query is left out and the kept
gates renormalized (the largest is always kept), so a step evaluates one or two experts
per mixture instead of most of them: faster, at a bounded change of the prediction.
Measurements (speed and accuracy both ways): BENCHMARKS.md, sections cloth_accuracy and
cloth_scaling (min_gate). ``min_gate=1e-4`` is Eq. 20 to 1e-4 of the gate mass;
:meth:`MoCGPDM.set_min_gate` changes it on a trained model.

Threads: training and prediction are thousands of small matrix operations, for which
multi-threaded BLAS gains nothing and loses to contention on a loaded machine. The
model leaves thread counts alone; callers choose, e.g.
``with gpfactors.models.gp.threads.limited_threads(1): model.fit(...)`` (what
``gpfactors demo``, ``train`` and ``evaluate`` do).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from gpfactors.models.cloth.assignments import (kmeans, local_block_assignment, segment_block_limit,
                                                trajectory_segments)
from gpfactors.models.cloth.latent_model import LatentTrajectoryModel
from gpfactors.models.cloth.mixture_objective import ExpertParameters, MixtureObjective
from gpfactors.models.cloth.mixture_predictor import MixtureGPPredictor
from gpfactors.errors import TrainingInterrupted
from gpfactors.models.cloth.cgpdm_training import check_checkpoint
from gpfactors.models.cloth.mixture_records import MoCGPDMReport, check_loop_settings
from gpfactors.models.cloth.mixture_training import MixtureTraining, restore_objective
from gpfactors.models.cloth.model_files import (FORMAT_VERSION, check_resume_source, load_mocgpdm, read_mocgpdm_checkpoint,
                                                save_mocgpdm, save_mocgpdm_checkpoint)
from gpfactors.models.cloth.trajectory_set import TrajectorySet

__all__ = ["MoCGPDM", "MoCGPDMReport", "ExpertParameters", "kmeans", "trajectory_segments", "local_block_assignment",
           "segment_block_limit", "FORMAT_VERSION"]

DTYPE = torch.float64


def _checked_min_gate(min_gate) -> float:
    """``min_gate`` as a float in [0, 1), else ValueError naming it."""
    if isinstance(min_gate, bool) or not isinstance(min_gate, (int, float, np.floating)) \
            or not 0.0 <= float(min_gate) < 1.0:
        raise ValueError(f"min_gate: expected a number in [0, 1), got {min_gate!r}")
    return float(min_gate)


class MoCGPDM(LatentTrajectoryModel):
    """Mixture of CGPDM experts (see the module docstring).

    Parameters (beyond the shared ``latent_dim``, ``frame``, ``neighbours``,
    ``linear_term``, ``noise_floor`` of :class:`~gpfactors.models.cloth.cgpdm.CGPDM`)
    ----------
    max_map_points, max_dyn_points : int
        ``N_max`` of the mapping and of the dynamics experts (the dynamics cap must hold
        one block: one trajectory's ``T - 2`` triples with ``dyn_segment_length=None``).
        Default 150 and 300. The cost of a training step grows as ``N * N_max^2`` and,
        where the gates are broad, of a predict+var step as ``N * N_max`` (CGPDM:
        ``N^3`` and ``N^2``); a larger dynamics cap lets a whole-trajectory expert hold
        more trajectories (it then generalizes better) at that cost (BENCHMARKS.md,
        sections cloth_accuracy and cloth_scaling).
    alpha_map, alpha_dyn : float
        Dirichlet-process concentrations (0: never open a new expert).
    map_experts, dyn_experts : int or None
        Initial number of experts (default: enough for the data at 80% of the cap for
        the mapping, ``floor(N_max / (T - 2))`` trajectories per dynamics expert).
    seed : int
        Seeds every random choice of training (initial parameters, k-means, Gibbs).
    latent_training : "fixed", "staged" or "joint"
        As CGPDM's: X stays at PCA (default; CGPDM's best for rollouts), is refined
        jointly only in the final expert optimization, or in every loop (Eq. 18 over X,
        the paper's procedure).
    dyn_segment_length : int or None
        Gibbs blocks of the dynamics mixture (default 8, see the module docstring's
        "Deviation from the paper"). None: whole trajectories (the paper's
        blocks, random initial experts, plain Dirichlet-process prior). An int ``L >= 2``:
        contiguous segments of ``L`` dynamics triples of each trajectory (a tail shorter
        than ``ceil(L/2)`` joins the previous segment, :func:`trajectory_segments`), so that
        an expert can hold one region of the input space ``[x_{t-1}, x_t, u_t]`` from many
        trajectories: the initial experts are then local (k-means of the segments' mean
        standardized inputs within the cap, :func:`local_block_assignment`) and the Gibbs
        moves use the input-dependent gating prior (Eqs. 5-7) as the mapping does —
        the paper drops the gating term only for whole trajectories. Segments must fit
        the cap: ``L + ceil(L/2) - 1 <= max_dyn_points``.
    min_gate : float in [0, 1)
        Prediction only: at a query, experts whose gate is below ``min_gate`` are left
        out of Eq. 20 and the other gates renormalized (the largest gate is always kept;
        :class:`~gpfactors.models.cloth.mixture_predictor.MixtureGPPredictor`). 1e-4 is Eq. 20
        to ~1e-4 of the gate mass; larger values evaluate fewer experts per step (faster)
        at a bounded change of the prediction. May be changed on a trained model with
        :meth:`set_min_gate`.

    Attributes (after :meth:`fit` or :meth:`load`)
    ----------
    data : TrajectorySet
    objective : MixtureObjective
        Latent points, experts (``map_modules``, ``dyn_modules``) and assignments
        (``z_map: (N,)``, ``z_dyn: (M,)``), also read through the model.
    gate_map : (d,) array, gate_dyn : (2d + r,) array
        Gating lengthscales.
    X, Z, mapping, dynamics, report
        As CGPDM's; ``mapping`` and ``dynamics`` are MixtureGPPredictor.
    """

    model_type = "mocgpdm"

    def __init__(self, latent_dim: int = 5, frame: str = "auto", neighbours: int = 3, linear_term: bool = True,
                 noise_floor: float = 1e-6, max_map_points: int = 150, max_dyn_points: int = 300,
                 alpha_map: float = 1.0, alpha_dyn: float = 1.0, map_experts: int | None = None,
                 dyn_experts: int | None = None, seed: int = 0, latent_training: str = "fixed",
                 dyn_segment_length: int | None = 8, min_gate: float = 0.3):
        super().__init__(latent_dim=latent_dim, frame=frame, neighbours=neighbours, linear_term=linear_term,
                         noise_floor=noise_floor, latent_training=latent_training)
        for name, v in (("max_map_points", max_map_points), ("max_dyn_points", max_dyn_points)):
            if int(v) != v or v < 2:
                raise ValueError(f"{name}: expected an integer >= 2, got {v}")
        for name, v in (("alpha_map", alpha_map), ("alpha_dyn", alpha_dyn)):
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{name}: expected a finite number >= 0, got {v}")
        if dyn_segment_length is not None:
            if (isinstance(dyn_segment_length, bool) or not isinstance(dyn_segment_length, (int, np.integer))
                    or dyn_segment_length < 2):
                raise ValueError(f"dyn_segment_length: expected None or an integer >= 2, got {dyn_segment_length!r}")
            if segment_block_limit(int(dyn_segment_length)) > max_dyn_points:
                raise ValueError(f"dyn_segment_length: a segment of up to {segment_block_limit(int(dyn_segment_length))} "
                                 f"triples (L = {dyn_segment_length} plus a merged tail) must fit max_dyn_points = "
                                 f"{max_dyn_points}")
        self.dyn_segment_length = None if dyn_segment_length is None else int(dyn_segment_length)
        self.min_gate = _checked_min_gate(min_gate)
        self.max_map_points = int(max_map_points)
        self.max_dyn_points = int(max_dyn_points)
        self.alpha_map = float(alpha_map)
        self.alpha_dyn = float(alpha_dyn)
        self.map_experts_init = map_experts
        self.dyn_experts_init = dyn_experts
        self.seed = int(seed)
        self.objective: MixtureObjective | None = None
        self.gate_map: np.ndarray | None = None
        self.gate_dyn: np.ndarray | None = None
        self.report: MoCGPDMReport | None = None

    def _config(self) -> dict:
        """The constructor's options (what a saved file records)."""
        return {"latent_dim": self.latent_dim, "frame": self.frame_kind, "neighbours": self.neighbours,
                "linear_term": self.linear_term, "noise_floor": self.noise_floor,
                "max_map_points": self.max_map_points, "max_dyn_points": self.max_dyn_points,
                "alpha_map": self.alpha_map, "alpha_dyn": self.alpha_dyn, "map_experts": self.map_experts_init,
                "dyn_experts": self.dyn_experts_init, "seed": self.seed, "latent_training": self.latent_training,
                "dyn_segment_length": self.dyn_segment_length, "min_gate": self.min_gate}

    # -- the objective's experts and assignments, read through the model
    @property
    def map_modules(self) -> list[ExpertParameters]:
        """The mapping experts' parameters (empty before training)."""
        return [] if self.objective is None else self.objective.map_experts

    @property
    def dyn_modules(self) -> list[ExpertParameters]:
        """The dynamics experts' parameters (empty before training)."""
        return [] if self.objective is None else self.objective.dyn_experts

    @property
    def z_map(self) -> np.ndarray:
        """``(N,)``: the mapping expert of every training point."""
        return self.objective.z_map

    @property
    def z_dyn(self) -> np.ndarray:
        """``(M,)``: the dynamics expert of every dynamics triple."""
        return self.objective.z_dyn

    @property
    def n_experts(self) -> tuple[int, int]:
        """(number of mapping experts, number of dynamics experts)."""
        return len(self.map_modules), len(self.dyn_modules)

    # ------------------------------------------------------------------------------------
    # training
    # ------------------------------------------------------------------------------------
    def fit(self, trajectories, loops: int = 8, adam_steps: int = 100, lr: float = 0.02, gibbs_sweeps: int = 1,
            gating_steps: int = 40, tol: float = 1e-2, progress: bool = False, callback=None,
            indices=None, checkpoint=None, checkpoint_every: int | None = None, resume=None,
            executor=None) -> MoCGPDMReport:
        """Train on ``trajectories`` (ClothTrajectory objects or ``(Y (T, D), U (T, c))`` pairs).

        ``loops`` bounds the loop of Sec. 3.3; each loop runs ``adam_steps`` Adam steps
        (learning rate ``lr``) of Eq. 18, ``gibbs_sweeps`` Gibbs sweeps of each mixture and
        ``gating_steps`` Adam steps of Eq. 19 (half as many after the pre-training, which
        starts from scratch); :class:`~gpfactors.models.cloth.mixture_training.MixtureTraining`
        runs it. ``callback(loop, report)`` after each loop; ``progress`` shows a tqdm
        bar; ``indices`` as :meth:`CGPDM.fit`'s. Returns a :class:`MoCGPDMReport`.
        Thread counts are left as they are (see the module docstring).

        Checkpoints at loop boundaries (none by default; the numbers are the same either
        way), as :meth:`CGPDM.fit`'s: ``checkpoint`` is a file, a MoCGPDM file of the
        run before its next loop (stop reason "unfinished") plus the random generator's
        state and the loop count, written atomically every ``checkpoint_every`` loops
        and on a Ctrl-C (then the model is installed as of the last finished loop, its
        stop reason "interrupted", and :class:`~gpfactors.errors.TrainingInterrupted` is
        raised); ``resume`` continues from such a file to the uninterrupted run's end
        (the same trajectories, options and schedule, else ValueError naming what
        differs; :class:`~gpfactors.errors.BadFileError` for a file that is not a MoCGPDM
        checkpoint).

        ``executor``: a :class:`gpfactors.executors.Executor` or
        :class:`~gpfactors.executors.ExecutorOptions` that runs each loop's expert fits and
        gate fits as parallel tasks (:meth:`MixtureTraining.use_executor`): the same model.
        """
        check_loop_settings(loops, adam_steps, gibbs_sweeps, gating_steps)
        check_checkpoint(checkpoint, checkpoint_every, unit="loops")
        schedule = {"loops": int(loops), "adam_steps": int(adam_steps), "lr": float(lr),
                    "gibbs_sweeps": int(gibbs_sweeps), "gating_steps": int(gating_steps), "tol": float(tol)}
        data = self.prepare(trajectories, indices)
        seconds_before = 0.0
        if resume is not None:
            record, seconds_before = self._resumed_record(resume, data, schedule)
            training = MixtureTraining.from_record(self, data, record, executor=executor)
        else:
            training = MixtureTraining(self, data, gating_steps=gating_steps, executor=executor,
                                       experts_next=(adam_steps, lr))

        def write(record):
            record = dataclasses.replace(record, report=dict(
                record.report, seconds=seconds_before + time.perf_counter() - training.started))
            save_mocgpdm_checkpoint(self, data, record, schedule, checkpoint)

        try:
            report = training.run(loops=loops, adam_steps=adam_steps, lr=lr, gibbs_sweeps=gibbs_sweeps,
                                  gating_steps=gating_steps, tol=tol, progress=progress, callback=callback,
                                  checkpoint=write if checkpoint is not None else None,
                                  checkpoint_every=checkpoint_every)
        except TrainingInterrupted as exc:
            record = exc.state
            if record is not None:
                objective = restore_objective(self, data, record.X, record.n_experts, record.z_map, record.z_dyn,
                                              record.experts)
                report = MoCGPDMReport(**dict(record.report, stop_reason="interrupted"))
                report.seconds = seconds_before + time.perf_counter() - training.started
                self.install(data, objective, record.gate_map, record.gate_dyn, report)
                if checkpoint is not None:
                    write(record)
                    exc.checkpoint = Path(checkpoint)
                    exc.message = f"{exc.message}; saved to {str(checkpoint)!r}"
                    exc.args = (exc.message,)
            raise
        self.install(training.data, training.objective, training.gate_map, training.gate_dyn, report)
        report.seconds = seconds_before + time.perf_counter() - training.started
        return report

    def _resumed_record(self, path, data: TrajectorySet, schedule: dict):
        """The loop record of the checkpoint ``path`` and the seconds trained before, after
        checking that it was made by this model's options, ``schedule`` and ``data``."""
        meta, arrays, record = read_mocgpdm_checkpoint(path)
        check_resume_source(path, meta, arrays, self._config(), schedule, data)
        return record, float(record.report.get("seconds", 0.0) or 0.0)

    def install(self, data: TrajectorySet, objective: MixtureObjective, gate_map, gate_dyn,
                report: MoCGPDMReport | None = None) -> None:
        """Take trained parts (those of a :class:`MixtureTraining` run, or of a file): the
        training set, the objective (latent points, experts, assignments), the gating
        lengthscales ``gate_map: (d,)``, ``gate_dyn: (2d + r,)``; builds both mixtures."""
        X = objective.latents()
        Z, delta = data.dynamics_data(X)
        z_map, z_dyn = objective.z_map, objective.z_dyn
        map_experts = [m.predictor(X[z_map == j], data.Yn[z_map == j], name=f"mapping expert {j}")
                       for j, m in enumerate(objective.map_experts)]
        dyn_experts = [m.predictor(Z[z_dyn == j], delta[z_dyn == j], name=f"dynamics expert {j}")
                       for j, m in enumerate(objective.dyn_experts)]
        self.objective = objective
        self.gate_map, self.gate_dyn = gate_map, gate_dyn
        self._set_parts(data, X, MixtureGPPredictor(map_experts, X, z_map, gate_map, min_gate=self.min_gate),
                        MixtureGPPredictor(dyn_experts, Z, z_dyn, gate_dyn, min_gate=self.min_gate))
        self.report = report

    # ------------------------------------------------------------------------------------
    # prediction settings and objective
    # ------------------------------------------------------------------------------------
    def set_min_gate(self, min_gate: float) -> None:
        """Change the prediction-time gate truncation ``min_gate`` (see the class
        docstring) of a trained model; no retraining, the experts are kept."""
        self.min_gate = _checked_min_gate(min_gate)
        for predictor in (self.mapping, self.dynamics):
            if predictor is not None:
                predictor.min_gate = self.min_gate

    def loss(self) -> float:
        """Eq. 18's objective (sum of the experts' NLLs) at the current state."""
        self._require_trained()
        with torch.no_grad():
            return float(self.objective.loss(torch.as_tensor(self.X, dtype=DTYPE)))

    # ------------------------------------------------------------------------------------
    # save / load
    # ------------------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write the model to one ``.npz`` (arrays + JSON metadata,
        :mod:`gpfactors.models.cloth.model_files`); :meth:`load` restores it."""
        self._require_trained()
        return save_mocgpdm(self, path)

    @classmethod
    def load(cls, path) -> "MoCGPDM":
        """Read a model written by :meth:`save` (identical predictions)."""
        return load_mocgpdm(cls, path)

    # ------------------------------------------------------------------------------------
    # deprecated private names
    # ------------------------------------------------------------------------------------
    @property
    def X_param(self) -> torch.Tensor:
        """Deprecated: ``objective.X``."""
        warnings.warn("MoCGPDM.X_param is deprecated; use model.objective.X", DeprecationWarning, stacklevel=2)
        return self.objective.X

    def _expert_loss(self, X, Yt, Vt) -> torch.Tensor:
        """Deprecated: ``objective.loss(X, Yt, Vt)``."""
        warnings.warn("MoCGPDM._expert_loss is deprecated; use model.objective.loss(X, Y, V)", DeprecationWarning,
                      stacklevel=2)
        return self.objective.loss(X, Yt, Vt)

    @property
    def _triple_traj(self) -> np.ndarray:
        """Deprecated: ``data.triple_trajectory``."""
        warnings.warn("MoCGPDM._triple_traj is deprecated; use model.data.triple_trajectory", DeprecationWarning,
                      stacklevel=2)
        return self.data.triple_trajectory
