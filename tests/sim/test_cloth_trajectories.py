"""Butterfly corner paths and minimum-jerk timing (no physics)."""

import math

import numpy as np
import pytest

from gpfactors.sim.trajectories import PRESETS, CornerPath, SwingPreset, butterfly_path, minimum_jerk


def test_minimum_jerk_profile():
    s = minimum_jerk(np.array([-1.0, 0.0, 0.5, 1.0, 2.0]))
    np.testing.assert_allclose(s, [0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-15)
    h = 1e-4
    for end in (0.0, 1.0):  # zero velocity and acceleration at both ends (one-sided differences)
        x = np.array([end, end + h, end + 2 * h]) if end == 0 else np.array([end - 2 * h, end - h, end])
        v = np.diff(minimum_jerk(x)) / h
        assert np.abs(v).max() < 1e-6
    tau = np.linspace(0, 1, 1001)
    assert (np.diff(minimum_jerk(tau)) >= 0).all()
    assert np.diff(minimum_jerk(tau)).max() / (tau[1] - tau[0]) == pytest.approx(1.875, rel=1e-3)  # peak speed


def test_corner_path_hits_waypoints_and_holds():
    w = np.array([[0, 0, 0], [0, 1, 0], [0, 1, 2]], dtype=float)
    path = CornerPath(w, np.array([0.5, 1.5]))
    np.testing.assert_allclose(path.offset([0.0, 0.5, 2.0, 9.0]), w[[0, 1, 2, 2]], atol=1e-15)
    np.testing.assert_allclose(path.offset([0.25]), [[0, 0.5, 0]], atol=1e-15)
    with pytest.raises(ValueError, match="durations"):
        CornerPath(w, np.array([1.0, 0.0]))


@pytest.mark.parametrize("angle", [30.0, 60.0, 90.0, 120.0])
def test_butterfly_strokes_are_inclined_and_vertical(angle):
    exact = SwingPreset(stroke=0.5, stroke_time=(1.0, 1.0), n_steps=10, variation=0.0, angle_jitter=0.0,
                        vertex_jitter=0.0)
    path = butterfly_path(angle, exact, np.random.default_rng(1), cloth_size=0.3, duration=6.0)
    assert path.duration >= 6.0
    yz = path.waypoints[:, 1:]
    assert np.abs(path.waypoints[:, 0]).max() == 0.0  # the corners stay in the y-z plane
    strokes = np.diff(yz, axis=0)
    incl = np.degrees(np.arctan2(strokes[:, 1], strokes[:, 0]))
    first = incl[0] % 180.0
    assert first == pytest.approx(angle, abs=1e-9) or first == pytest.approx(180.0 - angle, abs=1e-9)
    for k in range(1, len(strokes)):
        if k % 2 == 1:  # vertical strokes
            assert abs(strokes[k, 0]) < 1e-12
        else:  # diagonal strokes pass through the centre, inclined theta or 180 - theta
            a, b = yz[k], yz[k + 1]
            cross = a[0] * b[1] - a[1] * b[0]
            assert abs(cross) < 1e-12 and np.dot(a, b) < 0
            assert abs(incl[k] % 180.0 - first) < 1e-9 or abs(incl[k] % 180.0 - (180.0 - first)) < 1e-9
    assert np.linalg.norm(strokes[2]) == pytest.approx(0.15)  # the stroke length: 0.5 cloth sides


def test_butterfly_varies_with_the_generator_and_validates():
    a = butterfly_path(60, "small", np.random.default_rng(0), cloth_size=0.3, duration=2.0)
    b = butterfly_path(60, "small", np.random.default_rng(0), cloth_size=0.3, duration=2.0)
    c = butterfly_path(60, "small", np.random.default_rng(1), cloth_size=0.3, duration=2.0)
    assert np.array_equal(a.waypoints, b.waypoints) and not np.array_equal(a.waypoints, c.waypoints)
    assert set(PRESETS) == {"small", "large"}
    with pytest.raises(ValueError, match="angle"):
        butterfly_path(180, "small", np.random.default_rng(0), cloth_size=0.3, duration=1.0)
    with pytest.raises(ValueError, match="amplitude"):
        butterfly_path(60, "huge", np.random.default_rng(0), cloth_size=0.3, duration=1.0)
    assert math.isfinite(a.duration)
