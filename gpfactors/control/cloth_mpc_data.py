"""Corner paths and trajectories for cloth MPC: moves that end at rest, in all three directions.

The swing presets (:mod:`gpfactors.sim.trajectories`) move both corners in the y-z
plane only and never stop, so a model trained on them has never seen the corners move
along x nor the cloth come to rest away from where it started: what the *reach* task
needs (a heavier, softer cloth sags lower and its lower corners drift along x, which
only an x and z correction of the corners undoes). The paths here add both:

- :func:`waypoint_path`: both corners move together (common offset, as in the data)
  through random waypoints in a box around the rest position, minimum-jerk strokes,
  with holds between some strokes and a final hold (``hold`` seconds) so the cloth
  settles;
- :func:`swing_then_hold_path`: a butterfly swing (the presets') followed by a hold.

:func:`simulate_paths` runs them in the cloth world (``ClothTrajectory`` objects in the
real data's layout: ``states: (T, 3 n^2)``, ``controls: (T, 6)``, per-step corner
displacements), deterministic in ``(seed, index)`` like the swing datasets.
"""

from __future__ import annotations

import numpy as np

from gpfactors.sim.cloth import ClothParams, simulate_corner_path
from gpfactors.sim.dataset import ClothTrajectory
from gpfactors.sim.trajectories import CornerPath, butterfly_path

__all__ = ["MPC_BOX", "simulate_paths", "swing_then_hold_path", "waypoint_path"]

#: half-widths (x, y, z) of the box of corner offsets the waypoint paths visit, in cloth sides
MPC_BOX = (0.15, 0.35, 0.2)


def _rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(index),)))


def waypoint_path(rng: np.random.Generator, cloth_size: float = 0.3, n_strokes: int = 5,
                  stroke_time=(0.35, 0.8), hold_chance: float = 0.3, hold: float = 1.5) -> CornerPath:
    """A random minimum-jerk path through ``n_strokes`` waypoints, then ``hold`` seconds at the last.

    Waypoints are uniform in the box ``+- MPC_BOX * cloth_size`` (x, y, z offsets from the
    rest position, metres); each stroke lasts ``stroke_time`` (low, high) seconds; after a
    stroke, with probability ``hold_chance``, the corners stay put for 0.3-0.8 s.
    """
    if int(n_strokes) < 1:
        raise ValueError(f"n_strokes: expected >= 1, got {n_strokes}")
    half = np.asarray(MPC_BOX) * float(cloth_size)
    points, durations = [np.zeros(3)], []
    for _ in range(int(n_strokes)):
        points.append(rng.uniform(-half, half))
        durations.append(rng.uniform(*stroke_time))
        if rng.random() < hold_chance:
            points.append(points[-1].copy())
            durations.append(rng.uniform(0.3, 0.8))
    points.append(points[-1].copy())
    durations.append(float(hold))
    return CornerPath(np.array(points), np.array(durations))


def swing_then_hold_path(rng: np.random.Generator, angle: float = 60.0, amplitude: str = "small",
                         cloth_size: float = 0.3, swing: float = 2.0, hold: float = 1.5) -> CornerPath:
    """A butterfly swing (:func:`~gpfactors.sim.trajectories.butterfly_path`) of about
    ``swing`` seconds, then ``hold`` seconds at its last waypoint."""
    path = butterfly_path(angle, amplitude, rng, cloth_size=cloth_size, duration=swing)
    points = np.vstack([path.waypoints, path.waypoints[-1:]])
    return CornerPath(points, np.concatenate([path.durations, [float(hold)]]))


def simulate_paths(kind: str, n_trajectories: int, seed: int = 0, *, params: ClothParams | None = None,
                   n_steps: int = 90, first_index: int = 0, **path_options) -> list[ClothTrajectory]:
    """Simulate trajectories ``first_index ..`` of ``kind`` ("waypoints" or "swing") in the cloth world.

    Trajectory ``k`` draws its path from ``SeedSequence(seed, spawn_key=(k,))`` and is
    ``n_steps`` control steps long (the path holds its last waypoint past its end).
    ``path_options`` go to :func:`waypoint_path` or :func:`swing_then_hold_path`.
    Raises ClothBlowUpError where the simulation goes unstable.
    """
    if kind not in ("waypoints", "swing"):
        raise ValueError(f"kind: expected 'waypoints' or 'swing', got {kind!r}")
    if int(n_trajectories) < 1 or int(n_steps) < 3:
        raise ValueError(f"n_trajectories, n_steps: expected >= 1 and >= 3, got {n_trajectories}, {n_steps}")
    params = ClothParams() if params is None else params
    out = []
    for k in range(first_index, first_index + int(n_trajectories)):
        rng = _rng(seed, k)
        if kind == "waypoints":
            path = waypoint_path(rng, params.size, **path_options)
        else:
            path = swing_then_hold_path(rng, cloth_size=params.size, **path_options)
        context = f"mpc {kind} path seed={seed}, index={k}"
        sim = simulate_corner_path(params, path.offset, int(n_steps), context=context)
        out.append(ClothTrajectory(index=k, states=sim["states"], controls=sim["controls"],
                                   source=f"gpfactors.control {context}",
                                   meta={"kind": kind, "seed": int(seed), "max_stretch": sim["max_stretch"]}))
    return out
