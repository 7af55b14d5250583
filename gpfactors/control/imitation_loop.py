r"""The learning loop of dynamic imitation (imitation paper Sec. VI): init, step, driver.

1. Latent action space ``C`` from the demonstrations (PCA, ``ActionSpace``); the human
   motion ``m_t`` is the mean of the (time-normalised) repetitions.
2. Bootstrap trials: action sequences drawn from the beliefs given the human motion
   only, ``B(a_t) = P(a_t | m_1..m_T)`` (the human-only part of the DBN is linear-Gaussian,
   so they are drawn jointly from its exact posterior), mapped to joint targets
   ``C a_t + mean`` and executed open-loop in the humanoid world (in parallel). In the
   closed loop the first of them executes the beliefs' mean instead of a draw
   (``LoopSettings.bootstrap_mean``; the paper draws every one, as the open loop does),
   and the next ``2 d`` the mean offset along each action component
   (``LoopSettings.bootstrap_probes``, ``dbn.kinematic_probes``).
3. After every trial the tuples ``(s_t, a_t) -> s_{t+1}`` join the data set
   (``gpfactors.models.imitation.records``); the GP forward model and the backward GPs
   are refitted (``ForwardModels``) to the tuples of the trials whose actions were
   inferred or drawn (``fit_data``), their hyperparameters re-optimised every
   ``forward_model.reoptimize_every`` fits (else kept), on a random subset once the data
   exceed ``forward_model.max_points``.
4. Constrained trials: inference in the full DBN with the balance evidence b_t = 1 added
   (``gpfactors.models.imitation.planning.infer_actions``: MAP by default, NBP with
   ``inference="nbp"``), execute the actions, add the data, refit, repeat. Closed loop
   (``LoopSettings(mode="closed")``, the default) re-infers the remaining slices from the
   measured state while the trial runs (``gpfactors.control.closed_loop``) and, once a
   trial has balanced for the whole motion, executes that trial's actions again instead
   (``LoopSettings.keep_balanced``, ``kept_trial``); open loop executes the plan as it is
   (the paper's).
5. After the trials (``run_imitation``): the forward model's k-slice prediction error on
   the last trials of their own actions, refitted without them (``forward_model_error``,
   ``held_out_trials``), and the final motion under a fixed set of torso pushes in both
   loop modes (``push_test``).

The parts: settings in ``gpfactors.models.imitation.config`` (``ImitationConfig``), trial
records and data in ``...records``, the GPs in ``...forward_models``, the inference in
``...planning`` and ``...sequence_selection``, the humanoid trials in
``gpfactors.control.imitation_trials``. Their names are importable from here as well.

Same seed, same trial log: every random draw comes from generators seeded by ``seed``
and the trial index; the humanoid trials depend only on (targets, seed).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from gpfactors.control.closed_loop import push_test as run_push_test
from gpfactors.control.closed_loop import run_closed_loop
from gpfactors.control.imitation_trials import execute, kinematic_replay, trial_seed
from gpfactors.models.imitation.action_space import ActionSpace
from gpfactors.models.imitation.config import (ForwardModelSettings, ImitationConfig, LoopSettings, MAPSettings,
                                               NBPSettings, SequenceSelection, TrialSettings, motion_preset)
from gpfactors.models.imitation.dbn import (DYNAMICS_DIM, kinematic_posterior, kinematic_probes,
                                           sample_kinematic_posterior)
from gpfactors.models.imitation.forward_models import ForwardModels, k_slice_errors
from gpfactors.models.imitation.planning import best_trial, infer_actions
from gpfactors.models.imitation.records import (PHASES, TransitionData, TrialRecord, balance_loglik, human_motion,
                                                slice_targets, training_subset, trial_states, trial_transitions)
from gpfactors.models.imitation.sequence_selection import (SelectedSequence, action_candidates,
                                                           select_action_sequence)

__all__ = [
    "ImitationConfig",
    "ImitationResult",
    "ImitationState",
    "TransitionData",
    "TrialRecord",
    "ForwardModels",
    "balance_loglik",
    "human_motion",
    "imitation_init",
    "motion_preset",
    "imitation_step",
    "run_imitation",
    # the parts, importable from here too
    "ForwardModelSettings",
    "LoopSettings",
    "MAPSettings",
    "NBPSettings",
    "PHASES",
    "SelectedSequence",
    "SequenceSelection",
    "TrialSettings",
    "action_candidates",
    "choose_final",
    "execute",
    "fit_data",
    "held_out_error",
    "held_out_trials",
    "infer_actions",
    "kept_trial",
    "kinematic_replay",
    "select_action_sequence",
    "slice_targets",
    "trial_seed",
    "trial_states",
    "trial_transitions",
]


@dataclass
class ImitationState:
    """Everything the loop carries from trial to trial (updated in place by ``imitation_step``).

    config : ImitationConfig; seed : the run's seed; space : ActionSpace (C: (D, d));
    motion : (T_c, D) human motion at control rate; slice_motion : (T, D) human posture
    at the end of each slice; start_pose : (D,) the pose every trial starts from;
    prior_mean : (T, d) kinematic posterior mean; prior_chol : (T d, T d) Cholesky factor
    of its precision; data : TransitionData; models : ForwardModels (None before the
    first fit); start_state : (n,) s_0 measured in the first trial; start_joints : (D,)
    its joint angles; trials, targets, actions : per trial, the TrialRecord, the executed
    joint targets (T_c, D) and the slice actions (T, d); fits : model fits so far;
    fit_failures : hyperparameter fits that failed (they kept the previous ones);
    replan_times : wall time of every closed-loop re-inference so far (s).
    """

    config: ImitationConfig
    seed: int
    space: ActionSpace
    motion: np.ndarray
    slice_motion: np.ndarray
    start_pose: np.ndarray
    prior_mean: np.ndarray
    prior_chol: np.ndarray
    data: TransitionData
    models: ForwardModels | None = None
    start_state: np.ndarray | None = None
    start_joints: np.ndarray | None = None
    trials: list[TrialRecord] = field(default_factory=list)
    targets: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    fits: int = 0
    fit_failures: list[str] = field(default_factory=list)
    replan_times: list[float] = field(default_factory=list)

    @property
    def motion_length(self) -> int:
        return int(self.motion.shape[0])

    @property
    def n_slices(self) -> int:
        return int(self.slice_motion.shape[0])


def imitation_init(demonstrations: Sequence[np.ndarray], config: ImitationConfig = ImitationConfig(),
                   seed: int = 0, start_pose: np.ndarray | None = None) -> ImitationState:
    """The loop's initial state: action space, human motion, kinematic posterior.

    demonstrations: sequence of ``(T_i, 21)`` joint-angle arrays (rad), the repetitions of
    one motion. The motion is truncated to a whole number of slices.
    start_pose: ``(21,)`` pose every trial starts from (default the humanoid's standing pose).
    """
    from gpfactors.sim.humanoid import STANDING_POSE

    if not isinstance(config, ImitationConfig):
        raise ValueError(f"config: expected an ImitationConfig, got {type(config).__name__}")
    space = ActionSpace.fit(demonstrations, config.n_components)
    m = human_motion(demonstrations)
    T = m.shape[0] // config.stride
    if T < 2:
        raise ValueError(f"demonstrations: need at least {2 * config.stride} frames for stride {config.stride}")
    m = m[:T * config.stride]
    slice_m = m[config.stride - 1::config.stride]
    mean, L = kinematic_posterior(space, slice_m, config.noise)
    pose = np.asarray(STANDING_POSE if start_pose is None else start_pose, dtype=np.float64)
    return ImitationState(config=config, seed=int(seed), space=space, motion=m, slice_motion=slice_m,
                          start_pose=pose, prior_mean=mean, prior_chol=L,
                          data=TransitionData.empty(config.n_components + DYNAMICS_DIM, config.n_components))


def _rms(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2))) if len(a) else float("nan")


def _record(state: ImitationState, index: int, phase: str, result, actions, targets, seconds,
            replan_seconds: Sequence[float] = (), kept_from: int | None = None) -> TrialRecord:
    """Add one executed trial to the state: its transitions, its record, targets, actions."""
    cfg = state.config
    T = state.motion_length
    s, a, s1 = trial_transitions(state.space, result, actions, cfg.stride, cfg.forward_model.average_sensors)
    state.data = state.data.add(s, a, s1, index)
    if state.start_state is None:
        state.start_state = trial_states(state.space, result.q[:1], result.d[:1], 1)[0]
        state.start_joints = result.q[0].copy()
    n_ok = min(result.balance_duration, T)
    rec = TrialRecord(
        index=index, phase=phase, balance_duration=int(result.balance_duration),
        balance_loglik=balance_loglik(result.d, cfg.noise.balance, T),
        rms_joint_error=_rms(result.q[1:n_ok + 1], state.motion[:n_ok]),
        rms_command_error=_rms(targets, state.motion), fell=bool(result.fell), fall_cause=result.fall_cause,
        inference_seconds=float(seconds), data_points=len(state.data), replans=len(replan_seconds),
        replan_seconds=float(np.median(replan_seconds)) if len(replan_seconds) else None, kept_from=kept_from)
    state.trials.append(rec)
    state.targets.append(np.asarray(targets))
    state.actions.append(np.asarray(actions))
    return rec


def _slice_settings(state: ImitationState) -> dict:
    """``ForwardModels.fit``'s keywords of the phase input and the local linear mean."""
    fm = state.config.forward_model
    ll = None if fm.local_linear_width is None else (fm.local_linear_width, fm.local_linear_ridge)
    return {"n_slices": state.n_slices, "phase": bool(fm.phase_input), "local_linear": ll}


def fit_data(state: ImitationState, leave_out: Sequence[int] = ()) -> TransitionData:
    """The tuples the GPs are fitted to: those of the trials whose actions were inferred or
    drawn, without the trials ``leave_out`` (indices). The executions of a kept trial's
    actions again (``TrialRecord.kept_from``) stay in ``state.data`` but out of the fits:
    they repeat a trajectory the fit holds already, and with 20 of them one trajectory
    holds more of the data than all the other trials together (the squat: 21 x 21 tuples
    against at most 19 x 21 of the other draws)."""
    drop = [t.index for t in state.trials if t.kept_from is not None] + list(leave_out)
    if not drop:
        return state.data
    return state.data.subset(np.nonzero(~np.isin(state.data.trial, drop))[0])


def _refit(state: ImitationState) -> None:
    """Refit the GPs to ``fit_data`` (a subset once it exceeds ``forward_model.max_points``)."""
    fm = state.config.forward_model
    rng = np.random.default_rng(np.random.SeedSequence([state.seed, 11, len(state.trials)]))
    data = training_subset(fit_data(state), fm.max_points, rng)
    optimise = state.models is None or state.fits % fm.reoptimize_every == 0
    saved = torch.get_num_threads()
    try:
        state.models = ForwardModels.fit(data, state.config.n_components, state.models, optimise,
                                         fm.gp_iterations, fm.separate_dynamics_gps, state.fit_failures,
                                         **_slice_settings(state))
    finally:
        torch.set_num_threads(saved)
    state.fits += 1


def imitation_step(state: ImitationState, progress: Callable[[TrialRecord], None] | None = None):
    """One step of the loop: all bootstrap trials at once (first call), else one constrained
    trial. Returns ``(state, records)`` (the new ``TrialRecord`` s); state is updated in place."""
    cfg = state.config
    done = len(state.trials)
    if done == 0 and cfg.trials.bootstrap > 0:
        rng = np.random.default_rng(np.random.SeedSequence([state.seed, 3]))
        draws = sample_kinematic_posterior(state.prior_mean, state.prior_chol, cfg.trials.bootstrap, rng,
                                           scale=cfg.trials.exploration_scale)
        if cfg.loop.mode == "closed":
            first = 0
            if cfg.loop.bootstrap_mean:
                draws[0] = state.prior_mean  # the beliefs' mode first (LoopSettings.bootstrap_mean)
                first = 1
            if cfg.loop.bootstrap_probes is not None:  # then the star design (LoopSettings.bootstrap_probes)
                probes = kinematic_probes(state.prior_mean, state.prior_chol, cfg.loop.bootstrap_probes)
                n = min(len(probes), len(draws) - first)
                draws[first:first + n] = probes[:n]
        idx = list(range(1, cfg.trials.bootstrap + 1))
        targets, results = execute(state, list(draws), idx)
        recs = []
        for i, a, tg, r in zip(idx, draws, targets, results):
            recs.append(_record(state, i, "bootstrap", r, a, tg, 0.0))
            if progress is not None:
                progress(recs[-1])
        _refit(state)
        return state, recs
    index = done + 1
    rng = np.random.default_rng(np.random.SeedSequence([state.seed, 5, index]))
    if cfg.loop.mode == "closed":
        keep = kept_trial(state)
        if keep is None:
            actions, seconds, _ = infer_actions(state, rng)
        else:
            actions, seconds = state.actions[keep], 0.0
        run = run_closed_loop(state, actions, index, closed=keep is None, rng=rng)
        rec = _record(state, index, "constrained", run.result, run.actions, run.targets, seconds, run.replan_seconds,
                      kept_from=None if keep is None else state.trials[keep].index)
        state.replan_times.extend(run.replan_seconds)
    else:
        actions, seconds, _ = infer_actions(state, rng)
        targets, results = execute(state, [actions], [index])
        rec = _record(state, index, "constrained", results[0], actions, targets[0], seconds)
    _refit(state)
    if progress is not None:
        progress(rec)
    return state, [rec]


# ---- driver ---------------------------------------------------------------------------------
@dataclass
class ImitationResult:
    """The outcome of ``run_imitation``.

    trials : list of TrialRecord; motion_length : T control steps;
    kinematic_replay_duration : balance duration of the human motion replayed as targets;
    kinematic_replay_loglik : its balance log-likelihood;
    first_full_balance_trial : index of the first trial balanced for the whole motion (None);
    final_targets : (T, 21) joint targets of the chosen final motion (the full-balance trial
    with the smallest RMS joint error, else the longest-balanced trial); final_trial : its index;
    variance_explained : of the action space; state : the loop's final ``ImitationState``
    (data, GP models, every trial's actions and targets); forward_model_error :
    ``{"1": e1, "5": e5, "10": e10}`` (``held_out_error``, None where not computed);
    push_test : the ``closed_loop.push_test`` summary (None when skipped).
    """

    trials: list[TrialRecord]
    motion_length: int
    kinematic_replay_duration: int
    kinematic_replay_loglik: float
    first_full_balance_trial: int | None
    final_targets: np.ndarray
    final_trial: int
    variance_explained: float
    n_components: int
    stride: int
    seed: int
    human_motion: np.ndarray
    wall_seconds: float
    state: "ImitationState | None" = None
    forward_model_error: dict | None = None
    push_test: dict | None = None

    def to_dict(self) -> dict:
        """JSON-ready summary (the trial log, no arrays)."""
        inf = [t.inference_seconds for t in self.trials if t.phase == "constrained"]
        con = [t for t in self.trials if t.phase == "constrained"]
        replans = self.state.replan_times if self.state is not None else []
        return {
            "trials": [t.to_dict() for t in self.trials],
            "motion_length": self.motion_length,
            "kinematic_replay_duration": self.kinematic_replay_duration,
            "kinematic_replay_loglik": self.kinematic_replay_loglik,
            "first_full_balance_trial": self.first_full_balance_trial,
            "final_trial": self.final_trial,
            "final_rms_joint_error": next(t.rms_joint_error for t in self.trials if t.index == self.final_trial),
            "variance_explained": self.variance_explained,
            "n_components": self.n_components,
            "stride": self.stride,
            "seed": self.seed,
            "wall_seconds": self.wall_seconds,
            "median_inference_seconds": float(np.median(inf)) if inf else None,
            "inference": self.state.config.inference if self.state is not None else None,
            "loop": self.state.config.loop.mode if self.state is not None else None,
            "constrained_full_balances": sum(t.balance_duration >= self.motion_length for t in con),
            "median_replan_seconds": float(np.median(replans)) if len(replans) else None,
            "forward_model_error": self.forward_model_error,
            "push_test": self.push_test,
        }


def choose_final(state: ImitationState) -> int:
    """Index (into ``state.trials``) of the final motion: the full-balance trial with the smallest
    RMS joint error, else the longest balanced (highest balance log-likelihood on ties)."""
    T = state.motion_length
    full = [i for i, t in enumerate(state.trials) if t.balance_duration >= T]
    if full:
        return min(full, key=lambda i: state.trials[i].rms_joint_error)
    return best_trial(state.trials)


def kept_trial(state: ImitationState) -> int | None:
    """Index (into ``state.trials``) of the trial a closed-loop constrained trial executes
    again (``LoopSettings.keep_balanced``): ``choose_final``'s full-balance trial, None where
    no trial has balanced for the whole motion yet or the setting is off."""
    loop = state.config.loop
    if loop.mode != "closed" or not loop.keep_balanced or not state.trials:
        return None
    k = choose_final(state)
    return k if state.trials[k].balance_duration >= state.motion_length else None


def held_out_trials(state: ImitationState, held_out: int = 5) -> tuple[list[int], list[int]]:
    """``held_out_error``'s split, as trial indices: the held-out trials (the last
    ``held_out`` of those whose actions were inferred or drawn, at most a quarter of them,
    at least one) and the trials that executed their actions again (left out of the fit too)."""
    own = [t for t in state.trials if t.kept_from is None]  # kept trials repeat one of these
    h = max(1, min(int(held_out), len(own) // 4))
    last = [t.index for t in own[-h:]]
    return last, [t.index for t in state.trials if t.kept_from in last]


def held_out_error(state: ImitationState, held_out: int = 5, ks=(1, 5, 10)) -> dict:
    """The forward model's k-slice prediction error (``k_slice_errors``) on the last
    ``held_out`` trials whose actions were inferred or drawn (at most a quarter of those
    trials, at least one), with the GPs refitted to ``fit_data`` without them (so without
    any execution of a kept trial's actions again, ``TrialRecord.kept_from``; the final
    hyperparameters, a training subset of at most ``forward_model.max_points``). Returns
    ``{str(k): rms}``."""
    if state.models is None or len(state.trials) < 2:
        raise ValueError("state: the held-out error needs a fitted model and at least 2 trials")
    last, _ = held_out_trials(state, held_out)
    fm = state.config.forward_model
    rng = np.random.default_rng(np.random.SeedSequence([state.seed, 17]))
    train = training_subset(fit_data(state, last), fm.max_points, rng)
    saved = torch.get_num_threads()
    try:
        models = ForwardModels.fit(train, state.config.n_components, state.models, False, 0,
                                   fm.separate_dynamics_gps, **_slice_settings(state))
    finally:
        torch.set_num_threads(saved)
    return k_slice_errors(models, state.data, last, ks)


def run_imitation(demonstrations: Sequence[np.ndarray], config: ImitationConfig = ImitationConfig(), seed: int = 0,
                  progress: Callable[[TrialRecord], None] | None = None, push_test: int = 0,
                  forward_model_error: bool = True) -> ImitationResult:
    """Run the whole loop (kinematic replay, bootstrap, constrained trials) and summarise it.

    demonstrations: sequence of ``(T_i, 21)`` joint-angle arrays (rad); progress: called
    with each new ``TrialRecord``; push_test: pushes of the final push test (0: none,
    ``gpfactors.control.closed_loop.push_test``); forward_model_error: compute
    ``held_out_error`` (needs at least 2 trials).
    """
    if isinstance(push_test, bool) or int(push_test) != push_test or push_test < 0:
        raise ValueError(f"push_test: expected a non-negative integer, got {push_test!r}")
    t0 = time.perf_counter()
    state = imitation_init(demonstrations, config, seed)
    replay = kinematic_replay(state)
    while len(state.trials) < config.trials.total:
        state, _ = imitation_step(state, progress)
    T = state.motion_length
    first = next((t.index for t in state.trials if t.balance_duration >= T), None)
    k = choose_final(state)
    fm_error = held_out_error(state) if forward_model_error and state.models is not None and \
        len(state.trials) >= 2 else None
    pushes = None
    if push_test > 0 and state.models is not None:
        pushes = run_push_test(state, state.actions[k], state.targets[k], int(push_test))
    return ImitationResult(
        trials=state.trials, motion_length=T, kinematic_replay_duration=int(replay.balance_duration),
        kinematic_replay_loglik=balance_loglik(replay.d, config.noise.balance, T),
        first_full_balance_trial=first, final_targets=state.targets[k], final_trial=state.trials[k].index,
        variance_explained=state.space.variance_explained, n_components=config.n_components,
        stride=config.stride, seed=int(seed), human_motion=state.motion, wall_seconds=time.perf_counter() - t0,
        state=state, forward_model_error=fm_error, push_test=pushes)
