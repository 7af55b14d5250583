"""The humanoid world: sensors at rest, the fall detector, determinism, parallel trials."""

import json
import subprocess
import sys

import numpy as np
import pytest

from gpfactors.sim.humanoid import JOINT_NAMES, N_JOINTS, STANDING_POSE, motor_force_limits
from gpfactors.sim.humanoid_sensors import pressure_features, torso_gyro
from gpfactors.sim.trials import TrialPool, run_trial, run_trials, standing_targets


def test_joint_vector_and_motor_limits_come_from_the_file():
    limits = motor_force_limits()
    assert len(JOINT_NAMES) == N_JOINTS == 21
    assert set(limits) == set(JOINT_NAMES)
    # ctrlrange 0.4 x gear: hip_y gear 600 -> 240 N m, ankles gear 100 -> 40 N m
    assert limits["right_hip_y"] == pytest.approx(240.0)
    assert limits["left_ankle_x"] == pytest.approx(40.0)


def test_pressure_features_follow_the_paper_definition():
    # f = [L_fl, L_fr, L_rl, L_rr, R_fl, R_fr, R_rl, R_rr]
    f = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0])
    p = pressure_features(f, body_weight=2.0)
    front, rear = 1 + 2 + 5 + 6, 3 + 4 + 7 + 8
    assert p == pytest.approx([(front - rear) / 2, ((1 + 2 + 3 + 4) - (5 + 6 + 7 + 8)) / 2,
                               ((2 + 4) - (1 + 3)) / 2, ((6 + 8) - (5 + 7)) / 2])
    assert pressure_features(np.tile(f, (3, 1)), 2.0).shape == (3, 4)
    with pytest.raises(ValueError, match="f"):
        pressure_features(np.ones(7), 1.0)


def test_gyro_is_expressed_in_the_torso_frame():
    # torso yawed by +90 degrees: its x axis is world y, its y axis is world -x
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert torso_gyro(np.array([0.0, 2.0, 0.0]), R) == pytest.approx([2.0, 0.0])
    assert torso_gyro(np.array([-3.0, 0.0, 5.0]), R) == pytest.approx([0.0, 3.0])


def test_standing_pressures_sum_to_body_weight_and_gyro_is_zero():
    res = run_trial(standing_targets(30), seed=0, noise=0.0)
    assert not res.fell and res.fall_step is None and res.balance_duration == 30
    total = res.pressures_true.sum(axis=1) / res.body_weight
    assert np.all(np.abs(total - 1.0) < 0.02), total
    assert np.abs(res.d_true[:, :2]).max() < 0.02  # rad/s
    # with the default noise, each reading is still near the weight and the mean within 2%
    noisy = run_trial(standing_targets(30), seed=1)
    assert abs(noisy.pressures.sum(axis=1).mean() / noisy.body_weight - 1.0) < 0.02
    assert np.abs(noisy.d[:, :2]).max() < 0.1
    assert not np.array_equal(noisy.d, noisy.d_true)


def test_fall_detector_fires_on_a_push_and_not_while_standing():
    quiet = run_trial(standing_targets(45), seed=0, noise=0.0)
    assert not quiet.fell
    pushed = run_trial(standing_targets(45), seed=0, noise=0.0, push=(5, np.array([800.0, 0.0, 0.0])))
    assert pushed.fell
    assert 5 <= pushed.fall_step < 45
    assert pushed.balance_duration == pushed.fall_step
    assert pushed.fall_cause in ("tilt", "torso_height") or pushed.fall_cause.startswith("contact:")
    # stop_on_fall truncates the arrays right after the fall
    short = run_trial(standing_targets(45), seed=0, noise=0.0, push=(5, np.array([800.0, 0.0, 0.0])),
                      stop_on_fall=True)
    assert short.fall_step == pushed.fall_step and short.d.shape[0] == short.fall_step + 2


def test_result_shapes_and_bad_targets():
    T = 5
    res = run_trial(standing_targets(T), seed=0)
    assert res.q.shape == (T + 1, 21) and res.d.shape == (T + 1, 6) and res.pressures.shape == (T + 1, 8)
    assert res.states.shape == (T + 1, 27) and res.joint_targets.shape == (T, 21)
    assert res.q.dtype == np.float64
    with pytest.raises(ValueError, match="joint_targets"):
        run_trial(np.zeros((T, 20)))
    bad = standing_targets(T)
    bad[2, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        run_trial(bad)


_SCRIPT = """
import json, sys
import numpy as np
from gpfactors.sim.demonstrations import make_demonstration
from gpfactors.sim.trials import run_trial
res = run_trial(make_demonstration('weight-shift', seed=2).repetitions[0][:20], seed=7)
print(json.dumps({"d": res.d.tolist(), "q": res.q.tolist()}))
"""


def test_same_seed_gives_identical_traces_across_processes():
    from gpfactors.sim.demonstrations import make_demonstration

    targets = make_demonstration("weight-shift", seed=2).repetitions[0][:20]
    here = run_trial(targets, seed=7)
    # a trial in between must not change the next one (the world is reset, not reloaded)
    run_trial(standing_targets(10), seed=3)
    again = run_trial(targets, seed=7)
    out = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, check=True)
    there = json.loads(out.stdout.strip().splitlines()[-1])
    assert np.array_equal(here.d, again.d) and np.array_equal(here.q, again.q)
    assert np.array_equal(here.d, np.array(there["d"]))
    assert np.array_equal(here.q, np.array(there["q"]))
    other = run_trial(targets, seed=8)
    assert not np.array_equal(other.d, here.d)
    assert np.array_equal(other.d_true, here.d_true)  # only the sensor noise depends on the seed


@pytest.mark.slow
def test_parallel_trials_do_not_depend_on_the_worker_count():
    from gpfactors.sim.demonstrations import make_demonstration

    targets = [standing_targets(12), make_demonstration("squat", seed=0).repetitions[0][:12],
               make_demonstration("one-leg", seed=0).repetitions[0][:12]]
    serial = run_trials(targets, seeds=[4, 5, 6], workers=1)
    with TrialPool(2) as pool:
        parallel = run_trials(targets, seeds=[4, 5, 6], pool=pool)
        # the same warm workers again, in another order: each trial still starts afresh
        reordered = pool.run(targets[::-1], seeds=[6, 5, 4])[::-1]
    for a, b, c in zip(serial, parallel, reordered):
        assert np.array_equal(a.d, b.d) and np.array_equal(a.q, b.q) and a.fall_step == b.fall_step
        assert np.array_equal(a.d, c.d) and np.array_equal(a.q, c.q)
    with pytest.raises(ValueError, match="seeds"):
        run_trials(targets, seeds=[1])


def test_standing_pose_is_within_the_joint_limits():
    from gpfactors.sim.mocap import joint_limits

    lo, hi = joint_limits()
    assert np.all(STANDING_POSE >= lo) and np.all(STANDING_POSE <= hi)
