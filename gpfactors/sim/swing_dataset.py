"""Simulated swing datasets: butterfly corner paths run in the cloth world, in parallel.

Trajectory ``k`` of a dataset with seed ``s`` draws its variation from
``numpy.random.SeedSequence(s, spawn_key=(k,))``, so it depends on ``(s, k)``, the
angle, the amplitude and the cloth parameters only: never on how many trajectories are
made, nor on the backend or the number of workers that make them
(:mod:`gpfactors.executors`: each trajectory is one task, shipped as its settings and
``(s, k)``; a worker keeps its PyBullet clients and settled cloth between tasks).
"""

from __future__ import annotations

import multiprocessing
import time

import numpy as np

from gpfactors import executors

from .cloth import ClothParams, simulate_corner_path
from .dataset import ClothTrajectory
from .trajectories import PRESETS, CornerPath, butterfly_path

__all__ = ["swing_path", "simulate_swing", "make_swing_dataset", "default_workers", "swing_options"]


def swing_path(angle: float, amplitude: str, seed: int, index: int, params: ClothParams,
               n_steps: int) -> CornerPath:
    """The corner path of trajectory ``index`` (covers ``n_steps`` control steps and one more)."""
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(index),)))
    return butterfly_path(angle, amplitude, rng, cloth_size=params.size,
                          duration=(n_steps + 1) / params.control_hz)


def simulate_swing(angle: float, amplitude: str = "small", seed: int = 0, index: int = 0,
                   params: ClothParams | None = None, n_steps: int | None = None) -> ClothTrajectory:
    """Simulate one swing trajectory.

    Args:
        angle: butterfly inclination, degrees (the presets use 30, 60, 90, 120).
        amplitude: ``"small"`` or ``"large"`` (see ``trajectories.PRESETS``).
        seed: the dataset seed (with ``index``, the trajectory's random variation).
        index: this trajectory's number.
        params: cloth parameters (default ``ClothParams()``: 8x8 nodes, 0.3 m, 0.1 kg).
        n_steps: ``T`` control steps at ``params.control_hz`` (default: the preset's, 62 or 102).

    Returns:
        ``ClothTrajectory`` with ``states: (T, 3 * n_nodes)``, ``controls: (T, 6)``;
        ``meta`` holds the settings, the largest edge stretch seen (``max_stretch``) and
        the CPU seconds the simulation took (``cpu_s``, including a first settling).

    Raises:
        ClothBlowUpError: the simulation went unstable (the message names every parameter).
    """
    params = ClothParams() if params is None else params
    if amplitude not in PRESETS:
        raise ValueError(f"amplitude: expected one of {sorted(PRESETS)}, got {amplitude!r}")
    n_steps = PRESETS[amplitude].n_steps if n_steps is None else int(n_steps)
    if n_steps < 1:
        raise ValueError(f"n_steps: expected >= 1, got {n_steps}")
    path = swing_path(angle, amplitude, seed, index, params, n_steps)
    context = f"swing angle={angle!r}, amplitude={amplitude!r}, seed={seed!r}, index={index!r}, n_steps={n_steps}"
    cpu0 = time.process_time()
    out = simulate_corner_path(params, path.offset, n_steps, context=context)
    meta = {"angle": float(angle), "amplitude": amplitude, "seed": int(seed), "n_steps": n_steps,
            "max_stretch": out["max_stretch"], "params": params, "cpu_s": time.process_time() - cpu0}
    return ClothTrajectory(index=int(index), states=out["states"], controls=out["controls"],
                           source=f"gpfactors.sim {context}", meta=meta)


def default_workers() -> int:
    """The number of worker processes used by default: the usable cores."""
    return executors.default_workers()


def _run_one(job):
    angle, amplitude, seed, index, params, n_steps = job
    return simulate_swing(angle, amplitude, seed, index, params, n_steps)


def _worker_init() -> None:
    # a forked worker starts with its own PyBullet clients (those of its parent are dropped)
    from . import cloth

    cloth._IDLE_CLIENTS.clear()


def swing_options(backend: str = "process", workers: int | None = None, ray_address: str | None = None,
                  n_tasks: int | None = None) -> executors.ExecutorOptions:
    """The executor options for simulating ``n_tasks`` swing trajectories: ``backend``
    "process" with one worker (or one task) runs them in this process (``"serial"``). The
    process workers are forked from this process where the platform allows it (they start
    in milliseconds, with numpy and pybullet imported) and connect their own PyBullet
    clients; elsewhere they are spawned."""
    executors.check_backend(backend)
    if workers is not None and (int(workers) != workers or workers < 1):
        raise ValueError(f"workers: expected >= 1, got {workers}")
    if backend == "process":
        workers = default_workers() if workers is None else int(workers)
        if n_tasks is not None:
            workers = min(workers, int(n_tasks))
        if workers == 1:
            backend = "serial"
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    return executors.ExecutorOptions(backend=backend, workers=workers, ray_address=ray_address, preload=(__name__,),
                                     start_method=method, initializer=_worker_init)


def make_swing_dataset(angle: float, amplitude: str = "small", n_trajectories: int = 20, seed: int = 0, *,
                       n_steps: int | None = None, params: ClothParams | None = None,
                       workers: int | None = None, progress: bool = True,
                       first_index: int = 0, backend: str = "process", ray_address: str | None = None,
                       executor: executors.Executor | None = None) -> list[ClothTrajectory]:
    """Simulate trajectories ``first_index .. first_index + n_trajectories - 1`` of one setting.

    Each trajectory is one task of a :mod:`gpfactors.executors` backend (``backend``:
    "serial", "process" or "ray"; ``workers``: processes, default the number of cores, 1
    runs them in this process; ``ray_address``: the Ray cluster), or of ``executor``, a
    running one (its workers keep their PyBullet clients and settled cloth between
    calls; ``backend``, ``workers`` and ``ray_address`` are then ignored). A tqdm progress
    bar when ``progress``. The result, sorted by index, is the same for every backend and
    number of workers. Returns ``ClothTrajectory`` objects with
    ``states: (T, 3 * n_nodes)`` and ``controls: (T, 6)``.
    """
    params = ClothParams() if params is None else params
    if not (isinstance(n_trajectories, (int, np.integer)) and n_trajectories >= 1):
        raise ValueError(f"n_trajectories: expected an int >= 1, got {n_trajectories!r}")
    if amplitude not in PRESETS:
        raise ValueError(f"amplitude: expected one of {sorted(PRESETS)}, got {amplitude!r}")
    if not (0.0 < float(angle) < 180.0):
        raise ValueError(f"angle: expected degrees in (0, 180), got {angle!r}")
    if n_steps is not None and int(n_steps) < 1:
        raise ValueError(f"n_steps: expected >= 1, got {n_steps!r}")
    jobs = [(float(angle), amplitude, int(seed), first_index + k, params, n_steps) for k in range(n_trajectories)]
    names = [f"trajectory {first_index + k} (angle {angle:g}, {amplitude}, seed {seed})" for k in range(n_trajectories)]
    options = None if executor is not None else swing_options(backend, workers, ray_address, len(jobs))
    bar = _progress(len(jobs), f"cloth {amplitude} {angle:g} deg", progress)
    try:
        if executor is not None:
            results = executor.map(_run_one, jobs, names=names, on_result=lambda i, r: bar.update(1))
        else:
            results = executors.run_tasks(_run_one, jobs, options, names=names,
                                          on_result=lambda i, r: bar.update(1))
    finally:
        bar.close()
    return sorted(results, key=lambda t: t.index)


def _progress(total: int, desc: str, enabled: bool):
    if enabled:
        try:
            from tqdm import tqdm

            return tqdm(total=total, desc=desc, unit="traj")
        except ImportError:  # pragma: no cover - tqdm is a dependency
            pass

    class _Silent:
        def update(self, n):
            pass

        def close(self):
            pass

    return _Silent()

