r"""Closed-loop execution of the imitation loop's trials: receding-horizon re-inference.

A constrained trial of ``LoopSettings(mode="closed")`` is executed step by step in this
process (``StepwiseTrial`` on this process's ``gpfactors.sim.trials.shared_world``): its
plan (``infer_actions`` before the trial) is executed slice by slice, and every
``LoopSettings.replan_every`` slices the measured state at the slice boundary -- the joint
angles and the sensed ``d_t`` (gyro, foot pressures, with sensor noise, as the data see
them: ``records.trial_states``) -- conditions the DBN of the remaining slices, whose
actions are inferred again (``planning.replan_actions``: MAP warm-started from the current
plan, NBP with ``inference="nbp"``) before the next slice is executed. The joint targets
of a slice interpolate from the posture of the slice executed last to the new one
(``records.slice_targets``), so an unchanged plan gives the open-loop targets. With
``LoopSettings.replan_gate`` a slice is re-inferred only where its measured state is
unlikely under the forward model's one-step prediction (``innovation`` above
``innovation_threshold``); elsewhere the plan is executed as it is.

``push_test`` executes the final motion with a fixed set of torso pushes (``push_schedule``)
in both modes. A push is a force in the torso frame held for one control step
(``CONTROL_DT`` = 1/30 s) through PyBullet's ``applyExternalForce`` on the real world.

The physics depends only on the joint targets (the noise is the sensors'), so
``StepwiseTrial`` driven by fixed targets reproduces ``gpfactors.sim.trials.run_trial``
for the same seed row for row (``tests/control/test_closed_loop.py``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gpfactors.control.imitation_trials import trial_seed
from gpfactors.models.imitation.planning import replan_actions
from gpfactors.models.imitation.records import trial_states

__all__ = ["PUSH_DIRECTIONS", "PUSH_IMPULSE", "ClosedLoopTrial", "Push", "StepwiseTrial", "innovation",
           "innovation_threshold", "push_schedule", "push_test", "run_closed_loop"]

#: impulse of one push (N s): 1/30 s of 750 N on the torso (the 41 kg robot's centre of
#: mass gets about 0.6 m/s). The learned squat and one-leg motions fall open loop after 5
#: to 9 of the 10 pushes of ``push_schedule(10, 63)`` (BENCHMARKS.md, section imitation);
#: the late ones, in the squat's rise, they survive.
PUSH_IMPULSE = 25.0
#: push directions in the torso frame (x forward, y left), cycled over the pushes
PUSH_DIRECTIONS = ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0))


@dataclass(frozen=True)
class Push:
    """One push: ``force: (3,)`` N in the torso frame during control step ``step``."""

    step: int
    force: tuple

    def to_dict(self) -> dict:
        return {"step": self.step, "force": list(self.force)}


def push_schedule(n: int, motion_length: int, impulse: float = PUSH_IMPULSE) -> list[Push]:
    """The fixed push set: push i (of ``n``) at control step ``round(T (0.2 + 0.6 i / (n - 1)))``
    (0.5 T for a single push), direction ``PUSH_DIRECTIONS[i % 4]`` (forward, backward, left,
    right), ``impulse`` N s over one control step."""
    from gpfactors.sim.humanoid import CONTROL_DT

    if isinstance(n, bool) or int(n) != n or n < 0:
        raise ValueError(f"n: expected a non-negative integer, got {n!r}")
    if not (math.isfinite(impulse) and impulse > 0):
        raise ValueError(f"impulse: expected > 0, got {impulse}")
    T = int(motion_length)
    out = []
    for i in range(int(n)):
        frac = 0.5 if n == 1 else 0.2 + 0.6 * i / (n - 1)
        step = min(T - 1, round(T * frac))
        f = impulse / CONTROL_DT
        out.append(Push(step, tuple(float(f * c) for c in PUSH_DIRECTIONS[i % len(PUSH_DIRECTIONS)])))
    return out


class StepwiseTrial:
    """A trial on a ``HumanoidWorld`` executed one control step at a time (stopped at a fall).

    world : the world (reset here); seed : the sensor-noise seed; noise : a ``SensorNoise``
    or a factor on the default one. ``step(target, force)`` runs one control step; ``q``,
    ``d`` are the measured rows so far ``(R, 21)``, ``(R, 6)`` (row 0 the start state, d
    with sensor noise); ``result()`` is the ``TrialResult``, as ``run_trial`` gives it.
    """

    def __init__(self, world, seed: int, noise=1.0):
        from gpfactors.sim.humanoid import add_sensor_noise
        from gpfactors.sim.humanoid_sensors import SensorNoise

        self._add_noise = add_sensor_noise
        self.noise = noise if isinstance(noise, SensorNoise) else SensorNoise().scaled(float(noise))
        self.world = world
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._readings = []
        self._sensed = []
        self._targets = []
        self.fall_step: int | None = None
        self.fall_cause: str | None = None
        self._append(world.reset())

    def _append(self, reading) -> None:
        self._readings.append(reading)
        self._sensed.append(self._add_noise(reading, self.noise, self._rng, self.world.body_weight))

    @property
    def fallen(self) -> bool:
        return self.fall_step is not None

    @property
    def steps(self) -> int:
        """Control steps executed."""
        return len(self._targets)

    @property
    def q(self) -> np.ndarray:
        return np.stack([r.q for r in self._readings])

    @property
    def d(self) -> np.ndarray:
        return np.stack([s[2] for s in self._sensed])

    def step(self, target: np.ndarray, force=None) -> bool:
        """One control step towards ``target: (21,)`` rad (clipped to the limits), with an
        optional torso ``force: (3,)`` N; returns whether the robot has fallen."""
        if self.fallen:
            raise ValueError("target: the trial has ended with a fall")
        clipped = self.world.clip_targets(np.asarray(target, dtype=np.float64))
        r = self.world.step(clipped, external_force=None if force is None else np.asarray(force, dtype=np.float64))
        self._targets.append((np.asarray(target, dtype=np.float64), clipped))
        self._append(r)
        if r.fall_cause is not None:
            self.fall_step, self.fall_cause = len(self._targets) - 1, r.fall_cause
        return self.fallen

    def result(self, motion_length: int):
        """The ``TrialResult`` of ``motion_length`` commands (``balance_duration`` is it
        when the robot did not fall)."""
        from gpfactors.sim.trials import TrialResult

        given = np.stack([t for t, _ in self._targets]) if self._targets else np.zeros((0, 21))
        clipped = np.stack([c for _, c in self._targets]) if self._targets else np.zeros((0, 21))
        rs = self._readings
        return TrialResult(
            joint_targets=clipped, q=self.q, qdot=np.stack([r.qdot for r in rs]),
            base_pos=np.stack([r.base_pos for r in rs]), base_quat=np.stack([r.base_quat for r in rs]),
            d=self.d, d_true=np.stack([r.d for r in rs]), pressures=np.stack([s[1] for s in self._sensed]),
            pressures_true=np.stack([r.pressures for r in rs]), fell=self.fallen, fall_step=self.fall_step,
            fall_cause=self.fall_cause, balance_duration=motion_length if self.fall_step is None else self.fall_step,
            n_clipped_targets=int(np.sum(np.abs(clipped - given) > 1e-12)), body_weight=self.world.body_weight,
            seed=self.seed, noise=self.noise)


@dataclass
class ClosedLoopTrial:
    """One trial executed by ``run_closed_loop``.

    targets : (T stride, 21) joint targets (the executed ones, then those of the last plan
    for the slices after a fall); actions : (T, d) the executed slice actions (the last
    plan's after a fall); result : the ``TrialResult``; replans : re-inferences;
    replan_seconds : their wall times; plans : the plan after each re-inference (with the
    initial one first).
    """

    targets: np.ndarray
    actions: np.ndarray
    result: object
    replans: int
    replan_seconds: list
    plans: list


def _slice_steps(prev: np.ndarray, post: np.ndarray, stride: int) -> np.ndarray:
    # the arithmetic of records.slice_targets, one slice at a time
    frac = (np.arange(1, stride + 1) / stride)[None, :, None]
    return (prev[None, None] + frac * (post - prev)[None, None]).reshape(stride, -1)


def innovation_threshold(p: float, n: int) -> float:
    """The chi-square quantile ``1 - p`` with ``n`` degrees of freedom: the normalized
    innovation squared of an ``n``-dimensional state exceeds it with probability ``p``
    where the forward model's one-step prediction is right (``LoopSettings.replan_gate``)."""
    from scipy.stats import chi2

    return float(chi2.isf(p, n))


def innovation(models, s_prev: np.ndarray, a_prev: np.ndarray, t_prev: int, s_now: np.ndarray) -> float:
    """Normalized innovation squared ``sum_i (s_i - mu_i)^2 / var_i`` of the measured state
    ``s_now: (n,)`` against the forward model's one-step prediction ``N(mu, var)`` from the
    measured ``s_prev: (n,)`` under the executed action ``a_prev: (d,)`` of slice ``t_prev``."""
    mu, var = models.predict(np.asarray(s_prev, dtype=np.float64)[None], np.asarray(a_prev, dtype=np.float64)[None],
                             t_prev)
    r = np.asarray(s_now, dtype=np.float64) - mu[0]
    nis = float(np.sum(r * r / var[0]))
    if not math.isfinite(nis):
        from gpfactors.errors import NumericalError

        raise NumericalError(f"innovation: the normalized innovation squared of slice {t_prev + 1} is not finite")
    return nis


def run_closed_loop(state, plan: np.ndarray, index: int, closed: bool = True, pushes: Sequence[Push] = (),
                    rng: np.random.Generator | None = None, seed: int | None = None) -> ClosedLoopTrial:
    """Execute the slice actions ``plan: (T, d)`` from ``state.start_pose``, re-inferring the
    remaining slices every ``LoopSettings.replan_every`` slices when ``closed`` (with
    ``LoopSettings.replan_gate``, only at those where the measured state passes the gate).

    state : the loop's ``ImitationState`` (fitted models); index : the trial's index (its
    noise seed ``trial_seed(state.seed, index)`` unless ``seed`` is given); pushes : torso
    pushes (``Push``) by control step; rng : NBP's draws in the re-inferences.
    """
    from gpfactors.sim.trials import shared_world

    cfg = state.config
    space, stride = state.space, cfg.stride
    plan = np.asarray(plan, dtype=np.float64).copy()
    T = plan.shape[0]
    rng = rng if rng is not None else np.random.default_rng(np.random.SeedSequence([state.seed, 9, index]))
    forces = {p.step: p.force for p in pushes}
    trial = StepwiseTrial(shared_world(), trial_seed(state.seed, index) if seed is None else seed,
                          cfg.trials.sensor_noise)
    k = cfg.loop.replan_every
    prev = np.asarray(state.start_pose, dtype=np.float64)
    targets, executed, seconds, plans = [], [], [], [plan.copy()]
    posts = space.decode(plan)      # decoded as a whole, as slice_targets does (bit-identical targets)
    gate = None
    if closed and cfg.loop.replan_gate is not None and state.models is not None:
        gate = innovation_threshold(cfg.loop.replan_gate, state.models.forward.output_dim)
    for t in range(T):
        if closed and t > 0 and t % k == 0 and not trial.fallen:
            s_all = trial_states(space, trial.q, trial.d, stride, cfg.forward_model.average_sensors)
            # with the gate, a measurement the model predicted keeps the plan
            if gate is None or innovation(state.models, s_all[-2], executed[-1], t - 1, s_all[-1]) > gate:
                plan, secs = replan_actions(state, t, s_all[-1], trial.q[-1], executed[-1], plan, rng)
                seconds.append(secs)
                plans.append(plan.copy())
                posts = space.decode(plan)
        post = posts[t]
        steps = _slice_steps(prev, post, stride)
        targets.append(steps)
        executed.append(plan[t].copy())
        prev = post
        if not trial.fallen:
            for j, tg in enumerate(steps):
                if trial.step(tg, forces.get(t * stride + j)):
                    break
    return ClosedLoopTrial(targets=np.concatenate(targets), actions=np.stack(executed), result=trial.result(T * stride),
                           replans=len(seconds), replan_seconds=seconds, plans=plans)


def push_test(state, actions: np.ndarray, targets: np.ndarray, n: int, impulse: float = PUSH_IMPULSE) -> dict:
    """The final motion under the ``n`` pushes of ``push_schedule``, one push per trial, open
    and closed loop (the models as they are; no data added).

    actions : (T, d) the final trial's executed slice actions (the closed loop's start
    plan); targets : (T stride, 21) its joint targets (executed open loop). Push i's trial
    has sensor-noise seed ``trial_seed(state.seed, 1000 + i)`` in both modes.
    Returns ``{"pushes": n, "open_loop_balanced": k1, "closed_loop_balanced": k2,
    "impulse": N s, "schedule": [...], "open_loop_durations": [...],
    "closed_loop_durations": [...]}``.
    """
    from gpfactors.sim.trials import run_trial

    T = state.motion_length
    schedule = push_schedule(n, T, impulse)
    open_d, closed_d = [], []
    for i, p in enumerate(schedule):
        seed = trial_seed(state.seed, 1000 + i)
        r = run_trial(targets, seed=seed, noise=state.config.trials.sensor_noise, stop_on_fall=True,
                      push=(p.step, np.asarray(p.force)))
        open_d.append(int(r.balance_duration))
        c = run_closed_loop(state, actions, 1000 + i, closed=True, pushes=[p], seed=seed,
                            rng=np.random.default_rng(np.random.SeedSequence([state.seed, 13, i])))
        closed_d.append(int(c.result.balance_duration))
    return {"pushes": len(schedule), "open_loop_balanced": sum(x >= T for x in open_d),
            "closed_loop_balanced": sum(x >= T for x in closed_d), "impulse": float(impulse),
            "schedule": [p.to_dict() for p in schedule], "open_loop_durations": open_d,
            "closed_loop_durations": closed_d}
