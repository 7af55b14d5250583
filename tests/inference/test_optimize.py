"""optimize: same optimum and marginals as gtsam's LM on a graph mixing built-ins and ours."""

import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, P, X

from gpfactors.factors import BalancePrior, GPDynamicsFactor, LinearGaussianFactor, SmoothnessFactor
from gpfactors.inference import OptimizeInfo, OptimizeOptions, optimize, optimize_with_info

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "factors"))
from analytic_predictor import AnalyticPredictor  # noqa: E402

T, D = 8, 2


def pose_x_error(measured, this, values, H):
    """A user's own CustomFactor on a Pose2: its x coordinate equals ``measured``."""
    pose = values.atPose2(this.keys()[0])
    if H is not None:
        c, s = np.cos(pose.theta()), np.sin(pose.theta())
        H[0] = np.array([[c, -s, 0.0]])
    return np.array([pose.x() - measured])


def mixed_graph():
    """Pose2 SLAM loop (built-ins + a user CustomFactor) and a GP-dynamics chain (ours)."""
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    noise = gtsam.noiseModel.Diagonal.Sigmas([0.2, 0.2, 0.1])
    graph.add(gtsam.PriorFactorPose2(P(0), gtsam.Pose2(0, 0, 0), noise))
    odometry = [gtsam.Pose2(2, 0, 0), gtsam.Pose2(2, 0, np.pi / 2), gtsam.Pose2(2, 0, np.pi / 2), gtsam.Pose2(2, 0, np.pi / 2)]
    for i, odo in enumerate(odometry):
        graph.add(gtsam.BetweenFactorPose2(P(i), P(i + 1), odo, noise))
    graph.add(gtsam.BetweenFactorPose2(P(4), P(1), gtsam.Pose2(2, 0, np.pi / 2), noise))
    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, 0.3), [P(2)], lambda *a: pose_x_error(4.1, *a)))
    guesses = [(0.5, 0.0, 0.2), (2.3, 0.1, -0.2), (4.1, 0.1, 1.57), (4.0, 2.0, 3.14), (2.1, 2.1, -1.57)]
    for i, g in enumerate(guesses):
        initial.insert(P(i), gtsam.Pose2(*g))

    rng = np.random.default_rng(0)
    predictor = AnalyticPredictor(2 * D + 1, D, seed=7)
    measurements = np.cumsum(rng.normal(scale=0.3, size=(T, D)), axis=0)
    for t in range(T):
        graph.add(LinearGaussianFactor(X(t), np.eye(D), np.array([0.2, 0.3]), measured=measurements[t]))
        initial.insert(X(t), measurements[t] + rng.normal(scale=0.5, size=D))
    for t in range(1, T - 1):
        graph.add(GPDynamicsFactor.second_order(predictor, X(t - 1), X(t), X(t + 1), control=[0.1 * t]))
    for t in range(T - 1):
        graph.add(SmoothnessFactor(A(t), A(t + 1), 0.5, dim=1))
    for t in range(T):
        graph.add(LinearGaussianFactor(X(t), np.ones((1, D)), [0.1], z_key=A(t)))  # a_t = sum(x_t) + v
        initial.insert(A(t), np.array([0.5 * t]))
    graph.add(BalancePrior(X(0), D, [1], 0.05))
    return graph, initial


def gtsam_lm(graph, initial, **settings):
    params = gtsam.LevenbergMarquardtParams()
    for name, value in settings.items():
        getattr(params, name)(value)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    return optimizer.optimize(), optimizer


def max_difference(graph, a, b):
    """Largest |local coordinate| between two Values over the graph's keys."""
    delta = a.localCoordinates(b)
    return float(np.max(np.abs(np.concatenate([delta.at(k) for k in graph.keyVector()]))))


def test_same_optimum_and_marginals_as_gtsam_lm():
    graph, initial = mixed_graph()
    ours = optimize(graph, initial, OptimizeOptions(relative_error_tol=1e-12, absolute_error_tol=1e-12))
    theirs, _ = gtsam_lm(graph, initial, setRelativeErrorTol=1e-12, setAbsoluteErrorTol=1e-12)
    assert graph.error(ours) < 0.05 * graph.error(initial)
    assert max_difference(graph, ours, theirs) < 1e-6
    assert graph.error(ours) == pytest.approx(graph.error(theirs), rel=1e-9, abs=1e-12)
    ours_m, theirs_m = gtsam.Marginals(graph, ours), gtsam.Marginals(graph, theirs)
    for key in [P(0), P(3), X(0), X(4), A(7)]:
        np.testing.assert_allclose(ours_m.marginalCovariance(key), theirs_m.marginalCovariance(key),
                                   rtol=1e-6, atol=1e-10)


def test_default_schedule_follows_gtsam_iteration_by_iteration():
    graph, initial = mixed_graph()
    ours, info = optimize_with_info(graph, initial)
    theirs, optimizer = gtsam_lm(graph, initial)
    assert isinstance(info, OptimizeInfo)
    assert info.converged and info.reason == "converged"
    assert info.iterations == optimizer.iterations()
    assert info.errors[-1] == pytest.approx(optimizer.error(), rel=1e-9)
    assert info.lambdas[-1] == pytest.approx(optimizer.lambda_(), rel=1e-12)
    assert len(info.errors) == info.iterations + 1 == len(info.lambdas) == len(info.iteration_seconds) + 1
    assert all(b <= a for a, b in zip(info.errors, info.errors[1:]))
    assert max_difference(graph, ours, theirs) < 1e-8


def test_max_iterations_and_error_tol():
    graph, initial = mixed_graph()
    _, info = optimize_with_info(graph, initial, OptimizeOptions(max_iterations=1))
    assert info.iterations == 1 and not info.converged and info.reason == "max_iterations"
    same, info = optimize_with_info(graph, initial, OptimizeOptions(error_tol=1e12))
    assert info.iterations == 0 and info.reason == "error_tol"
    assert same.equals(initial, 0.0)


def test_extra_keys_in_initial_are_passed_through():
    graph, initial = mixed_graph()
    initial.insert(X(99), np.array([1.0, 2.0, 3.0]))
    result = optimize(graph, initial)
    np.testing.assert_array_equal(result.atVector(X(99)), [1.0, 2.0, 3.0])


def test_missing_key_is_a_value_error_naming_it():
    graph, initial = mixed_graph()
    initial.erase(X(3))
    with pytest.raises(ValueError, match="initial has no value for key.* x3"):
        optimize(graph, initial)


def test_bad_arguments():
    graph, initial = mixed_graph()
    with pytest.raises(ValueError, match="graph must be a gtsam.NonlinearFactorGraph"):
        optimize([graph], initial)
    with pytest.raises(ValueError, match="initial must be a gtsam.Values"):
        optimize(graph, {X(0): np.zeros(2)})
    with pytest.raises(ValueError, match="lambda_factor > 1"):
        OptimizeOptions(lambda_factor=1.0)
    with pytest.raises(ValueError, match="max_iterations"):
        OptimizeOptions(max_iterations=-1)
    with pytest.raises(ValueError, match="relative_error_tol"):
        OptimizeOptions(relative_error_tol=float("nan"))
    with pytest.raises(ValueError, match="options must be an OptimizeOptions"):
        optimize(graph, initial, {"max_iterations": 3})
    with pytest.raises(TypeError, match="unexpected keyword argument 'max_iteration'"):
        optimize(graph, initial, max_iteration=3)


def test_setting_keywords_and_return_info_are_deprecated_but_still_work():
    graph, initial = mixed_graph()
    reference, reference_info = optimize_with_info(graph, initial, OptimizeOptions(max_iterations=2))
    with pytest.warns(DeprecationWarning, match="OptimizeOptions"):
        values = optimize(graph, initial, max_iterations=2)
    assert isinstance(values, gtsam.Values) and values.equals(reference, 0.0)
    with pytest.warns(DeprecationWarning, match="optimize_with_info"):
        values, info = optimize(graph, initial, OptimizeOptions(max_iterations=2), return_info=True)
    assert values.equals(reference, 0.0) and info.errors == reference_info.errors
    with pytest.warns(DeprecationWarning, match="optimize_with_info"):
        assert isinstance(optimize(graph, initial, return_info=False), gtsam.Values)


def test_stacked_evaluation_equals_gtsam_graph_evaluation():
    from gpfactors.inference.graph_evaluator import GraphEvaluator

    graph, initial = mixed_graph()
    evaluator = GraphEvaluator(graph)
    # GP dynamics (distinct controls), measurements (distinct values), smoothness, a_t maps
    assert evaluator.stacked_factor_count == (T - 2) + T + (T - 1) + T
    assert evaluator.error(initial) == pytest.approx(graph.error(initial), rel=1e-12)
    ours, theirs = evaluator.linearize(initial), graph.linearize(initial)
    assert ours.size() == theirs.size()
    H_ours, H_theirs = ours.augmentedHessian(), theirs.augmentedHessian()
    np.testing.assert_allclose(H_ours, H_theirs, rtol=1e-10, atol=1e-10 * np.abs(H_theirs).max())


def test_stacked_and_per_factor_optimize_agree():
    graph, initial = mixed_graph()
    stacked, info_s = optimize_with_info(graph, initial)
    single, info_1 = optimize_with_info(graph, initial, OptimizeOptions(stack_factors=False))
    assert info_s.iterations == info_1.iterations
    assert max_difference(graph, stacked, single) < 1e-9


def test_subclass_overriding_residual_is_not_stacked():
    from gpfactors.factors.base import stack_signature

    class Shifted(SmoothnessFactor):
        def residual(self, batch, jacobians=False):
            r, jac = super().residual(batch, jacobians)
            return r - 1.0, jac

    plain, shifted = SmoothnessFactor(A(0), A(1), 0.5, dim=1), Shifted(A(0), A(1), 0.5, dim=1)
    assert stack_signature(plain) is not None and stack_signature(shifted) is None
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for t in range(4):
        graph.add(Shifted(A(t), A(t + 1), 0.5, dim=1))
        initial.insert(A(t), np.zeros(1))
    initial.insert(A(4), np.zeros(1))
    graph.add(BalancePrior(A(0), 1, [0], 0.1))
    result = optimize(graph, initial)
    np.testing.assert_allclose(result.atVector(A(4)) - result.atVector(A(0)), [4 * 0.5], atol=1e-6)


def test_nan_initial_value_is_a_value_error_naming_the_factor():
    graph, initial = mixed_graph()
    initial.update(X(2), np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match=r"non-finite residual|not finite"):
        optimize(graph, initial)
