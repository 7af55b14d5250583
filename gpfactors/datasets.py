"""Datasets that ship with the gtsam wheel, read with their conventions checked.

``plaza(name="Plaza2")``: CMU's range-only Plaza datasets (Djugash et al., "Range-only
SLAM for robots operating cooperatively with sensor networks", ICRA 2006), as
``gtsam.findExampleDataFile`` finds them:

- ``{name}_DR.txt``: odometry, one row per step, ``time (s), distance travelled (m),
  heading change (rad)``: the step is ``Pose2(distance, 0, heading change)``;
- ``{name}_TD.txt``: ranges, ``time (s), sender (the robot's antenna), receiver (the
  beacon id), range (m)``;
- ``{name}_.mat``: ``GT`` the ground-truth path ``time, x, y, heading`` (one row per pose,
  the first before the first odometry step) and ``TL`` the beacons ``id, x, y``.

The ground-truth heading is measured the opposite way round from the odometry's frame:
the path's start is ``Pose2(x0, y0, pi + heading0)`` (``PlazaData.start``). Composing
the odometry from it follows ``GT`` (tests/inference/test_nbp_manifold.py checks this).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np

__all__ = ["PlazaData", "plaza"]


@dataclass(frozen=True)
class PlazaData:
    """One Plaza dataset.

    Attributes
    ----------
    odometry : (M, 3) ``time, distance, heading change`` per step.
    ranges : (K, 3) ``time, beacon id, range`` per measurement.
    ground_truth : (M + 1, 4) ``time, x, y, heading`` (GT's own heading convention).
    beacons : dict beacon id -> (2,) true position (TL).
    """

    odometry: np.ndarray
    ranges: np.ndarray
    ground_truth: np.ndarray
    beacons: dict

    @property
    def start(self) -> gtsam.Pose2:
        """The first pose in the odometry's frame: ``Pose2(x0, y0, pi + GT heading0)``."""
        _t, x, y, h = self.ground_truth[0]
        return gtsam.Pose2(float(x), float(y), math.pi + float(h))

    def steps(self) -> list[gtsam.Pose2]:
        """The odometry steps ``Pose2(distance, 0, heading change)``, M of them."""
        return [gtsam.Pose2(float(d), 0.0, float(dh)) for _t, d, dh in self.odometry]

    def dead_reckoning(self, n_steps: int | None = None) -> list[gtsam.Pose2]:
        """The start composed with the first ``n_steps`` odometry steps (default all): n + 1 poses."""
        steps = self.steps()[:n_steps]
        poses = [self.start]
        for s in steps:
            poses.append(poses[-1].compose(s))
        return poses

    def range_pose_index(self) -> np.ndarray:
        """For each range, the pose it is taken at: the first pose whose step time is at or
        after the range's time (as GTSAM's RangeISAMExample_plaza2 assigns them), ``(K,)``
        indices into the M + 1 poses."""
        t_steps = self.odometry[:, 0]
        idx = np.searchsorted(t_steps, self.ranges[:, 0], side="left") + 1
        return np.minimum(idx, len(t_steps))


def plaza(name: str = "Plaza2") -> PlazaData:
    """Read the Plaza dataset ``name`` (``"Plaza1"`` or ``"Plaza2"``) from the gtsam wheel.

    FileNotFoundError (naming the file) when the wheel does not ship it.
    """
    if name not in ("Plaza1", "Plaza2"):
        raise ValueError(f"name must be 'Plaza1' or 'Plaza2', got {name!r}")
    from scipy.io import loadmat

    def find(suffix: str) -> str:
        try:
            return gtsam.findExampleDataFile(f"{name}{suffix}")
        except (RuntimeError, ValueError) as err:
            raise FileNotFoundError(f"the gtsam wheel has no {name}{suffix} ({err})") from None

    odometry = np.loadtxt(find("_DR.txt"), dtype=np.float64).reshape(-1, 3)
    td = np.loadtxt(find("_TD.txt"), dtype=np.float64).reshape(-1, 4)
    mat = loadmat(find("_.mat"))
    gt = np.asarray(mat["GT"], dtype=np.float64)
    beacons = {int(row[0]): np.asarray(row[1:3], dtype=np.float64) for row in np.asarray(mat["TL"])}
    ranges = td[:, [0, 2, 3]]
    return PlazaData(odometry, ranges, gt, beacons)
