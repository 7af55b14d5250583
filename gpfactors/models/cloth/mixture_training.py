r"""MoCGPDM's training (the cloth paper's Sec. 3.3) as one run over a :class:`MixtureObjective`.

1. *Initialization* (:class:`MixtureTraining`'s constructor). PCA latents (as CGPDM);
   mapping experts from k-means on the observations; dynamics experts by assigning
   whole trajectories to random experts (segments: k-means of the segments' mean
   inputs within the cap — local experts); every expert parameter drawn by
   :class:`~gpfactors.models.cloth.mixture_objective.ExpertFactory`; gates pre-trained
   (step 4).
2. *Expert likelihood optimization* (Eq. 18, :meth:`MixtureTraining.optimize_experts`):
   Adam on every expert's parameters (and on the latent points with
   ``latent_training="joint"``), minimizing the sum of the experts' negative log
   likelihoods.
3. *Gibbs sampling* (Eqs. 5-7, :meth:`MixtureTraining.gibbs`) with
   :class:`gpfactors.inference.GibbsSampler`: one
   :class:`~gpfactors.models.cloth.experts.GPExpertFactor` per expert (incremental
   Cholesky, O(N_max^2) per candidate) plus the prior — for the mapping the
   input-dependent Dirichlet-process prior
   :class:`~gpfactors.models.cloth.gating.GatingPrior` (Eq. 7), for the dynamics the
   plain Dirichlet-process prior over whole trajectories (the paper samples whole
   trajectories "avoiding the gating term") or, with segments, the same gating prior as
   the mapping (over the dynamics inputs). At most ``N_max`` points per expert; a new
   expert opens with probability ``alpha / (n - 1 + alpha)`` times its likelihood;
   emptied experts close.
4. *Gating optimization* (Eq. 19, :meth:`MixtureTraining.fit_gates`): the gating
   lengthscales that maximize the log-probability the gates give the current
   assignments (each point predicted from the other trajectories' points), see
   :func:`~gpfactors.models.cloth.gating.fit_gating_lengthscales`.

:meth:`MixtureTraining.run` repeats steps 2-4 until the loss changes by less than
``tol`` (relative) and the assignments settle (under 5% of mapping points and no
trajectory changed expert; with segments, under 5% of the segments), or ``loops`` is
reached, then fits the experts once more on the final assignment.

Resuming: at the start of the loop and after every loop that does not end it, the run
can record a :class:`LoopRecord` (latent points, experts, assignments, gates, the
random generator's state, the report and the previous loss: everything the rest of
the run depends on; every optimiser starts afresh within a loop).
:meth:`MixtureTraining.from_record` rebuilds the run there, and its :meth:`run` then
makes the same draws and the same numbers as the uninterrupted run. A Ctrl-C raises
:class:`~gpfactors.errors.TrainingInterrupted` with the last record.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import time

import numpy as np
import torch

from gpfactors import executors
from gpfactors.errors import NumericalError, TrainingInterrupted
from gpfactors.inference import DirichletProcessPrior, GibbsSampler
from gpfactors.models.cloth import expert_fits
from gpfactors.models.cloth.assignments import compact_labels, kmeans, local_block_assignment, trajectory_segments
from gpfactors.models.cloth.gating import GatingPrior, fit_gating_lengthscales
from gpfactors.models.cloth.latent_model import pca_latents
from gpfactors.models.cloth.mixture_records import LoopRecord, MoCGPDMReport, copy_report
from gpfactors.models.cloth.mixture_objective import ExpertFactory, MixtureObjective
from gpfactors.models.cloth.trajectory_set import TrajectorySet
from gpfactors.models.gp.training import AdamStage, minimize

__all__ = ["MixtureTraining", "restore_objective", "expert_arrays"]


def expert_arrays(objective: MixtureObjective) -> dict[str, np.ndarray]:
    """``{"map/J/NAME": array, "dyn/J/NAME": array}``: copies of every expert's state dict."""
    arrays = {}
    for kind, experts in (("map", objective.map_experts), ("dyn", objective.dyn_experts)):
        for j, m in enumerate(experts):
            for k, v in m.state_dict().items():
                arrays[f"{kind}/{j}/{k}"] = v.detach().numpy().copy()
    return arrays


def restore_objective(model, data: TrajectorySet, X: np.ndarray, n_experts, z_map, z_dyn,
                      arrays: dict[str, np.ndarray]) -> MixtureObjective:
    """A :class:`MixtureObjective` over ``data`` with latent points ``X: (N, d)``,
    ``n_experts = (mapping, dynamics)`` experts whose state dicts are
    ``arrays["map/J/NAME"]``, ``["dyn/J/NAME"]`` (as :func:`expert_arrays` writes them) and
    assignments ``z_map``, ``z_dyn``; ``model`` supplies ``linear_term`` and ``noise_floor``.
    KeyError where an expert's array is missing."""
    Z, delta = data.dynamics_data(X)
    factory = ExpertFactory(X, data.Yn, Z, delta, model.linear_term, model.noise_floor)
    rng = np.random.default_rng(0)  # the drawn values are overwritten by the saved state
    n_map, n_dyn = (int(n) for n in n_experts)
    experts = {"map": [factory.mapping_expert(rng) for _ in range(n_map)],
               "dyn": [factory.dynamics_expert(rng) for _ in range(n_dyn)]}
    for kind, modules in experts.items():
        for j, m in enumerate(modules):
            state = m.state_dict()
            for k in state:
                state[k] = torch.as_tensor(arrays[f"{kind}/{j}/{k}"], dtype=state[k].dtype)
            m.load_state_dict(state)
    return MixtureObjective(data.Yn, data.V, X, data.prev, data.curr, data.nxt, experts["map"], experts["dyn"],
                            z_map, z_dyn)


class MixtureTraining:
    """One training run of a :class:`~gpfactors.models.cloth.mocgpdm.MoCGPDM` (see the module docstring).

    The constructor is step 1 (initialization, gates pre-trained with ``gating_steps``
    Adam steps); :meth:`run` the loop. ``model`` supplies the options (caps,
    concentrations, ``dyn_segment_length``, initial expert counts, ``seed``,
    ``latent_training``, ``linear_term``, ``noise_floor``); ``data`` is its training set
    (:meth:`MoCGPDM.prepare`); ``MoCGPDM.install`` takes the trained parts.
    ``executor``: see :meth:`use_executor`; ``experts_next``: :meth:`run`'s
    ``(adam_steps, lr)``, so that with an executor its first expert fit runs beside the
    gates' pre-training (no other effect).

    Attributes
    ----------
    data : TrajectorySet
    objective : MixtureObjective
        Latent points, experts and assignments (what the run trains).
    factory : ExpertFactory
        Initial parameters of new experts (from the PCA latents' spreads).
    blocks : list of (b,) int arrays
        The Gibbs blocks of the dynamics triples.
    gate_map : (d,) array, gate_dyn : (2d + r,) array
        The gating lengthscales.
    rng : numpy.random.Generator
        Seeded by ``model.seed``; every random choice of the run draws from it.
    report : MoCGPDMReport
    started : float
        ``time.perf_counter()`` at the start of the run.
    """

    def __init__(self, model, data: TrajectorySet, gating_steps: int = 40, executor=None,
                 experts_next: tuple[int, float] | None = None):
        X, Z = self._structure(model, data, executor)
        rng, factory, blocks = self.rng, self.factory, self.blocks
        N = data.Yn.shape[0]
        # -- initialization: k-means mapping experts; dynamics experts random (whole trajectories) or local (segments)
        k_map = model.map_experts_init or max(1, math.ceil(N / (0.8 * model.max_map_points)))
        z_map = kmeans(data.Yn, k_map, rng, capacity=model.max_map_points)
        z_dyn = np.empty(data.prev.size, dtype=np.int64)
        if model.dyn_segment_length is None:
            per = max(1, model.max_dyn_points // max(b.size for b in blocks))
            k_dyn = model.dyn_experts_init or max(1, math.ceil(len(blocks) / per))
            if k_dyn * per < len(blocks):
                raise ValueError(f"dyn_experts: {k_dyn} experts of {per} trajectories cannot hold {len(blocks)} "
                                 f"trajectories")
            slots = np.tile(np.arange(k_dyn), per)[: len(blocks)]
            block_expert = rng.permutation(slots)
        else:
            # segments: local experts, k-means of each segment's mean standardized input
            k_dyn = model.dyn_experts_init or max(1, math.ceil(data.prev.size / (0.8 * model.max_dyn_points)))
            feats = np.stack([(Z[b] / factory.z_std).mean(0) for b in blocks])
            block_expert = local_block_assignment(feats, np.array([b.size for b in blocks]), k_dyn,
                                                  model.max_dyn_points, rng)
        for k, b in enumerate(blocks):
            z_dyn[b] = block_expert[k]
        _, z_dyn = np.unique(z_dyn, return_inverse=True)
        map_experts = [factory.mapping_expert(rng) for _ in range(int(z_map.max()) + 1)]
        dyn_experts = [factory.dynamics_expert(rng) for _ in range(int(z_dyn.max()) + 1)]
        self.objective = MixtureObjective(data.Yn, data.V, X, data.prev, data.curr, data.nxt, map_experts,
                                          dyn_experts, z_map, z_dyn)
        # gates: pre-train (Sec. 3.3, "Parameter initialization")
        self.gate_map = factory.x_std.copy()
        self.gate_dyn = factory.z_std.copy()
        self.report = MoCGPDMReport()
        # experts_next = (adam_steps, lr) of run(): its first expert fit runs with these gate fits
        self.fit_gates(gating_steps, experts_next=experts_next if model.latent_training == "fixed" else None)

    def _structure(self, model, data: TrajectorySet, executor=None) -> tuple[np.ndarray, np.ndarray]:
        """What a run derives from ``model`` and ``data`` alone: the random generator, the
        expert factory (from the PCA latents' spreads) and the Gibbs blocks; returns the
        PCA latents and their dynamics inputs. ``executor``: see :meth:`use_executor`."""
        self.started = time.perf_counter()
        self.use_executor(executor)
        self.model = model
        self.rng = np.random.default_rng(model.seed)
        self.data = data
        if model.dyn_segment_length is None and model.max_dyn_points < int(data.lengths.max()) - 2:
            raise ValueError(f"max_dyn_points: expected at least one trajectory's {int(data.lengths.max()) - 2} "
                             f"dynamics triples, got {model.max_dyn_points}")
        X = pca_latents(data.Yn, model.latent_dim)
        Z, delta = data.dynamics_data(X)
        self.factory = ExpertFactory(X, data.Yn, Z, delta, model.linear_term, model.noise_floor)
        self.blocks = trajectory_segments(data.triple_trajectory, model.dyn_segment_length)
        self.start_loop, self.prev_loss = 0, None
        return X, Z

    def use_executor(self, executor=None) -> None:
        """Run the expert fits (one task per expert) and the two gate fits of each loop on
        ``executor`` (a :class:`gpfactors.executors.Executor`, or
        :class:`~gpfactors.executors.ExecutorOptions` for one that :meth:`run` closes at its
        end); None: in this process, as one joint fit. The trained model is the same
        either way, bit for bit (:mod:`gpfactors.models.cloth.expert_fits`)."""
        self._owned_executor = False
        self._fits_ahead = None
        if isinstance(executor, executors.ExecutorOptions):
            module = "gpfactors.models.cloth.expert_fits"
            if module not in executor.preload:
                executor = dataclasses.replace(executor, preload=executor.preload + (module,))
            if executor.backend == "process" and executor.start_method is None and \
                    "fork" in multiprocessing.get_all_start_methods():
                # forked workers start at once with torch and the model imported (torch resets
                # its thread pool in a forked child; the workers run one thread)
                executor = dataclasses.replace(executor, start_method="fork")
            executor = executors.make_executor(executor)
            self._owned_executor = True
        elif executor is not None and not isinstance(executor, executors.Executor):
            raise ValueError(f"executor: expected None, an Executor or ExecutorOptions, got {type(executor).__name__}")
        self.executor = executor

    def close_executor(self) -> None:
        """Stop the executor that :meth:`use_executor` made from options (a no-op otherwise)."""
        if self._owned_executor and self.executor is not None:
            self.executor.close()
        self._owned_executor = False

    @classmethod
    def from_record(cls, model, data: TrajectorySet, record: LoopRecord, executor=None) -> "MixtureTraining":
        """The run of ``model`` on ``data`` at ``record`` (made by :meth:`record` of a run of
        the same model and data): :meth:`run` continues it from loop ``record.loop``."""
        self = cls.__new__(cls)
        self._structure(model, data, executor)
        self.rng.bit_generator.state = record.rng_state
        self.objective = restore_objective(model, data, record.X, record.n_experts, record.z_map, record.z_dyn,
                                           record.experts)
        self.gate_map = np.array(record.gate_map, dtype=np.float64)
        self.gate_dyn = np.array(record.gate_dyn, dtype=np.float64)
        self.report = MoCGPDMReport(**record.report)
        self.start_loop = int(record.loop)
        self.prev_loss = None if record.prev_loss is None else float(record.prev_loss)
        return self

    def record(self, loop: int, prev_loss: float | None) -> LoopRecord:
        """A :class:`LoopRecord` of the run before loop ``loop`` (copies)."""
        objective = self.objective
        return LoopRecord(int(loop), None if prev_loss is None else float(prev_loss),
                          self.rng.bit_generator.state, objective.latents(), objective.z_map.copy(),
                          objective.z_dyn.copy(), np.array(self.gate_map), np.array(self.gate_dyn),
                          (len(objective.map_experts), len(objective.dyn_experts)), expert_arrays(objective),
                          copy_report(self.report))

    # ------------------------------------------------------------------------------------
    # the loop
    # ------------------------------------------------------------------------------------
    def run(self, loops: int = 8, adam_steps: int = 100, lr: float = 0.02, gibbs_sweeps: int = 1,
            gating_steps: int = 40, tol: float = 1e-2, progress: bool = False, callback=None,
            checkpoint=None, checkpoint_every: int | None = None) -> MoCGPDMReport:
        """Steps 2-4, at most ``loops`` times: ``adam_steps`` Adam steps (learning rate
        ``lr``) of Eq. 18, ``gibbs_sweeps`` Gibbs sweeps of each mixture and
        ``gating_steps // 2`` (at least 1) Adam steps of Eq. 19; then the final expert
        fit. ``callback(loop, report)`` after each loop; ``progress`` shows a tqdm bar.
        A NumericalError ends the loop (stop reason "numerical: ...", no final fit).

        ``checkpoint(record)``: called with a :class:`LoopRecord` every ``checkpoint_every``
        loops (with ``checkpoint`` given, the run keeps a record at the start and after
        every loop that does not end it). A Ctrl-C (KeyboardInterrupt) raises
        :class:`~gpfactors.errors.TrainingInterrupted` whose ``state`` is the last record
        (None without ``checkpoint``); the run's objective is then in an unfinished
        state. A run made by :meth:`from_record` starts at its record's loop."""
        report = self.report
        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=int(loops), initial=min(self.start_loop, int(loops)), desc="MoCGPDM training", unit="loop")
        report.stop_reason = "max_loops"
        segments = self.model.dyn_segment_length is not None
        prev_loss = self.prev_loss
        latest = None
        if checkpoint is not None:
            latest = self.record(self.start_loop, prev_loss)
        try:
            for loop in range(self.start_loop, int(loops)):
                t_loop = time.perf_counter()
                loss = self.optimize_experts(adam_steps, lr)
                report.losses.append(loss)
                changed_map, changed_dyn = self.gibbs(gibbs_sweeps)
                report.map_changed.append(changed_map)
                report.dyn_changed.append(changed_dyn)
                report.map_sizes.append(np.bincount(self.objective.z_map).tolist())
                report.dyn_sizes.append(np.bincount(self.objective.z_dyn).tolist())
                # the next expert fit runs beside the gate fits unless it trains the latent points
                ahead = (adam_steps, lr) if self.model.latent_training == "fixed" else None
                self.fit_gates(max(1, gating_steps // 2) if gating_steps else 0, experts_next=ahead)
                report.loop_seconds.append(time.perf_counter() - t_loop)
                report.loops = loop + 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss:.6g}", map=len(self.objective.map_experts),
                                    dyn=len(self.objective.dyn_experts))
                if callback is not None:
                    callback(loop, report)
                dyn_settled = changed_dyn < 0.05 if segments else changed_dyn == 0.0
                if (prev_loss is not None and abs(loss - prev_loss) <= tol * max(abs(prev_loss), 1.0)
                        and changed_map < 0.05 and dyn_settled):
                    report.stop_reason = "converged"
                    break
                prev_loss = loss
                if checkpoint is not None and loop + 1 < int(loops):
                    latest = self.record(loop + 1, prev_loss)
                    if checkpoint_every is not None and (loop + 1) % int(checkpoint_every) == 0:
                        checkpoint(latest)
        except NumericalError as exc:
            report.stop_reason = f"numerical: {exc}"
        except KeyboardInterrupt as exc:
            where = "the start" if latest is None or latest.loop == 0 else f"the end of loop {latest.loop}"
            message = "interrupted" + (f"; resumable from {where}" if latest is not None else "")
            raise TrainingInterrupted(message, state=latest) from exc
        finally:
            if bar is not None:
                bar.close()
            if report.stop_reason.startswith("numerical"):
                self.close_executor()
        if not report.stop_reason.startswith("numerical"):  # final expert fit on the final assignment
            try:
                report.losses.append(self.optimize_experts(adam_steps, lr, final=True))
            except KeyboardInterrupt as exc:
                where = "the start" if latest is None or latest.loop == 0 else f"the end of loop {latest.loop}"
                raise TrainingInterrupted("interrupted in the final expert fit"
                                          + (f"; resumable from {where}" if latest is not None else ""),
                                          state=latest) from exc
            finally:
                self.close_executor()
        return report

    # ------------------------------------------------------------------------------------
    # the steps
    # ------------------------------------------------------------------------------------
    def optimize_experts(self, steps: int, lr: float, final: bool = False) -> float:
        """Step 2: ``steps`` Adam steps of Eq. 18 (over X too with ``latent_training``
        "joint", and "staged" in the ``final`` fit) with
        :func:`gpfactors.models.gp.training.minimize`, the loss after the last step
        evaluated too; the objective is left in the best finite state seen, whose loss
        is returned. Numerical trouble (a non-finite loss or gradient, a NumericalError)
        ends the steps; NumericalError if the starting loss is not finite."""
        objective = self.objective
        latent_training = self.model.latent_training
        latents = latent_training == "joint" or (final and latent_training == "staged")
        if self.executor is not None and not latents:
            loss = self._optimize_experts_as_tasks(steps, lr)
            if loss is not None:
                return loss
        params = objective.parameters(latents=latents)
        with torch.no_grad():
            loss0 = float(objective.loss())
        if not math.isfinite(loss0):
            raise NumericalError(f"MoCGPDM expert loss is not finite ({loss0})")
        result = minimize(objective.loss, params, [AdamStage(steps=int(steps), lr=lr, final_evaluation=True)],
                          initial_loss=loss0, name="MoCGPDM expert loss")
        return result.best_loss

    def _optimize_experts_as_tasks(self, steps: int, lr: float) -> float | None:
        """Step 2 as one task per expert on ``self.executor``, or the fits run with the
        last gate fits (:meth:`fit_gates`); None where the joint fit must decide."""
        modules, tasks, names, key = expert_fits.objective_tasks(self.objective, steps, lr)
        ahead, self._fits_ahead = self._fits_ahead, None
        if ahead is not None and ahead[0] == key:
            fits = ahead[1]
        else:
            fits = expert_fits.run_tasks(self.executor, [expert_fits.fit_expert] * len(tasks), tasks, names)
        return expert_fits.combine_fits(modules, fits)

    def gibbs(self, sweeps: int, rng: np.random.Generator | None = None) -> tuple[float, float]:
        """Step 3: ``sweeps`` Gibbs sweeps of the mapping assignment (singletons, gating
        prior) and of the dynamics assignment (blocks: whole trajectories with the DP
        prior, or segments with the gating prior), at the current latent points.
        Returns the changed fractions (dynamics: of blocks). ``rng`` default: the run's."""
        if sweeps == 0:
            return 0.0, 0.0
        rng = self.rng if rng is None else rng
        model, objective, factory, blocks = self.model, self.objective, self.factory, self.blocks
        X = objective.latents()
        Yn = self.data.Yn
        # mapping mixture
        modules = dict(enumerate(objective.map_experts))

        def open_map(label, rng_):
            modules[label] = factory.mapping_expert(rng_)
            return [modules[label].factor(label, X, Yn, f"mapping expert (new {label})")]

        sampler = GibbsSampler(
            X.shape[0], [GatingPrior(X, self.gate_map, model.alpha_map)],
            label_factors={j: [m.factor(j, X, Yn, f"mapping expert {j}")] for j, m in modules.items()},
            open_label=open_map, capacity=model.max_map_points)
        state = sampler.init(objective.z_map, rng)
        z_old = objective.z_map.copy()
        for _ in range(int(sweeps)):
            state, info = sampler.step(rng, state)
        changed_map = float(np.mean(state.z != z_old))
        z_map, map_experts = compact_labels(state.z, modules)
        # dynamics mixture
        Z, delta = self.data.dynamics_data(X)
        dmodules = dict(enumerate(objective.dyn_experts))

        def open_dyn(label, rng_):
            dmodules[label] = factory.dynamics_expert(rng_)
            return [dmodules[label].factor(label, Z, delta, f"dynamics expert (new {label})")]

        # whole trajectories: the plain DP prior (the paper leaves the gating term out);
        # segments: the input-dependent gating prior, which keeps experts local
        prior = (DirichletProcessPrior(model.alpha_dyn) if model.dyn_segment_length is None
                 else GatingPrior(Z, self.gate_dyn, model.alpha_dyn))
        sampler = GibbsSampler(
            Z.shape[0], [prior],
            label_factors={j: [m.factor(j, Z, delta, f"dynamics expert {j}")] for j, m in dmodules.items()},
            open_label=open_dyn, blocks=blocks, capacity=model.max_dyn_points)
        state = sampler.init(objective.z_dyn, rng)
        zd_old = objective.z_dyn.copy()
        for _ in range(int(sweeps)):
            state, info = sampler.step(rng, state)
        changed_dyn = float(np.mean([state.z[b[0]] != zd_old[b[0]] for b in blocks]))
        z_dyn, dyn_experts = compact_labels(state.z, dmodules)
        objective.set_experts(map_experts, dyn_experts, z_map, z_dyn)
        return changed_map, changed_dyn

    def fit_gates(self, steps: int, rng: np.random.Generator | None = None,
                  experts_next: tuple[int, float] | None = None) -> None:
        """Step 4: ``steps`` Adam steps of Eq. 19 for both mixtures' gating lengthscales
        (bounded to 0.02-20 times the inputs' spread), at the current latent points and
        assignments; appends the gate objectives to the report. ``rng`` default: the run's.

        ``experts_next = (steps, lr)``: with an executor, also run the next expert fits
        (step 2 of the next loop, which needs neither the gates nor the generator) in the
        same batch of tasks; :meth:`optimize_experts` takes their results where the
        experts and assignments are still those they were made from."""
        rng = self.rng if rng is None else rng
        X = self.objective.latents()
        Z, _ = self.data.dynamics_data(X)
        x_std = np.maximum(X.std(0), 1e-3)
        z_std = np.maximum(Z.std(0), 1e-3)
        fits = [dict(inputs=X, labels=self.objective.z_map, groups=self.data.point_trajectory,
                     lengthscales=np.clip(self.gate_map, 0.02 * x_std, 20 * x_std), steps=steps,
                     bounds=(0.02 * x_std, 20 * x_std)),
                dict(inputs=Z, labels=self.objective.z_dyn, groups=self.data.triple_trajectory,
                     lengthscales=np.clip(self.gate_dyn, 0.02 * z_std, 20 * z_std), steps=steps,
                     bounds=(0.02 * z_std, 20 * z_std))]
        if self.executor is None:
            (self.gate_map, obj_map), (self.gate_dyn, obj_dyn) = (fit_gating_lengthscales(rng=rng, **f) for f in fits)
        else:  # two tasks, each from the generator state the sequential fits start at
            fns = [expert_fits.fit_gate] * 2
            tasks = expert_fits.gate_tasks(rng, fits)
            names = ["mapping gate fit", "dynamics gate fit"]
            key = None
            if experts_next is not None:
                _, more, more_names, key = expert_fits.objective_tasks(self.objective, *experts_next)
                fns, tasks, names = fns + [expert_fits.fit_expert] * len(more), tasks + more, names + more_names
            results = expert_fits.run_tasks(self.executor, fns, tasks, names)
            (self.gate_map, obj_map), (self.gate_dyn, obj_dyn) = results[:2]
            self._fits_ahead = None if key is None else (key, results[2:])
        self.report.gate_objectives.append((obj_map, obj_dyn))
