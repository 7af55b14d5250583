r"""Inference of a constrained trial's actions in the full DBN (imitation paper Sec. V-VI).

The DBN (``build_imitation_graph``) gets the forward model, the measured start state and
the balance evidence ``b_t = 1``; it is initialised at the best executed plan so far (the
longest balanced trial, the most likely on ties) and its forward model's mean rollout.
Then, by ``ImitationConfig.inference``:

- "map": ``gpfactors.inference.optimize`` (Levenberg-Marquardt) on the DBN, with the
  forward model's predictive variance scaled by ``MAPSettings.variance_scale`` (and, with
  ``MAPSettings.expected_balance``, the balance cost of its unscaled variance); the
  actions are the mode's ``a_t``;
- "nbp": ``gpfactors.inference.nbp``; the actions are the most probable sequence over the
  beliefs' particles (``select_action_sequence``) or each belief's mode
  (``NBPSettings.selection``).

``replan_actions`` is the receding-horizon re-inference of a running trial (closed loop,
``LoopSettings``): the DBN of the remaining slices, conditioned on the measured state and
on the action executed last, warm-started from the current plan.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gpfactors.factors import LinearGaussianFactor
from gpfactors.inference import OptimizeOptions, nbp, optimize
from gpfactors.models.imitation.dbn import ImitationDBN, build_imitation_graph
from gpfactors.models.imitation.predictors import LastEvaluationPredictor, ScaledVariancePredictor
from gpfactors.models.imitation.action_space import ActionSpace
from gpfactors.models.imitation.config import ImitationConfig
from gpfactors.models.imitation.forward_models import ForwardModels
from gpfactors.models.imitation.records import TrialRecord
from gpfactors.models.imitation.sequence_selection import PlanningState, select_action_sequence

__all__ = ["RemainingSlices", "best_trial", "constrained_dbn", "infer_actions", "replan_actions"]


def best_trial(trials: Sequence[TrialRecord]) -> int:
    """Index (into ``trials``) of the longest balanced trial, the highest balance
    log-likelihood on ties (the first of equals)."""
    if not trials:
        raise ValueError("trials: expected at least one TrialRecord")
    return max(range(len(trials)), key=lambda i: (trials[i].balance_duration, trials[i].balance_loglik))


def constrained_dbn(state: PlanningState, initial_actions: np.ndarray) -> ImitationDBN:
    """The full DBN with the balance evidence, started from ``initial_actions: (T, d)`` and
    the forward model's mean rollout of them (MAP: forward variance scaled)."""
    cfg = state.config
    models = state.models
    if models is None or state.start_state is None:
        raise ValueError("state: the constrained DBN needs the fitted forward model (run the bootstrap first)")
    return build_imitation_graph(state.space, state.slice_motion, cfg.noise,
                                 **_dbn_predictors(cfg, models, 0, state.n_slices),
                                 start_joints=state.start_joints, start_dynamics=state.start_state[cfg.n_components:],
                                 balance=True, initial_actions=initial_actions,
                                 initial_states=models.rollout(state.start_state, initial_actions),
                                 action_message=cfg.nbp.action_message, message_tempering=cfg.nbp.tempering,
                                 state_draws=cfg.nbp.state_draws)


def _dbn_predictors(cfg: ImitationConfig, models: ForwardModels, start: int, h: int) -> dict:
    """``build_imitation_graph``'s model arguments for slices ``start..start+h-1``: the
    forward model (MAP: its predictive variance times ``MAPSettings.variance_scale``), the
    backward predictors, the forward inputs fixed per slice and, for MAP with
    ``MAPSettings.expected_balance``, the weight and the unscaled forward model (not for
    NBP, whose messages need factors that sample).

    The forward model is one object for every slice, so that the DBN's dynamics factors
    stack into one batched GP call: the models' own, with the phase input its GP of
    ``[s_t; a_t; phase]`` and ``forward_controls`` the slices' phases ``(h, 1)``; the
    backward predictors are lists of h with the phase input. With the local linear mean
    every predictor is a list of h (``ForwardModels.at``). With the expected balance the
    dynamics and expected-balance factors share one ``LastEvaluationPredictor`` (one
    forward-GP call for both)."""
    controls = None
    if models.phase_slices is None and models.local_linear is None:
        forward, backward_state, backward_action = models.forward, models.backward_state, models.backward_action
    else:
        per = [models.at(start + i) for i in range(h)]
        backward_state, backward_action = [p[1] for p in per], [p[2] for p in per]
        if models.local_linear is None:
            forward = models.forward
            controls = np.stack([models.phase(start + i) for i in range(h)])
        else:
            forward = [p[0] for p in per]
    out = {"backward_state": backward_state, "backward_action": backward_action, "forward_controls": controls}
    if cfg.inference != "map":
        return {**out, "forward": forward}
    if cfg.map.expected_balance > 0:
        forward = (LastEvaluationPredictor(forward) if hasattr(forward, "mean_var")
                   else [LastEvaluationPredictor(f) for f in forward])
        out.update(expected_balance=cfg.map.expected_balance, balance_forward=forward)
    scale = cfg.map.variance_scale
    if hasattr(forward, "mean_var"):
        out["forward"] = ScaledVariancePredictor(forward, scale)
    else:
        out["forward"] = [ScaledVariancePredictor(f, scale) for f in forward]
    return out


def infer_actions(state: PlanningState, rng: np.random.Generator):
    """The actions of the next constrained trial: MAP or NBP in the full DBN with the
    balance evidence (module docstring).

    rng: the draws of NBP (its seed) and of the sequence selection.
    Returns ``(actions (T, d), seconds, dbn)``: the inference's wall time (the DBN's
    construction excluded) and the ``ImitationDBN`` it ran on.
    """
    cfg = state.config
    # start from the best executed plan so far: MAP is local, and this keeps it in the
    # basin of a motion known to work
    prev = state.actions[best_trial(state.trials)]
    dbn = constrained_dbn(state, prev)
    t0 = time.perf_counter()
    if cfg.inference == "map":
        values = optimize(dbn.graph, dbn.initial, OptimizeOptions(max_iterations=cfg.map.max_iterations))
        actions = np.stack([values.atVector(k) for k in dbn.actions])
    else:
        beliefs = nbp(dbn.graph, dbn.initial, n_particles=cfg.nbp.particles, iterations=cfg.nbp.iterations,
                      seed=int(rng.integers(2**31)), ordering=dbn.ordering)
        if cfg.nbp.selection == "sequence":
            sel = cfg.sequence
            actions = select_action_sequence(state, [beliefs[k] for k in dbn.actions], n=sel.candidates,
                                             anchors=[prev] if sel.anchor else (), rounds=sel.rounds, rng=rng,
                                             variance_weight=sel.variance_weight, beam=sel.beam).actions
        else:
            actions = np.stack([beliefs[k].mode() for k in dbn.actions])
    return actions, time.perf_counter() - t0, dbn


@dataclass
class RemainingSlices:
    """A ``PlanningState`` of the slices ``t..t+h-1`` of a running trial: the measured
    ``start_state: (n,)`` and ``start_joints: (D,)`` at slice boundary t, the human postures
    ``slice_motion: (h, D)``, ``first_slice`` = t (the phase input's slice of the first);
    the rest as the loop's state."""

    config: ImitationConfig
    space: ActionSpace
    slice_motion: np.ndarray
    models: ForwardModels | None
    start_state: np.ndarray
    start_joints: np.ndarray
    trials: list
    actions: list
    first_slice: int = 0

    @property
    def n_slices(self) -> int:
        return int(self.slice_motion.shape[0])


def replan_actions(state: PlanningState, t: int, measured_state: np.ndarray, measured_joints: np.ndarray,
                   previous_action: np.ndarray, plan: np.ndarray, rng: np.random.Generator):
    """Re-infer the actions of slices ``t..`` of a running trial from its measured state.

    The DBN of the remaining slices (at most ``LoopSettings.horizon``) with the balance
    evidence: ``S(0)`` is conditioned on ``measured_state: (n,)`` (its d part, sensor model)
    and ``measured_joints: (D,)`` (Eq. 4), ``a_0`` on ``previous_action: (d,)`` (the action
    of slice t-1, Eq. 5); started at ``plan[t:]`` and the forward model's mean rollout of
    it from the measured state. MAP: ``LoopSettings.max_iterations`` Levenberg-Marquardt
    iterations (forward variance scaled as in ``infer_actions``; with
    ``LoopSettings.plan_sigma`` a Gaussian pull of each action towards the plan); NBP: as in
    ``infer_actions``, the current plan as the selection's anchor.

    plan : ``(T, d)`` the current plan; rng : NBP's draws.
    Returns ``(new_plan (T, d), seconds)``: the plan with slices ``t..t+h-1`` replaced, and
    the re-inference's wall time (graph construction included).
    """
    cfg = state.config
    models = state.models
    plan = np.asarray(plan, dtype=np.float64)
    T, d = plan.shape
    if models is None:
        raise ValueError("state: re-inference needs the fitted forward model (run the bootstrap first)")
    if not 0 < t < T:
        raise ValueError(f"t: expected a slice in 1..{T - 1}, got {t}")
    s_t = np.asarray(measured_state, dtype=np.float64)
    if s_t.shape != (models.forward.output_dim,) or not np.all(np.isfinite(s_t)):
        raise ValueError(f"measured_state: expected a finite ({models.forward.output_dim},) state, got {s_t.shape}")
    h = T - t if cfg.loop.horizon is None else min(cfg.loop.horizon, T - t)
    t0 = time.perf_counter()
    init = plan[t:t + h]
    is_map = cfg.inference == "map"
    dbn = build_imitation_graph(state.space, state.slice_motion[t:t + h], cfg.noise,
                                **_dbn_predictors(cfg, models, t, h),
                                start_joints=measured_joints, start_dynamics=s_t[d:], balance=True,
                                initial_actions=init, initial_states=models.rollout(s_t, init, start=t),
                                action_message="backward" if is_map else cfg.nbp.action_message,
                                message_tempering=cfg.nbp.tempering, state_draws=cfg.nbp.state_draws,
                                previous_action=previous_action)
    if is_map:
        if cfg.loop.plan_sigma is not None:
            var = np.full(d, cfg.loop.plan_sigma ** 2)
            for k, a in zip(dbn.actions, init):
                dbn.graph.add(LinearGaussianFactor(k, np.eye(d), var, measured=a))
        values = optimize(dbn.graph, dbn.initial, OptimizeOptions(max_iterations=cfg.loop.max_iterations))
        actions = np.stack([values.atVector(k) for k in dbn.actions])
    else:
        beliefs = nbp(dbn.graph, dbn.initial, n_particles=cfg.nbp.particles, iterations=cfg.nbp.iterations,
                      seed=int(rng.integers(2**31)), ordering=dbn.ordering)
        if cfg.nbp.selection == "sequence":
            sel = cfg.sequence
            view = RemainingSlices(cfg, state.space, state.slice_motion[t:t + h], models, s_t,
                                   np.asarray(measured_joints, dtype=np.float64), state.trials, state.actions,
                                   first_slice=t)
            actions = select_action_sequence(view, [beliefs[k] for k in dbn.actions], n=sel.candidates,
                                             anchors=[init], rounds=sel.rounds, rng=rng,
                                             variance_weight=sel.variance_weight, beam=sel.beam).actions
        else:
            actions = np.stack([beliefs[k].mode() for k in dbn.actions])
    if not np.all(np.isfinite(actions)):
        from gpfactors.errors import NumericalError

        raise NumericalError(f"replan_actions: the re-inferred actions of slices {t}..{t + h - 1} are not finite")
    out = plan.copy()
    out[t:t + h] = actions
    return out, time.perf_counter() - t0
