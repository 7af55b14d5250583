"""Balance sensors of the humanoid: torso gyro, 8 foot pressures, the 4 pressure features.

The dynamics state of the imitation paper (Eq. 2) is

    d_t = [g_x, g_y, p_1, p_2, p_3, p_4]

- ``g_x, g_y`` (rad/s): angular velocity of the torso about its OWN x (forward) and
  y (left) axes, i.e. the world angular velocity rotated into the torso frame,
  ``omega_torso = R_torso^T omega_world``. Rotation about z (yaw) is left out, as in the
  paper.
- ``p_1..p_4`` (dimensionless): the paper's four linear features of the 8 foot
  pressures, divided by the body weight ``W = m g`` (N) so that they are O(1):

    p_1 = (front - rear, both feet) / W
    p_2 = (sum of left foot - sum of right foot) / W
    p_3 = (left foot: right side - left side) / W
    p_4 = (right foot: right side - left side) / W

The 8 raw pressures ``f`` (N) are ordered foot-major, then front/rear, then left/right
side of that foot (sides and front/rear in the foot's own frame):

    f = [L_front_left, L_front_right, L_rear_left, L_rear_right,
         R_front_left, R_front_right, R_rear_left, R_rear_right]

Everything here is plain numpy on arrays of readings, so the features can be computed
for a single reading ``(8,)`` or a batch ``(T, 8)``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

#: Names of the 8 pressure sensors, in the order of the ``f`` vector.
PRESSURE_NAMES = (
    "left_front_left", "left_front_right", "left_rear_left", "left_rear_right",
    "right_front_left", "right_front_right", "right_rear_left", "right_rear_right",
)
#: Names of the 6 components of ``d_t``.
D_NAMES = ("g_x", "g_y", "p_front_rear", "p_left_right", "p_left_foot_side", "p_right_foot_side")
#: Units of the components of ``d_t``.
D_UNITS = ("rad/s", "rad/s", "1 (body weights)", "1 (body weights)", "1 (body weights)", "1 (body weights)")

#: (4, 8) the linear features as a matrix: p = PRESSURE_FEATURES @ f / W
PRESSURE_FEATURES = np.array([
    [1, 1, -1, -1, 1, 1, -1, -1],   # front - rear, both feet
    [1, 1, 1, 1, -1, -1, -1, -1],   # left foot - right foot
    [-1, 1, -1, 1, 0, 0, 0, 0],     # left foot: right side - left side
    [0, 0, 0, 0, -1, 1, -1, 1],     # right foot: right side - left side
], dtype=np.float64)


def pressure_features(f: np.ndarray, body_weight: float) -> np.ndarray:
    """The paper's 4 linear pressure features, normalised by the body weight.

    f: (..., 8) foot pressures in N (order of ``PRESSURE_NAMES``); body_weight: W in N.
    Returns (..., 4): [front-rear, left-right foot, left foot right-left side,
    right foot right-left side] / W (``PRESSURE_FEATURES @ f / W``).
    """
    f = np.asarray(f, dtype=np.float64)
    if f.shape[-1:] != (8,):
        raise ValueError(f"f: expected shape (..., 8) of foot pressures, got {f.shape}")
    if not body_weight > 0:
        raise ValueError(f"body_weight: expected a positive weight in N, got {body_weight}")
    return (f @ PRESSURE_FEATURES.T) / body_weight


def torso_gyro(omega_world: np.ndarray, torso_rotation: np.ndarray) -> np.ndarray:
    """Angular velocity about the torso's own x and y axes.

    omega_world: (..., 3) world angular velocity (rad/s); torso_rotation: (..., 3, 3)
    rotation matrix torso -> world. Returns (..., 2): [g_x, g_y] in rad/s.
    """
    omega_world = np.asarray(omega_world, dtype=np.float64)
    R = np.asarray(torso_rotation, dtype=np.float64)
    omega_torso = np.einsum("...ji,...j->...i", R, omega_world)
    return omega_torso[..., :2]


class SensorNoise(NamedTuple):
    """Standard deviations of the additive Gaussian sensor noise, P(g, f | d).

    gyro: rad/s on each gyro axis; pressure: N on each of the 8 pressure sensors.
    The defaults (0.02 rad/s, 2 N ~ 0.5% of the body weight per sensor) are "realistic
    levels" in the paper's sense: small against a falling torso (> 1 rad/s) and a
    weight shift (tens of N), large enough that a model cannot overfit the physics.
    """

    gyro: float = 0.02
    pressure: float = 2.0

    def scaled(self, factor: float) -> "SensorNoise":
        """This noise with both standard deviations multiplied by ``factor`` (>= 0)."""
        if not factor >= 0:
            raise ValueError(f"noise: expected a scale factor >= 0, got {factor}")
        return SensorNoise(self.gyro * factor, self.pressure * factor)


def dynamics_vector(gyro_xy: np.ndarray, f: np.ndarray, body_weight: float) -> np.ndarray:
    """d_t = [g_x, g_y, p_1..p_4] from gyro (..., 2) in rad/s and pressures (..., 8) in N.

    Returns (..., 6), units in ``D_UNITS``.
    """
    gyro_xy = np.asarray(gyro_xy, dtype=np.float64)
    if gyro_xy.shape[-1:] != (2,):
        raise ValueError(f"gyro_xy: expected shape (..., 2), got {gyro_xy.shape}")
    return np.concatenate([gyro_xy, pressure_features(f, body_weight)], axis=-1)
