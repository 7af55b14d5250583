"""NBP over manifold keys (Pose2/Pose3 charts), range-factor rings, and the Plaza2 files."""

from __future__ import annotations

import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from gpfactors.inference import nbp
from gpfactors.inference.belief_propagation import NBPOptions
from gpfactors.inference.manifold import ManifoldBelief, space_named, space_of

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import _range_only

PRIOR = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.1, 0.05]))
ODO = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.05, 0.03]))


def pose2_chain(T: int = 4):
    """A Pose2 prior and T between factors (small noise); initial off the solution."""
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    start, step = gtsam.Pose2(1.0, 2.0, 0.5), gtsam.Pose2(1.0, 0.2, 0.4)
    graph.add(gtsam.PriorFactorPose2(X(0), start, PRIOR))
    p = start
    for i in range(T + 1):
        if i < T:
            graph.add(gtsam.BetweenFactorPose2(X(i), X(i + 1), step, ODO))
        initial.insert(X(i), p.compose(gtsam.Pose2(0.05 * i, -0.03, 0.02)))
        p = p.compose(step)
    return graph, initial


def check_against_marginals(graph, initial, beliefs, keys, mean_sd: float, var_rel: float, pose: str = "Pose2"):
    solution = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    marginals = gtsam.Marginals(graph, solution)
    for k in keys:
        cov = marginals.marginalCovariance(k)
        sd = np.sqrt(np.diag(cov))
        err = getattr(solution, f"at{pose}")(k).localCoordinates(beliefs[k].mean())
        assert np.all(np.abs(err) < mean_sd * sd), (gtsam.DefaultKeyFormatter(k), err / sd)
        ratio = np.diag(beliefs[k].covariance()) / np.diag(cov)
        assert np.all(np.abs(ratio - 1.0) < var_rel), (gtsam.DefaultKeyFormatter(k), ratio)


def test_pose2_chain_matches_marginals():
    # 1000 particles, seed 0: tangent means within 0.25 sd, variances within 20%
    graph, initial = pose2_chain()
    beliefs = nbp(graph, initial, options=NBPOptions(n_particles=1000, iterations=2), seed=0)
    check_against_marginals(graph, initial, beliefs, [X(i) for i in range(5)], 0.25, 0.2)


def test_pose3_prior_between_matches_marginals():
    # 6-D tangent spaces, 1000 particles, seed 0: means within 0.2 sd; variances within 40%
    # (the importance-sampled 6-D prior's kernels widen them: measured 1.05-1.29)
    sigmas = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.02, 0.02, 0.02, 0.1, 0.1, 0.1]))
    p0 = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, 0.2, 0.3), np.array([1.0, 2.0, 3.0]))
    step = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.05, -0.1, 0.2), np.array([1.0, 0.2, 0.0]))
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), p0, sigmas))
    graph.add(gtsam.BetweenFactorPose3(X(0), X(1), step, sigmas))
    initial.insert(X(0), p0.retract(0.01 * np.ones(6)))
    initial.insert(X(1), p0.compose(step).retract(-0.01 * np.ones(6)))
    beliefs = nbp(graph, initial, options=NBPOptions(n_particles=1000, iterations=2), seed=0)
    assert isinstance(beliefs[X(1)].mean(), gtsam.Pose3)
    check_against_marginals(graph, initial, beliefs, [X(0), X(1)], 0.2, 0.4, pose="Pose3")


def test_pose2_belief_types():
    graph, initial = pose2_chain(T=2)
    beliefs = nbp(graph, initial, options=NBPOptions(n_particles=200, iterations=1), seed=1)
    b = beliefs[X(1)]
    assert isinstance(b, ManifoldBelief)
    assert isinstance(b.mean(), gtsam.Pose2)
    draws = b.sample(7, np.random.default_rng(0))
    assert len(draws) == 7 and all(isinstance(d, gtsam.Pose2) for d in draws)
    assert b.covariance().shape == (3, 3)
    means = beliefs.means()
    assert isinstance(means.atPose2(X(2)), gtsam.Pose2)


def test_custom_factor_over_pose2_matches_marginals():
    # a user's CustomFactor: a pose fix (position z, heading h) on a Pose2, residual
    # (R'(t - z) / sigma, (theta - h) / sigma_h)
    graph, initial = pose2_chain(T=2)
    predicted = gtsam.Pose2(1.0, 2.0, 0.5).compose(gtsam.Pose2(1.0, 0.2, 0.4)).compose(gtsam.Pose2(1.0, 0.2, 0.4))
    z, sigma = predicted.translation() + np.array([0.08, -0.05]), 0.15
    h, sigma_h = predicted.theta() + 0.03, 0.05

    def pose_fix_error(this, values, H=None):
        pose = values.atPose2(this.keys()[0])
        r = pose.rotation().matrix().T @ (pose.translation() - z) / sigma
        dh = np.angle(np.exp(1j * (pose.theta() - h))) / sigma_h
        if H is not None:
            H[0] = np.array([[1.0 / sigma, 0.0, r[1]], [0.0, 1.0 / sigma, -r[0]], [0.0, 0.0, 1.0 / sigma_h]])
        return np.array([r[0], r[1], dh])

    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3), [X(2)], pose_fix_error))
    beliefs = nbp(graph, initial, options=NBPOptions(n_particles=1000, iterations=2), seed=2)
    check_against_marginals(graph, initial, beliefs, [X(0), X(1), X(2)], 0.3, 0.25)


def test_unsupported_key_type_names_key_and_type():
    values = gtsam.Values()
    values.insert(X(4), gtsam.Rot3())
    with pytest.raises(ValueError, match="key x4 holds a Rot3, an unsupported value type"):
        space_of(values, X(4))


def test_value_spaces_round_trip():
    rng = np.random.default_rng(3)
    values = gtsam.Values()
    values.insert(1, gtsam.Pose2(1.0, -2.0, 0.7))
    values.insert(2, gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, 0.2, 0.3), np.array([1.0, 2.0, 3.0])))
    values.insert(3, np.array([1.0, 2.0, 3.0, 4.0]))
    values.insertPoint3(4, np.array([1.0, 2.0, 3.0]))
    names = [space_of(values, k).name for k in (1, 2, 3, 4)]
    assert names == ["Pose2", "Pose3", "vector", "Point3"]
    for k in (1, 2, 3, 4):
        space = space_of(values, k)
        base = space.read(values, k)
        xi = 0.3 * rng.standard_normal((5, space.dim))
        back = space.local_many(base, space.retract_many(base, xi))
        np.testing.assert_allclose(back, xi, atol=1e-9)
        out = gtsam.Values()
        space.insert(out, k, base)
        assert space_of(out, k) == space
    # the tangent mean of poses spread symmetrically about p is p
    pose2 = space_named("Pose2")
    p = gtsam.Pose2(1.0, 2.0, 3.0)
    xi = np.array([[0.2, 0.1, 0.3], [-0.2, -0.1, -0.3]])
    m = pose2.mean(pose2.retract_many(p, xi), start=pose2.retract(p, np.array([0.3, -0.2, 0.4])))
    assert np.allclose(pose2.local(p, m), 0.0, atol=1e-8)


def test_two_beacon_mode_masses_match_grid_reference():
    # fixed seed; each mode's mass within 0.05 of the grid reference (0.559 / 0.441)
    figures = _range_only.run_range_only(n_particles=500, seed=0, grid=121,
                                         options=NBPOptions(bandwidth=0.05))
    assert abs(figures["reference_mass_upper"] - 0.559) < 0.01
    assert figures["mass_error"] < 0.05, figures["mass_error"]


def _plaza_or_skip():
    from gpfactors.datasets import plaza

    try:
        return plaza("Plaza2")
    except FileNotFoundError as err:
        pytest.skip(f"the gtsam wheel lacks the Plaza2 files: {err}")


def test_plaza2_conventions():
    data = _plaza_or_skip()
    assert sorted(data.beacons) == [0, 1, 5, 6]
    assert set(np.unique(data.ranges[:, 1]).astype(int)) == {0, 1, 5, 6}
    assert len(data.ground_truth) == len(data.odometry) + 1
    # dead reckoning from pi + the first GT heading follows GT over the first 100 steps (10 s)
    poses = data.dead_reckoning(100)
    xy = np.array([p.translation() for p in poses])
    assert np.max(np.linalg.norm(xy - data.ground_truth[:101, 1:3], axis=1)) < 0.2
    heading = np.array([p.theta() for p in poses])
    diff = np.angle(np.exp(1j * (heading - np.pi - data.ground_truth[:101, 3])))
    assert np.max(np.abs(diff)) < 0.1  # the odometry heading drifts ~7e-4 rad per step at the start
    # each range belongs to the first pose whose step ends at or after it
    idx = data.range_pose_index()
    t_steps = data.odometry[:, 0]
    assert np.all(t_steps[idx - 1] >= data.ranges[:, 0] - 1e-9) or idx.max() == len(t_steps)
    assert np.all(t_steps[np.maximum(idx - 2, 0)][idx >= 2] < data.ranges[idx >= 2, 0])
