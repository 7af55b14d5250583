"""The cloth MPC tasks and their figures: *track* and *reach* in a (mismatched) PyBullet cloth.

- *track*: the free lower corners follow those of a reference trajectory, given only
  the reference's node positions (never its controls);
- *reach*: the lower corners go to the reference's final lower-corner positions and
  stay there.

:func:`run_task` runs the controller closed loop in a world whose mass, stiffness and
damping are the model's scaled by ``mismatch`` (:func:`parse_mismatch`), and two
comparisons in the same world: the reference's own controls replayed open loop, and
the *open-loop plan* (the controller run against its own model from the first
observation on, no feedback after it, then executed in the world). Its figures
(the keys of ``gpfactors mpc --json``):

- ``corner_rms_m``: RMS distance (metres) of the executed lower corners to the
  reference's over steps 1 .. T-1 (*track*), or to the target over the last second
  (*reach*); ``replay_corner_rms_m`` and ``open_loop_plan_corner_rms_m`` the same for
  the replay and the open-loop plan; ``open_loop_plan_model_corner_rms_m`` the same for
  the open-loop plan in the model's own world, before it is executed (what the
  controller achieves where the model is exact);
- ``tracking_error`` / ``replay_error``: Eq. 21's per-step relative error (%) of the
  whole executed state against the reference's (*track*: step by step over 1 .. T-1;
  *reach*: against the reference's final state over the last second);
- ``step_ms``: median wall time of one control decision (``step_cpu_ms``: its process
  CPU time, less sensitive to other jobs on the machine; ``plan_cost``: the median cost
  of the solver's plans, in the units of the cost in :mod:`gpfactors.control.cloth_mpc`);
  ``solver``, ``horizon``, ``mismatch``.

:func:`prediction_corner_rms` measures what a model predicts of a trajectory: the RMS
error of its k-step prediction of the lower corners, given the trajectory's own controls.
:func:`controller_episodes` turns the controller's own *track* runs in the model's world
into training trajectories: the corner motions a controller makes, which neither swings
nor waypoint paths show (refitting on them is the benchmark's protocol, BENCHMARKS.md
section cloth_mpc).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from gpfactors.control.cloth_mpc import ModelWorld, MPCController, MPCOptions, SimWorld, run_episode
from gpfactors.control.cloth_mpc_plant import lower_corner_nodes
from gpfactors.errors import NumericalError
from gpfactors.models.cloth.metrics import relative_error
from gpfactors.sim.cloth import ClothParams
from gpfactors.sim.dataset import ClothTrajectory

__all__ = [
    "MISMATCH_KEYS",
    "TASKS",
    "controller_episodes",
    "corner_rms",
    "lower_corners",
    "observed_mask",
    "parse_mismatch",
    "prediction_corner_rms",
    "run_task",
    "world_params",
]

TASKS = ("track", "reach")
MISMATCH_KEYS = ("mass", "stiffness", "damping")


def parse_mismatch(spec) -> dict[str, float]:
    """``"mass=1.3,stiffness=0.7"`` (or a dict) -> ``{"mass": 1.3, "stiffness": 0.7, "damping": 1.0}``.

    ValueError naming ``mismatch`` on an unknown key, a repeated key or a factor that is
    not a positive finite number.
    """
    out = {k: 1.0 for k in MISMATCH_KEYS}
    if spec is None or spec == "":
        return out
    items = spec.items() if isinstance(spec, dict) else [part.partition("=")[::2] for part in str(spec).split(",")]
    seen = set()
    for key, value in items:
        key = str(key).strip()
        if key not in MISMATCH_KEYS:
            raise ValueError(f"mismatch: unknown key {key!r} (known: {', '.join(MISMATCH_KEYS)}; "
                             f"e.g. mass=1.3,stiffness=0.7,damping=1.0)")
        if key in seen:
            raise ValueError(f"mismatch: {key} given twice")
        seen.add(key)
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"mismatch: {key}={value!r} is not a number") from None
        if not (math.isfinite(f) and f > 0):
            raise ValueError(f"mismatch: {key} must be a positive factor, got {value!r}")
        out[key] = f
    return out


#: readings of the resting cloth averaged by the calibration (1/3 s at 30 Hz)
CALIBRATION_READINGS = 10


def world_params(D: int, mismatch: dict, base: ClothParams | None = None) -> ClothParams:
    """The world's cloth: ``base`` (default ``ClothParams()``) with ``3 n^2 = D`` nodes and
    mass, stiffness and damping multiplied by ``mismatch``."""
    n = int(round(math.sqrt(D / 3)))
    if 3 * n * n != D or n < 2:
        raise ValueError(f"reference: {D} state columns are not the 3 n^2 of an n x n cloth")
    base = ClothParams() if base is None else base
    return replace(base, n_side=n, mass=base.mass * mismatch["mass"], stiffness=base.stiffness * mismatch["stiffness"],
                   damping=base.damping * mismatch["damping"])


def lower_corners(states, n_side: int) -> np.ndarray:
    """The free lower corners of ``states: (T, D)`` -> ``(T, 6)``."""
    cols = np.concatenate([np.arange(3 * k, 3 * k + 3) for k in lower_corner_nodes(n_side)])
    return np.asarray(states)[:, cols]


def observed_mask(D: int, nodes=None) -> np.ndarray:
    """Data-frame mask ``(D,)`` of the observed nodes (None: all; ``"lower_edge"``: row 0)."""
    if nodes is None:
        return np.ones(D, bool)
    n = int(round(math.sqrt(D / 3)))
    if isinstance(nodes, str):
        if nodes != "lower_edge":
            raise ValueError(f"observe: expected None or 'lower_edge', got {nodes!r}")
        nodes = range(n)
    mask = np.zeros(D, bool)
    for k in nodes:
        mask[3 * k:3 * k + 3] = True
    return mask


def corner_rms(executed, wanted) -> float:
    """RMS distance (metres) between lower corners ``(T, 6)`` and ``(T, 6)`` (or ``(6,)``)."""
    diff = (np.asarray(executed) - np.asarray(wanted)).reshape(-1, 2, 3)
    return float(np.sqrt((diff ** 2).sum(2).mean()))


def prediction_corner_rms(plant, states, controls, steps=(1, 5, 10)) -> dict[int, float]:
    """How well ``plant`` predicts a trajectory ``states: (T, D)`` (all nodes observed)
    driven by ``controls: (T, 6)``: for each k in ``steps``, the RMS distance (metres) of
    the lower corners predicted k steps ahead to those of ``states``. Every prediction
    starts from the encoded states t-1 and t (:meth:`ClothPlant.encode`, as the controller
    sees them) and rolls the mean forward under the controls of steps t .. t+k-1, for
    every t with t + k < T -> ``{k: rms}``. ValueError naming ``states``, ``controls`` or
    ``steps``."""
    states = np.asarray(states, dtype=np.float64)
    controls = np.asarray(controls, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != plant.D:
        raise ValueError(f"states: expected (T, {plant.D}), got {states.shape}")
    if controls.shape != (states.shape[0], 6):
        raise ValueError(f"controls: expected ({states.shape[0]}, 6), got {controls.shape}")
    T = states.shape[0]
    ks = [int(k) for k in steps]
    if not ks or any(k < 1 or k > T - 2 for k in ks):
        raise ValueError(f"steps: expected integers in 1..{T - 2} (the trajectory has {T} steps), got {list(steps)}")
    n = int(round(math.sqrt(plant.D / 3)))
    X = plant.encode(plant.normalise(states))  # the grasp frame's corner is read from the states
    corners = states[:, 3 * plant.grasp_node:3 * plant.grasp_node + 3] if plant.grasp_node is not None else None
    V = plant.reduce(controls)
    lower = lower_corners(states, n)
    out = {}
    for k in ks:
        t = np.arange(1, T - k)  # predictions from (t-1, t) of steps t+1 .. t+k
        pred = plant.rollout(X[t - 1], X[t], np.stack([V[i:i + k] for i in t]))[:, -1]
        at = t + k
        offsets = plant.corner_offsets(corners[at]) if corners is not None else 0.0
        out[k] = corner_rms(plant.readout(pred) + offsets, lower[at])
    return out


def _figures(task: str, states, ref_states, n_side: int, hz: float):
    lower, ref_lower = lower_corners(states, n_side), lower_corners(ref_states, n_side)
    if task == "track":
        return corner_rms(lower[1:], ref_lower[1:]), float(relative_error(ref_states[1:], states[1:]).mean())
    last = max(1, int(round(hz)))
    tail = states[-last:]
    return (corner_rms(lower[-last:], ref_lower[-1]),
            float(relative_error(np.repeat(ref_states[-1:], tail.shape[0], 0), tail).mean()))


def run_task(plant, reference_states, reference_controls, task: str = "track", options: MPCOptions | None = None,
             mismatch=None, obs_noise: float = 0.0, observe=None, seed: int = 0, open_loop: bool = True,
             base_params: ClothParams | None = None) -> dict:
    """Run ``task`` with ``plant`` against one reference (``reference_states: (T, D)``,
    ``reference_controls: (T, 6)``, used for the replay only) and return the figures
    (module docstring) plus ``"episodes"``: ``{"mpc", "replay", "open_loop_plan"}`` ->
    :class:`~gpfactors.control.cloth_mpc.Episode`. ``observe``: None (all nodes) or
    ``"lower_edge"``; ``obs_noise``: metres. Raises ClothBlowUpError where the cloth
    blows up, NumericalError where a figure is not finite.
    """
    if task not in TASKS:
        raise ValueError(f"task: expected one of {list(TASKS)}, got {task!r}")
    options = MPCOptions() if options is None else options
    ref = np.asarray(reference_states, dtype=np.float64)
    T, D = ref.shape
    if D != plant.D:
        raise ValueError(f"reference: {D} state columns, but the model was trained on {plant.D}")
    if T < 3:
        raise ValueError(f"reference: expected at least 3 steps, got {T}")
    if not (math.isfinite(obs_noise) and obs_noise >= 0):
        raise ValueError(f"obs_noise: expected a number >= 0, got {obs_noise!r}")
    mism = parse_mismatch(mismatch)
    params = world_params(D, mism, base_params)
    n = params.n_side
    ref_lower = lower_corners(ref, n)
    wanted = ref_lower if task == "track" else np.repeat(ref_lower[-1:], T, 0)
    corner_a = ref[0, 3 * params.corner_nodes[0]:3 * params.corner_nodes[0] + 3]
    mask = observed_mask(D, observe)
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    controller = MPCController(plant, options, obs_noise=obs_noise, observed=mask)
    with SimWorld(params, corner_a, context=f"mpc {task}") as world:
        if options.calibrate:  # the cloth at rest, read CALIBRATION_READINGS times (its own noise stream)
            Y0 = world.observe()
            if obs_noise > 0:
                readings = np.random.default_rng([int(seed), 1]).standard_normal((CALIBRATION_READINGS, Y0.size))
                Y0 = Y0 + obs_noise * readings.mean(0)
            controller.calibrate(Y0, ref_lower[0])
        mpc = run_episode(world, T, controller, wanted, noise=obs_noise, rng=rng)
    with SimWorld(params, corner_a, context="replay") as world:
        replay = run_episode(world, T, controls=np.asarray(reference_controls, dtype=np.float64))
    episodes = {"mpc": mpc, "replay": replay}
    out = {}
    out["corner_rms_m"], out["tracking_error"] = _figures(task, mpc.states, ref, n, params.control_hz)
    out["replay_corner_rms_m"], out["replay_error"] = _figures(task, replay.states, ref, n, params.control_hz)
    if open_loop:
        planner = MPCController(plant, options.replace(seed=options.seed + 1), observed=mask)
        with SimWorld(params, corner_a, context="open-loop plan start") as world:
            Y0 = world.observe()
            corners0 = world.corners.copy()
        planner.decide(Y0, corners0, wanted[np.minimum(np.arange(1, options.horizon + 1), T - 1)])
        d0 = planner.d.copy()
        planner.reset()
        planner.d, planner.freeze_disturbance = d0, True
        plan = run_episode(ModelWorld(plant, Y0, corners0), T, planner, wanted)
        with SimWorld(params, corner_a, context="open-loop plan") as world:
            executed = run_episode(world, T, controls=plan.controls)
        episodes["open_loop_plan"] = executed
        out["open_loop_plan_corner_rms_m"] = _figures(task, executed.states, ref, n, params.control_hz)[0]
        out["open_loop_plan_model_corner_rms_m"] = _figures(task, plan.states, ref, n, params.control_hz)[0]
    else:
        out["open_loop_plan_corner_rms_m"] = out["open_loop_plan_model_corner_rms_m"] = None
    out["step_ms"] = float(np.median(mpc.step_ms))
    out["step_cpu_ms"] = float(np.median(mpc.step_cpu_ms))
    out["plan_cost"] = float(np.median(mpc.plan_cost))
    out["solver"] = options.solver
    out["horizon"] = int(options.horizon)
    out["mismatch"] = mism
    for key, value in out.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise NumericalError(f"{key}: not finite ({value}); the controlled cloth left the model's range")
    out["episodes"] = episodes
    return out


def controller_episodes(plant, references, options: MPCOptions | None = None,
                        params: ClothParams | None = None) -> list[ClothTrajectory]:
    """The controller's own motions as training data: each of ``references``
    (``ClothTrajectory``) tracked by the controller (``options``, default ``MPCOptions()``)
    with ``plant`` in the cloth world of ``params`` (default ``ClothParams()``, the world
    the training swings come from: no mismatch), returned as trajectories of the executed
    node positions and the controls the controller chose (the last row zero), one per
    reference and with its index. Refitting a model on its training data plus these puts
    the states and corner motions the controller visits into the data (the loop of
    data aggregation for learned controllers); nothing of a reference but its lower
    corners' path reaches the controller. Raises ClothBlowUpError where a run blows up.
    """
    out = []
    for ref in references:
        r = run_task(plant, ref.states, ref.controls, "track", options, seed=ref.index, open_loop=False,
                     base_params=params)
        ep = r["episodes"]["mpc"]
        out.append(ClothTrajectory(index=int(ref.index), states=ep.states, controls=ep.controls,
                                   source=f"gpfactors.control mpc track episode ({plant.name}) of reference {ref.index}",
                                   meta={"kind": "mpc_episode", "reference_source": ref.source,
                                         "corner_rms_m": r["corner_rms_m"]}))
    return out
