"""Corner trajectories for the cloth swing: butterfly strokes with minimum-jerk timing.

Both grasped corners move together (as in the real dataset) in the vertical y-z plane
through the cloth's rest position (y horizontal, perpendicular to the cloth; z up).
A "butterfly" is a bow tie traced by the corners: with the diagonal stroke length
``L`` and the inclination ``theta`` (degrees from the horizontal +y axis), its corners
are ``(+-W, +-H)`` with ``W = L/2 cos(theta)``, ``H = L/2 sin(theta)`` (y, z offsets
from the rest position). Starting at the centre the corners move

    centre -> (W, H)                                half a diagonal stroke, inclined theta
    -> (W, -H) -> (-W, H) -> (-W, -H) -> (W, H) ... vertical, diagonal (180 - theta),
                                                    vertical, diagonal (theta), ...

so every diagonal stroke passes through the centre, inclined ``theta`` or
``180 - theta`` (at 90 degrees the strokes are vertical; at 120 the bow tie leans
back). Each stroke is a minimum-jerk point-to-point move (zero velocity and
acceleration at its ends). Per trajectory, a seeded generator varies the stroke length,
the inclination, the stroke duration, the direction (forward or backward first) and
jitters each vertex, like the real dataset's spread of swings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ANGLES",
    "AMPLITUDES",
    "SwingPreset",
    "PRESETS",
    "CornerPath",
    "minimum_jerk",
    "butterfly_path",
]

ANGLES = (30.0, 60.0, 90.0, 120.0)
AMPLITUDES = ("small", "large")


@dataclass(frozen=True)
class SwingPreset:
    """Size and timing of a family of swings (lengths relative to the cloth's side).

    Attributes:
        stroke: diagonal stroke length ``L`` in units of the cloth side length.
        stroke_time: (low, high) seconds per diagonal stroke, drawn uniformly per trajectory.
        n_steps: default trajectory length in control steps (the real data: 62 small, 102 large).
        variation: relative spread of ``L`` per trajectory (uniform in ``1 +- variation``).
        angle_jitter: inclination spread per trajectory, degrees (uniform +-).
        vertex_jitter: per-vertex random offset, as a fraction of ``L`` (uniform in a disc).
        min_stroke_time: shortest duration of any stroke, seconds (vertical strokes scale
            with their length at the diagonal stroke's mean speed).
    """

    stroke: float
    stroke_time: tuple[float, float]
    n_steps: int
    variation: float = 0.3
    angle_jitter: float = 5.0
    vertex_jitter: float = 0.1
    min_stroke_time: float = 0.3


PRESETS = {
    # real small swings: corners travel ~0.15 m for a 0.3 m cloth in ~1 s, 62 steps
    "small": SwingPreset(stroke=0.5, stroke_time=(0.8, 1.1), n_steps=62),
    # real large swings: corners travel ~1-1.5 cloth sides, 102 steps; faster and wider
    "large": SwingPreset(stroke=1.2, stroke_time=(0.7, 1.0), n_steps=102),
}


def minimum_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` for ``tau`` clipped to [0, 1].

    ``tau: (N,)`` -> ``(N,)``; ``s(0) = 0``, ``s(1) = 1``, zero velocity and
    acceleration at both ends.
    """
    tau = np.clip(np.asarray(tau, dtype=np.float64), 0.0, 1.0)
    return tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))


@dataclass(frozen=True, eq=False)
class CornerPath:
    """A piecewise minimum-jerk path of the corners' common offset from their rest position.

    Attributes:
        waypoints: ``(K + 1, 3)`` offsets (x, y, z), metres; ``waypoints[0]`` is zero.
        durations: ``(K,)`` seconds of each stroke (all > 0).
    """

    waypoints: np.ndarray
    durations: np.ndarray

    def __post_init__(self):
        w = np.asarray(self.waypoints, dtype=np.float64)
        d = np.asarray(self.durations, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 1:
            raise ValueError(f"waypoints: expected (K + 1, 3), got shape {w.shape}")
        if d.shape != (w.shape[0] - 1,) or (d <= 0).any() or not np.isfinite(d).all():
            raise ValueError(f"durations: expected ({w.shape[0] - 1},) positive seconds, got {d!r}")
        object.__setattr__(self, "waypoints", w)
        object.__setattr__(self, "durations", d)
        object.__setattr__(self, "_starts", np.concatenate([[0.0], np.cumsum(d)]))

    @property
    def duration(self) -> float:
        """Total seconds; after it the path holds its last waypoint."""
        return float(self._starts[-1])

    def offset(self, t) -> np.ndarray:
        """Offsets at times ``t: (N,)`` seconds -> ``(N, 3)`` metres."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if self.durations.size == 0:
            return np.repeat(self.waypoints[:1], t.size, axis=0)
        k = np.clip(np.searchsorted(self._starts, t, side="right") - 1, 0, self.durations.size - 1)
        s = minimum_jerk((t - self._starts[k]) / self.durations[k])
        return self.waypoints[k] + s[:, None] * (self.waypoints[k + 1] - self.waypoints[k])


def butterfly_path(angle: float, amplitude: str | SwingPreset, rng: np.random.Generator, *,
                   cloth_size: float, duration: float) -> CornerPath:
    """A randomized butterfly corner path covering at least ``duration`` seconds.

    Args:
        angle: inclination ``theta`` of the diagonal strokes, degrees from the horizontal (0, 180).
        amplitude: ``"small"``, ``"large"`` or a :class:`SwingPreset`.
        rng: the generator that draws this trajectory's variation.
        cloth_size: side length of the cloth, metres (stroke lengths scale with it).
        duration: seconds the path must cover.
    """
    preset = _preset(amplitude)
    if not (0.0 < float(angle) < 180.0):
        raise ValueError(f"angle: expected degrees in (0, 180), got {angle!r}")
    if not cloth_size > 0:
        raise ValueError(f"cloth_size: expected > 0 metres, got {cloth_size!r}")
    length = preset.stroke * cloth_size * rng.uniform(1.0 - preset.variation, 1.0 + preset.variation)
    theta = math.radians(float(angle) + rng.uniform(-preset.angle_jitter, preset.angle_jitter))
    stroke_time = rng.uniform(*preset.stroke_time)
    direction = 1.0 if rng.random() < 0.5 else -1.0
    speed = length / stroke_time  # mean speed of a diagonal stroke, m/s
    w = 0.5 * length * math.cos(theta) * direction
    h = 0.5 * length * math.sin(theta)
    cycle = [(w, -h), (-w, h), (-w, -h), (w, h)]
    points = [np.zeros(3), _vertex(w, h, length, preset, rng)]
    durations = [max(0.5 * stroke_time, preset.min_stroke_time)]
    i = 0
    while sum(durations) < duration:
        y, z = cycle[i % 4]
        nxt = _vertex(y, z, length, preset, rng)
        durations.append(max(np.linalg.norm(nxt - points[-1]) / speed, preset.min_stroke_time))
        points.append(nxt)
        i += 1
    return CornerPath(np.array(points), np.array(durations))


def _vertex(y: float, z: float, length: float, preset: SwingPreset, rng: np.random.Generator) -> np.ndarray:
    r = preset.vertex_jitter * length * math.sqrt(rng.random())
    phi = rng.uniform(0.0, 2.0 * math.pi)
    return np.array([0.0, y + r * math.cos(phi), z + r * math.sin(phi)])


def _preset(amplitude) -> SwingPreset:
    if isinstance(amplitude, SwingPreset):
        return amplitude
    if amplitude not in PRESETS:
        raise ValueError(f"amplitude: expected one of {sorted(PRESETS)} or a SwingPreset, got {amplitude!r}")
    return PRESETS[amplitude]
