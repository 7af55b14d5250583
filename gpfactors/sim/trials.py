"""Trials on the humanoid: execute joint targets open-loop, record states and sensors.

This is the "robot" that the imitation loop calls (the paper's open-loop execution of
selected actions, Sec. VI)::

    from gpfactors.sim.trials import run_trial, run_trials
    res = run_trial(joint_targets, seed=3)          # joint_targets: (T, 21) rad
    res.d            # (T+1, 6)  d_t = [g_x, g_y, p_1..p_4], with sensor noise
    res.q            # (T+1, 21) measured joint angles (rad)
    res.balance_duration, res.fell, res.fall_step, res.fall_cause

Time indexing: row 0 of every (T+1, ...) array is the settled standing state before the
first command; row t+1 is the state at the end of control step t, i.e. after
``joint_targets[t]`` was applied for one control period (``CONTROL_DT`` = 1/30 s).
``fall_step`` is the index t of the control step during which the fall was detected
(row t+1 is the first fallen row); ``balance_duration`` is the number of control steps
completed before the fall (``fall_step``), or T when the robot never falls.

Every trial starts from the same settled standing state (restored, not reloaded), and
its sensor noise comes only from its ``seed``, so a result depends only on
(joint_targets, seed, noise, solver_iterations): not on which process runs it, on the
backend (:mod:`gpfactors.executors`: a trial is shipped as its targets, seed and noise)
or the worker count, or on the trials run before it in the same process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from gpfactors import executors
from gpfactors.sim.humanoid import CONTROL_DT, N_JOINTS, STANDING_POSE, HumanoidWorld, add_sensor_noise
from gpfactors.sim.humanoid_sensors import SensorNoise


@dataclass
class TrialResult:
    """One open-loop trial. T = number of commands; R = T+1 rows (fewer if stopped at a fall).

    joint_targets: (T, 21) commanded joint angles (rad), after clipping to the limits
    q: (R, 21) measured joint angles (rad); qdot: (R, 21) joint velocities (rad/s)
    base_pos: (R, 3) torso centre of mass (m); base_quat: (R, 4) torso orientation (x, y, z, w)
    d: (R, 6) sensed d_t = [g_x, g_y (rad/s), p_1..p_4 (body weights)], with noise
    d_true: (R, 6) the same without sensor noise
    pressures: (R, 8) sensed foot pressures (N), with noise, order of
        ``humanoid_sensors.PRESSURE_NAMES``; pressures_true: (R, 8) without noise
    fell: whether a fall was detected; fall_step: control step index of the fall or None
    fall_cause: "contact:<link>", "tilt", "torso_height" or None
    balance_duration: control steps completed before the fall (T if no fall)
    n_clipped_targets: entries of the given targets that were outside the joint limits
    body_weight: N, the normaliser of p_1..p_4; seed: the noise seed
    """

    joint_targets: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    base_pos: np.ndarray
    base_quat: np.ndarray
    d: np.ndarray
    d_true: np.ndarray
    pressures: np.ndarray
    pressures_true: np.ndarray
    fell: bool
    fall_step: int | None
    fall_cause: str | None
    balance_duration: int
    n_clipped_targets: int
    body_weight: float
    seed: int | None
    noise: SensorNoise = field(default_factory=SensorNoise)

    @property
    def motion_length(self) -> int:
        """T, the number of commands in the trial."""
        return int(self.joint_targets.shape[0])

    @property
    def states(self) -> np.ndarray:
        """(R, 27) the paper's full state s_t = [k_t; d_t] with k_t the measured joint angles."""
        return np.concatenate([self.q, self.d], axis=1)

    @property
    def times(self) -> np.ndarray:
        """(R,) time of each row in s."""
        return np.arange(self.q.shape[0]) * CONTROL_DT


_WORLDS: dict[int, HumanoidWorld] = {}


def shared_world(solver_iterations: int = 50) -> HumanoidWorld:
    """This process's reusable world (built on first use, then only reset between trials)."""
    world = _WORLDS.get(solver_iterations)
    if world is None:
        world = _WORLDS[solver_iterations] = HumanoidWorld(solver_iterations=solver_iterations)
    return world


def _as_noise(noise) -> SensorNoise:
    if isinstance(noise, SensorNoise):
        return noise
    return SensorNoise().scaled(float(noise))


def check_joint_targets(joint_targets, name: str = "joint_targets") -> np.ndarray:
    """joint_targets as a float64 (T, 21) array; ValueError naming ``name`` otherwise."""
    arr = np.asarray(joint_targets, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != N_JOINTS or arr.shape[0] < 1:
        raise ValueError(f"{name}: expected shape (T, {N_JOINTS}) joint angles in rad with T >= 1, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf")
    return arr


def run_trial(joint_targets, seed: int | None = 0, noise=1.0, stop_on_fall: bool = False,
              world: HumanoidWorld | None = None, solver_iterations: int = 50,
              push: tuple[int, np.ndarray] | None = None) -> TrialResult:
    """Execute ``joint_targets`` open-loop from the standing state and record everything.

    joint_targets: (T, 21) joint angles in rad (``humanoid.JOINT_NAMES`` order), one per
        control step; clipped to the joint limits.
    seed: seed of the sensor noise (None: fresh entropy, not reproducible).
    noise: a ``SensorNoise`` or a factor on the default one (0: noise-free sensors).
    stop_on_fall: stop simulating at the fall; the arrays then have fall_step + 2 rows.
    world: the world to use (default: this process's shared world).
    push: optional (step, force (3,) N in the torso frame) applied during that step.
    Returns a ``TrialResult``.
    """
    targets = check_joint_targets(joint_targets)
    noise = _as_noise(noise)
    world = world or shared_world(solver_iterations)
    rng = np.random.default_rng(seed)
    clipped = world.clip_targets(targets)
    n_clipped = int(np.sum(np.abs(clipped - targets) > 1e-12))
    T = targets.shape[0]
    readings = [world.reset()]
    fall_step = None
    fall_cause = None
    for t in range(T):
        force = None
        if push is not None and push[0] == t:
            force = np.asarray(push[1], dtype=np.float64)
        r = world.step(clipped[t], external_force=force)
        readings.append(r)
        if fall_step is None and r.fall_cause is not None:
            fall_step, fall_cause = t, r.fall_cause
            if stop_on_fall:
                break
    sensed = [add_sensor_noise(r, noise, rng, world.body_weight) for r in readings]
    return TrialResult(
        joint_targets=clipped,
        q=np.stack([r.q for r in readings]),
        qdot=np.stack([r.qdot for r in readings]),
        base_pos=np.stack([r.base_pos for r in readings]),
        base_quat=np.stack([r.base_quat for r in readings]),
        d=np.stack([s[2] for s in sensed]),
        d_true=np.stack([r.d for r in readings]),
        pressures=np.stack([s[1] for s in sensed]),
        pressures_true=np.stack([r.pressures for r in readings]),
        fell=fall_step is not None,
        fall_step=fall_step,
        fall_cause=fall_cause,
        balance_duration=T if fall_step is None else fall_step,
        n_clipped_targets=n_clipped,
        body_weight=world.body_weight,
        seed=seed,
        noise=noise,
    )


def standing_targets(T: int) -> np.ndarray:
    """(T, 21) the standing pose held for T control steps."""
    return np.tile(STANDING_POSE, (T, 1))


def _worker_init():
    # a forked child inherits the parent's world objects but not a usable connection
    _WORLDS.clear()


def _worker_trial(args):
    targets, seed, noise, stop_on_fall, solver_iterations = args
    return run_trial(targets, seed=seed, noise=noise, stop_on_fall=stop_on_fall, solver_iterations=solver_iterations)


def trial_options(workers: int | None = None, mp_context: str | None = None, backend: str = "process",
                  ray_address: str | None = None) -> executors.ExecutorOptions:
    """Executor options for humanoid trials (:mod:`gpfactors.executors`): ``workers``
    processes (default: #CPUs), started by ``mp_context`` (default "fork" where available:
    needs no ``if __name__ == "__main__"`` guard; else "spawn"), each building its own world
    once; or the ``"serial"`` / ``"ray"`` backend."""
    executors.check_backend(backend)
    if backend == "process":
        import multiprocessing

        workers = int(workers or os.cpu_count() or 1)
        if workers < 1:
            raise ValueError(f"workers: expected >= 1, got {workers}")
        if mp_context is None:
            mp_context = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    return executors.ExecutorOptions(backend=backend, workers=workers, ray_address=ray_address,
                                     start_method=mp_context if backend == "process" else None,
                                     preload=(__name__,), initializer=_worker_init)


class TrialPool:
    """Workers that keep their worlds between calls (for an imitation loop that runs a
    batch of trials per iteration). Use as a context manager or ``close()`` it.

    workers: number of processes (default: #CPUs; with ``backend="ray"``: the most trials
    in flight); mp_context: start method (default "fork" where available: needs no
    ``if __name__ == "__main__"`` guard; else "spawn"); backend: "process" (default),
    "serial" or "ray" (``ray_address``: the cluster), see :mod:`gpfactors.executors`. A
    trial whose worker dies runs again once, then ``WorkerLostError`` names it.
    """

    def __init__(self, workers: int | None = None, mp_context: str | None = None, backend: str = "process",
                 ray_address: str | None = None):
        if workers is not None and workers < 1:
            raise ValueError(f"workers: expected >= 1, got {workers}")
        self.options = trial_options(workers, mp_context, backend, ray_address)
        self.workers = self.options.workers
        self._executor = executors.make_executor(self.options)

    def run(self, targets_list, seeds=None, noise=1.0, stop_on_fall: bool = False,
            solver_iterations: int = 50) -> list[TrialResult]:
        """Like ``run_trials`` on this pool's workers; results in the order of ``targets_list``."""
        return self._map(_jobs(targets_list, seeds, noise, stop_on_fall, solver_iterations))

    def _map(self, jobs) -> list[TrialResult]:
        names = [f"trial {i} (noise seed {job[1]})" for i, job in enumerate(jobs)]
        return self._executor.map(_worker_trial, jobs, names=names)

    def close(self) -> None:
        """Stop the workers."""
        self._executor.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _jobs(targets_list, seeds, noise, stop_on_fall, solver_iterations):
    targets_list = [check_joint_targets(t, f"targets_list[{i}]") for i, t in enumerate(targets_list)]
    seeds = list(range(len(targets_list))) if seeds is None else list(seeds)
    if len(seeds) != len(targets_list):
        raise ValueError(f"seeds: expected {len(targets_list)} seeds (one per trial), got {len(seeds)}")
    noise = _as_noise(noise)
    return [(t, s, noise, stop_on_fall, solver_iterations) for t, s in zip(targets_list, seeds)]


#: the backend ``run_trials`` uses without a pool (``use_backend``); None: a fresh local pool per call
_DEFAULT: dict = {"backend": None, "ray_address": None, "pool": None, "key": None}


def use_backend(backend: str | None, ray_address: str | None = None) -> None:
    """Make ``run_trials`` (without ``pool``) run on ``backend`` ("process", "serial" or
    "ray", at ``ray_address``) in one persistent pool per worker count, closed at exit or
    at the next call; None restores a fresh local process pool per call. What the
    command line's ``--backend`` / ``--ray-address`` set."""
    if backend is not None:
        executors.check_backend(backend)
    _close_default()
    _DEFAULT.update(backend=backend, ray_address=ray_address)


def _close_default() -> None:
    pool = _DEFAULT["pool"]
    _DEFAULT.update(pool=None, key=None)
    if pool is not None:
        pool.close()


def _default_pool(workers: int) -> TrialPool:
    key = (workers, _DEFAULT["backend"], _DEFAULT["ray_address"])
    if _DEFAULT["key"] != key:
        _close_default()
        if not _DEFAULT.get("atexit"):
            import atexit

            atexit.register(_close_default)
            _DEFAULT["atexit"] = True
        _DEFAULT.update(pool=TrialPool(workers, backend=_DEFAULT["backend"], ray_address=_DEFAULT["ray_address"]),
                        key=key)
    return _DEFAULT["pool"]


def run_trials(targets_list, seeds=None, workers: int | None = None, noise=1.0, stop_on_fall: bool = False,
               solver_iterations: int = 50, mp_context: str | None = None,
               pool: TrialPool | None = None) -> list[TrialResult]:
    """Run many trials, in parallel worker processes; results in the order of ``targets_list``.

    targets_list: sequence of (T_i, 21) joint-target arrays (rad).
    seeds: one noise seed per trial (default 0, 1, 2, ...).
    workers: number of worker processes (default: min(#trials, #CPUs)); 0 or 1 runs them
        in this process (unless ``use_backend`` chose "ray"). The results do not depend on
        it (see the module docstring).
    mp_context: multiprocessing start method (default "fork" where available: it needs no
        ``if __name__ == "__main__"`` guard in scripts; "spawn" elsewhere). Workers build
        their own world; a world of the parent process is never used by a child.
    pool: a ``TrialPool`` to run on (its workers keep their worlds; ``workers`` ignored).
    Without ``pool``, the backend chosen by ``use_backend`` if any (one persistent pool),
    else a fresh local pool for this call.
    Other arguments as in ``run_trial``. Returns a list of ``TrialResult``.
    """
    jobs = _jobs(targets_list, seeds, noise, stop_on_fall, solver_iterations)
    if pool is not None:
        return pool._map(jobs)
    if workers is None:
        workers = min(len(jobs), os.cpu_count() or 1)
    if workers < 0:
        raise ValueError(f"workers: expected >= 0, got {workers}")
    backend = _DEFAULT["backend"]
    if backend == "ray" or (backend == "process" and workers > 1 and len(jobs) > 1):
        return _default_pool(max(1, workers))._map(jobs)
    if workers <= 1 or len(jobs) <= 1 or backend == "serial":
        return [_worker_trial(j) for j in jobs]
    with TrialPool(workers, mp_context) as tmp:
        return tmp._map(jobs)
