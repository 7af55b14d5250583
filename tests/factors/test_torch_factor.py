"""TorchFactor / @torch_factor: residuals written as torch functions, Jacobians by torch.func.

Six residuals of different shapes run through the shared factor contract (``FactorContract``)
plus this file's stricter checks: Jacobians equal central differences to 1e-7 (batched and
through ``linearize``), batched equals looped, ``optimize`` and gtsam's LM reach the same
optimum. Then whitening by every kind of gtsam noise model, stacking in ``optimize``,
``gtsam.Marginals``, ``nbp``, the Gibbs sampler, and bad input.
"""

import gtsam
import numpy as np
import pytest
import torch
from factor_contract import STEP, FactorContract, relative_error
from gtsam.symbol_shorthand import L, P, X

from gpfactors.factors import BatchedFactor, TorchFactor, TorchResidual, torch_factor
from gpfactors.inference import (DirichletProcessPrior, FactorLikelihood, GibbsSampler, NBPOptions, OptimizeOptions,
                                 nbp, optimize, optimize_with_info, run_gibbs)
from gpfactors.inference.graph_evaluator import GraphEvaluator

STRICT_RTOL = 1e-7
DT = 0.1
NM = gtsam.noiseModel
ME = gtsam.noiseModel.mEstimator

_R = np.random.default_rng(3).normal(size=(3, 3))
COVARIANCE = _R @ _R.T + 0.3 * np.eye(3)


# ---- the residuals ---------------------------------------------------------------------
@torch_factor(dims=(1,), m=1)
def beacon_range(x, *, z):
    """Scalar: the range from a 1-D position to a beacon 1 m above the origin (a 0-d result)."""
    return torch.sqrt(1.0 + x[0] ** 2) - z[0]


def pendulum_step_np(x):
    theta, omega = x[..., 0], x[..., 1]
    return np.stack([theta + DT * omega, omega + DT * (-9.81 * np.sin(theta) - 0.3 * omega)], axis=-1)


PENDULUM_SIGMAS = np.array([0.05, 0.2])


@torch_factor(dims=(2, 2), m=2, constants={"u": (1,)})
def pendulum(x0, x1, *, u):
    """Vector: damped pendulum dynamics with a torque u."""
    theta, omega = x0[0], x0[1]
    step = torch.stack([theta + DT * omega, omega + DT * (-9.81 * torch.sin(theta) - 0.3 * omega + u[0])])
    return x1 - step


@pendulum.sampler(1)
def _draw_next(x0, *, rng, u):
    step = pendulum_step_np(x0)
    step[:, 1] += DT * u[0]
    return step + PENDULUM_SIGMAS * rng.standard_normal(step.shape)


def three_keys(a, b, c, *, w):
    """Several keys (1-D, 2-D, 1-D) and a residual longer than their total dimension (forward mode)."""
    return torch.stack([a[0] * b[0] - w[0], torch.sin(b[1]) + c[0], a[0] ** 2 - c[0] * b[0], torch.exp(0.3 * c[0]),
                        w[1] * (b[0] - b[1])])


def between(x0, x1, *, z):
    return x1 - x0 - z


def warped(x, *, z):
    """Nonlinear 3-D measurement, for the full-covariance case."""
    return torch.stack([x[0] * x[1], torch.sin(x[2]) + x[0], x[1] + 0.5 * x[2] ** 2]) - z


def prior(x, *, z):
    return x - z


# ---- the contract, per residual --------------------------------------------------------
class StrictChecks(FactorContract):
    """The contract plus this issue's checks (1e-7 Jacobians, looped, optimum)."""

    def test_jacobians_match_central_differences_to_1e7(self):
        factor = self.make_factor()
        for seed in range(3):
            batch = self.make_batch(factor, 5, seed=seed)
            _, jac = factor.residual(batch, jacobians=True)
            for J, Jnum in zip(jac, self.numerical_jacobians(factor, batch)):
                assert relative_error(J[0], Jnum) < STRICT_RTOL
            linear = gtsam.JacobianFactor(factor.linearize(self.values_of(batch, 0)))
            A, b = linear.jacobian()
            assert relative_error(A, np.hstack(self.numerical_jacobians(factor, batch))) < STRICT_RTOL
            np.testing.assert_allclose(b, -factor.residual(batch)[0][0], rtol=1e-12, atol=1e-12)

    def test_batched_equals_looped(self):
        factor = self.make_factor()
        S = 6
        batch = self.make_batch(factor, S, seed=8)
        r, jac = factor.residual(batch, jacobians=True)
        for s in range(S):
            one = {k: v[s:s + 1] for k, v in batch.items()}
            r1, jac1 = factor.residual(one, jacobians=True)
            np.testing.assert_allclose(r[s], r1[0], rtol=1e-12, atol=1e-13)
            for J, J1 in zip(jac, jac1):
                np.testing.assert_allclose(J[s], J1[0], rtol=1e-12, atol=1e-13)
            # the gtsam callback path (what LM and Marginals call) gives the same
            linear = gtsam.JacobianFactor(factor.linearize(self.values_of(batch, s)))
            np.testing.assert_allclose(linear.jacobian()[0], np.hstack([J[s] for J in jac]), rtol=1e-12, atol=1e-13)

    def test_optimize_and_gtsam_lm_reach_the_same_optimum(self):
        factor = self.make_factor()
        graph = gtsam.NonlinearFactorGraph()
        graph.add(factor)
        start = self.make_batch(factor, 1, seed=4)
        anchor = self.make_batch(factor, 1, seed=9)
        for k in factor.key_list:  # weak priors make every problem well posed
            graph.add(gtsam.PriorFactorVector(k, anchor[k][0], NM.Isotropic.Sigma(factor.key_dims[k], 2.0)))
        initial = self.values_of(start, 0)
        ours = optimize(graph, initial, OptimizeOptions(relative_error_tol=1e-14, absolute_error_tol=1e-14))
        params = gtsam.LevenbergMarquardtParams()
        params.setRelativeErrorTol(1e-14)
        params.setAbsoluteErrorTol(1e-14)
        theirs = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
        assert graph.error(ours) <= graph.error(initial)
        for k in factor.key_list:
            np.testing.assert_allclose(ours.atVector(k), theirs.atVector(k), atol=1e-6)
        assert graph.error(ours) == pytest.approx(graph.error(theirs), rel=1e-9, abs=1e-12)


class TestScalarResidual(StrictChecks):
    def make_factor(self):
        return beacon_range(X(0), z=[1.4], noise_model=NM.Isotropic.Sigma(1, 0.1))

    def test_is_decorated_and_scalar(self):
        factor = self.make_factor()
        assert isinstance(beacon_range, TorchResidual) and beacon_range.__name__ == "beacon_range"
        assert factor.residual_dim == 1 and factor.kernel.mode == "reverse"
        assert beacon_range.residual(torch.tensor([0.0], dtype=torch.float64), z=torch.tensor([1.0])).ndim == 0


class TestVectorResidualWithSampler(StrictChecks):
    def make_factor(self):
        return pendulum(X(0), X(1), u=[0.3], noise_model=NM.Diagonal.Sigmas(PENDULUM_SIGMAS))

    def test_sample_targets_come_from_the_sampler(self):
        factor = self.make_factor()
        assert factor.sample_targets == (X(1),)
        with pytest.raises(NotImplementedError):
            factor.sample(X(0), {X(1): np.zeros((3, 2))}, 0)


class TestSeveralKeysForwardMode(StrictChecks):
    def make_factor(self):
        return TorchFactor([X(0), X(1), L(2)], [1, 2, 1], three_keys, w=[0.3, 2.0])

    def test_forward_mode_is_picked_for_a_tall_jacobian(self):
        factor = self.make_factor()
        assert factor.residual_dim == 5 and factor.kernel.mode == "forward"
        reverse = TorchFactor([X(0), X(1), L(2)], [1, 2, 1], three_keys, jacobian="reverse", w=[0.3, 2.0])
        assert reverse.kernel.mode == "reverse"
        batch = self.make_batch(factor, 4, seed=1)
        for J, Jr in zip(factor.residual(batch, True)[1], reverse.residual(batch, True)[1]):
            np.testing.assert_allclose(J, Jr, rtol=1e-13, atol=1e-14)


class TestRobustNoiseModel(StrictChecks):
    scale = 0.5  # whitened errors on both sides of the Huber threshold

    def make_factor(self):
        base = NM.Gaussian.Covariance(np.array([[0.5, 0.1], [0.1, 0.3]]))
        return TorchFactor([X(0), X(1)], [2, 2], between, NM.Robust.Create(ME.Huber.Create(1.0), base),
                           z=[0.3, -0.2])

    def test_error_is_gtsams_robust_error(self):
        factor = self.make_factor()
        theirs = gtsam.BetweenFactorVector(X(0), X(1), np.array([0.3, -0.2]), factor.noise_model)
        batch = self.make_batch(factor, 20, seed=6)
        whitened = np.array([np.linalg.norm(factor.noise_model.noise().whiten(batch[X(1)][s] - batch[X(0)][s]
                                                                             - [0.3, -0.2])) for s in range(20)])
        assert whitened.min() < 1.0 < whitened.max()  # both branches of Huber
        for s in range(20):
            values = self.values_of(batch, s)
            assert factor.error(values) == pytest.approx(theirs.error(values), rel=1e-12, abs=1e-15)


class TestFullCovariance(StrictChecks):
    def make_factor(self):
        return TorchFactor([X(0)], [3], warped, NM.Gaussian.Covariance(COVARIANCE), z=[0.2, 0.1, -0.3])

    def test_error_is_the_mahalanobis_distance(self):
        factor = self.make_factor()
        x = np.array([0.3, -0.4, 0.8])
        e = np.array([x[0] * x[1], np.sin(x[2]) + x[0], x[1] + 0.5 * x[2] ** 2]) - [0.2, 0.1, -0.3]
        values = gtsam.Values()
        values.insert(X(0), x)
        assert factor.error(values) == pytest.approx(0.5 * e @ np.linalg.solve(COVARIANCE, e), rel=1e-12)


class TestLinearPriorIsGtsamsPriorFactor(StrictChecks):
    def make_factor(self):
        return TorchFactor([X(0)], [3], prior, NM.Gaussian.Covariance(COVARIANCE), z=[0.2, 0.1, -0.3])

    def equivalent_gtsam_factor(self, factor):
        return gtsam.PriorFactorVector(X(0), np.array([0.2, 0.1, -0.3]), NM.Gaussian.Covariance(COVARIANCE))


# ---- whitening like gtsam, for every kind of model ---------------------------------------
ROBUST = [ME.Huber.Create(0.8), ME.Cauchy.Create(0.5), ME.Tukey.Create(2.0), ME.Welsch.Create(1.2),
          ME.GemanMcClure.Create(1.1), ME.DCS.Create(1.5), ME.Fair.Create(0.9), ME.L2WithDeadZone.Create(0.4),
          ME.Null.Create(),
          ME.Custom.Create(lambda s: 1.0 / (1.0 + s * s), lambda s: 0.5 * np.log1p(s * s))]
BASES = [NM.Unit.Create(3), NM.Isotropic.Sigma(3, 0.4), NM.Diagonal.Sigmas([0.3, 1.2, 0.7]),
         NM.Gaussian.Covariance(COVARIANCE)]


@pytest.mark.parametrize("model", BASES + [NM.Robust.Create(e, BASES[i % 4]) for i, e in enumerate(ROBUST)],
                         ids=lambda m: type(m).__name__ if not isinstance(m, NM.Robust)
                         else f"Robust-{type(m.robust()).__name__}")
def test_error_and_jacobian_equal_gtsams_for_every_noise_model(model):
    z = np.array([0.2, -0.1, 0.4])
    ours = TorchFactor([X(0)], [3], warped, model, z=z)
    rng = np.random.default_rng(0)
    for _ in range(12):
        x = rng.normal(scale=1.2, size=3)
        values = gtsam.Values()
        values.insert(X(0), x)
        e = np.array([x[0] * x[1], np.sin(x[2]) + x[0], x[1] + 0.5 * x[2] ** 2]) - z
        assert ours.error(values) == pytest.approx(model.loss(model.squaredMahalanobisDistance(e)), rel=1e-11,
                                                   abs=1e-14)
        batch = {X(0): x[None]}
        J = ours.residual(batch, jacobians=True)[1][0][0]
        Jnum = np.zeros((3, 3))
        for j in range(3):
            step = np.zeros(3)
            step[j] = STEP
            Jnum[:, j] = (ours.residual({X(0): (x + step)[None]})[0][0]
                          - ours.residual({X(0): (x - step)[None]})[0][0]) / (2 * STEP)
        assert relative_error(J, Jnum) < STRICT_RTOL


def test_robust_optimum_equals_gtsams_own_robust_factors():
    """Huber-robust line fit with outliers: TorchFactors and gtsam's factors, same minimum."""
    rng = np.random.default_rng(1)
    xs = np.linspace(-2, 2, 30)
    ys = 0.7 * xs - 0.2 + 0.05 * rng.normal(size=30)
    ys[[3, 17, 25]] += [3.0, -4.0, 2.5]
    model = NM.Robust.Create(ME.Huber.Create(1.345), NM.Isotropic.Sigma(1, 0.05))

    def line(theta, *, x, y):
        return theta[0] * x + theta[1] - y

    ours, theirs = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()
    for x, y in zip(xs, ys):
        ours.add(TorchFactor([X(0)], [2], line, model, x=x, y=y))
        # the same residual as a hand-written gtsam CustomFactor with the same robust model
        theirs.add(gtsam.CustomFactor(model, [X(0)], lambda f, v, H, x=x, y=y: _line_np(f, v, H, x, y)))
    initial = gtsam.Values()
    initial.insert(X(0), np.zeros(2))
    a = optimize(ours, initial, OptimizeOptions(relative_error_tol=1e-14, absolute_error_tol=1e-14))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    b = gtsam.LevenbergMarquardtOptimizer(theirs, initial, params).optimize()
    np.testing.assert_allclose(a.atVector(X(0)), b.atVector(X(0)), atol=1e-6)
    assert ours.error(a) == pytest.approx(theirs.error(b), rel=1e-9)
    assert abs(a.atVector(X(0))[0] - 0.7) < 0.05  # the outliers are down-weighted


def _line_np(factor, values, H, x, y):
    theta = values.atVector(factor.keys()[0])
    if H is not None:
        H[0] = np.array([[x, 1.0]])
    return np.array([theta[0] * x + theta[1] - y])


def test_constrained_and_mismatched_noise_models_are_rejected():
    with pytest.raises(ValueError, match="prior.*constrained"):
        TorchFactor([X(0)], [3], prior, NM.Constrained.All(3), z=np.zeros(3))
    with pytest.raises(ValueError, match="prior.*expected \\(2,\\)"):
        TorchFactor([X(0)], [3], prior, NM.Isotropic.Sigma(2, 1.0), z=np.zeros(3))
    with pytest.raises(ValueError, match="noise_model must be a gtsam noise model"):
        TorchFactor([X(0)], [3], prior, "unit", residual_dim=3, z=np.zeros(3))


# ---- stacking in optimize ------------------------------------------------------------------
def pendulum_chain(n, seed=0, factory=pendulum):
    rng = np.random.default_rng(seed)
    truth = np.zeros((n + 1, 2))
    truth[0] = [1.0, 0.0]
    controls = 0.5 * np.sin(0.1 * np.arange(n))
    for t in range(n):
        truth[t + 1] = pendulum_step_np(truth[t]) + [0.0, DT * controls[t]]
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for t in range(n + 1):
        z = truth[t, 0] + 0.05 * rng.normal()
        graph.add(angle(X(t), z=[z]))
        initial.insert(X(t), truth[t] + rng.normal(scale=[0.1, 0.3]))
    for t in range(n):
        sigmas = PENDULUM_SIGMAS * (1.0 + 0.5 * (t % 3))  # a different noise model per factor
        graph.add(factory(X(t), X(t + 1), u=[controls[t]], noise_model=NM.Diagonal.Sigmas(sigmas)))
    return graph, initial


@torch_factor(dims=(2,), m=1, noise_model=NM.Isotropic.Sigma(1, 0.05))
def angle(x, *, z):
    return x[:1] - z


def test_factors_of_one_function_stack_and_evaluate_like_gtsam():
    graph, initial = pendulum_chain(40)
    evaluator = GraphEvaluator(graph)
    assert len(evaluator.stacks) == 2 and evaluator.stacked_factor_count == graph.size()
    assert evaluator.error(initial) == pytest.approx(graph.error(initial), rel=1e-12)
    ours, theirs = evaluator.linearize(initial), graph.linearize(initial)
    H_ours, H_theirs = ours.augmentedHessian(), theirs.augmentedHessian()
    np.testing.assert_allclose(H_ours, H_theirs, rtol=1e-10, atol=1e-10 * np.abs(H_theirs).max())


def test_stacks_split_by_function_and_noise_kind():
    graph, initial = pendulum_chain(6)
    graph.add(TorchFactor([X(0), X(1)], [2, 2], between, NM.Isotropic.Sigma(2, 1.0), z=[0.0, 0.0]))
    graph.add(TorchFactor([X(1), X(2)], [2, 2], between, NM.Isotropic.Sigma(2, 1.0), z=[0.0, 0.1]))
    robust = NM.Robust.Create(ME.Huber.Create(1.0), NM.Isotropic.Sigma(2, 1.0))
    graph.add(TorchFactor([X(2), X(3)], [2, 2], between, robust, z=[0.0, 0.0]))
    graph.add(TorchFactor([X(3), X(4)], [2, 2], between, robust, z=[0.1, 0.0]))
    evaluator = GraphEvaluator(graph)
    sizes = sorted(len(st.factors) for st in evaluator.stacks)
    assert sizes == [2, 2, 6, 7]
    assert evaluator.error(initial) == pytest.approx(graph.error(initial), rel=1e-12)


def test_stacked_optimize_equals_unstacked_and_gtsam_lm():
    graph, initial = pendulum_chain(60)
    opts = OptimizeOptions(relative_error_tol=1e-12, absolute_error_tol=1e-12)
    stacked, info = optimize_with_info(graph, initial, opts)
    single = optimize(graph, initial, opts.replace(stack_factors=False))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    theirs = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    assert info.engine == "python" and graph.error(stacked) < 0.1 * graph.error(initial)
    for t in range(61):
        np.testing.assert_allclose(stacked.atVector(X(t)), single.atVector(X(t)), atol=1e-9)
        np.testing.assert_allclose(stacked.atVector(X(t)), theirs.atVector(X(t)), atol=1e-6)


def test_marginals_equal_those_of_gtsams_own_factors():
    ours, theirs, initial = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph(), gtsam.Values()
    cov = NM.Gaussian.Covariance(COVARIANCE)
    for t in range(5):
        z = np.array([0.1 * t, -0.2, 0.3])
        ours.add(TorchFactor([X(t)], [3], prior, NM.Diagonal.Sigmas([0.5, 0.4, 0.9]), z=z))
        theirs.add(gtsam.PriorFactorVector(X(t), z, NM.Diagonal.Sigmas([0.5, 0.4, 0.9])))
        initial.insert(X(t), np.zeros(3))
        if t:
            ours.add(TorchFactor([X(t - 1), X(t)], [3, 3], between, cov, z=[0.1, 0.0, -0.1]))
            theirs.add(gtsam.BetweenFactorVector(X(t - 1), X(t), np.array([0.1, 0.0, -0.1]), cov))
    a, b = optimize(ours, initial), optimize(theirs, initial)
    ma, mb = gtsam.Marginals(ours, a), gtsam.Marginals(theirs, b)
    for t in range(5):
        np.testing.assert_allclose(a.atVector(X(t)), b.atVector(X(t)), atol=1e-9)
        np.testing.assert_allclose(ma.marginalCovariance(X(t)), mb.marginalCovariance(X(t)), rtol=1e-9, atol=1e-12)


# ---- NBP and Gibbs ----------------------------------------------------------------------------
def random_walk(x0, x1, *, z):
    return x1 - x0 - z


@pytest.mark.parametrize("with_sampler", [True, False], ids=["sampler", "laplace"])
def test_nbp_on_torch_factors_matches_the_gaussian_posterior(with_sampler):
    T, sigma = 6, np.array([0.4, 0.3])
    samplers = (lambda k: {k: lambda x0, *, rng, z: x0 + z + sigma * rng.standard_normal(x0.shape)}) \
        if with_sampler else (lambda k: None)
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    rng = np.random.default_rng(2)
    for t in range(T):
        initial.insert(X(t), np.zeros(2))
        graph.add(TorchFactor([X(t)], [2], prior, NM.Isotropic.Sigma(2, 0.8), z=rng.normal(size=2)))
        if t:
            graph.add(TorchFactor([X(t - 1), X(t)], [2, 2], random_walk, NM.Diagonal.Sigmas(sigma),
                                  samplers=samplers(X(t)), z=[0.1, -0.1]))
    mean = optimize(graph, initial)
    marginals = gtsam.Marginals(graph, mean)
    beliefs = nbp(graph, initial, n_particles=400, seed=0, options=NBPOptions(message_mode="laplace"))
    for t in range(T):
        cov = marginals.marginalCovariance(X(t))
        sd = np.sqrt(np.diag(cov))
        assert np.max(np.abs(beliefs[X(t)].mean() - mean.atVector(X(t))) / sd) < 0.15
        assert np.max(np.abs(np.diag(beliefs[X(t)].covariance()) / np.diag(cov) - 1.0)) < 0.2


def test_gibbs_assigns_points_to_the_right_line_through_factor_likelihood():
    rng = np.random.default_rng(0)
    lines = np.array([[1.0, 0.0], [-1.0, 1.0]])  # y = a x + b
    n = 60
    truth = rng.integers(0, 2, size=n)
    xs = rng.uniform(-2, 2, size=n)
    ys = lines[truth, 0] * xs + lines[truth, 1] + 0.1 * rng.normal(size=n)
    points = np.stack([xs, ys], axis=1)

    def line_fit(point, theta):
        return torch.stack([(point[1] - theta[0] * point[0] - theta[1]) / 0.1])

    factor = TorchFactor([P(0), L(0)], [2, 2], line_fit)
    likelihoods = {j: [FactorLikelihood(j, factor, {P(0): points}, {L(0): lines[j]})] for j in range(2)}
    lik = likelihoods[0][0]
    r = (ys - xs - 0.0) / 0.1
    np.testing.assert_allclose(lik.point_log_density, -0.5 * r**2, rtol=1e-12)
    sampler = GibbsSampler(n, [DirichletProcessPrior(1.0)], likelihoods)
    state, infos = run_gibbs(sampler, rng.integers(0, 2, size=n), 5, rng=1)
    assert np.mean(state.z == truth) > 0.95
    assert infos[-1].log_joint == pytest.approx(sampler.log_joint())
    with pytest.raises(ValueError, match="neither data nor parameters"):
        FactorLikelihood(0, factor, {P(0): points}, {})


# ---- bad input ---------------------------------------------------------------------------------
def test_wrong_shape_is_a_value_error_at_build():
    def short(x, *, z):
        return x[:2] - z[:2]

    with pytest.raises(ValueError, match=r"TorchFactor 'short' on keys \[x0\]: residual returned shape \(2,\), "
                                         r"expected \(3,\)"):
        TorchFactor([X(0)], [3], short, NM.Isotropic.Sigma(3, 1.0), z=np.zeros(3))

    @torch_factor(dims=(2,), m=3)
    def too_short(x):
        return x * 2.0

    with pytest.raises(ValueError, match="'too_short'.*residual returned shape"):
        too_short(X(0))

    def matrix(x):
        return torch.outer(x, x)

    with pytest.raises(ValueError, match=r"'matrix'.*returned shape \(2, 2\)"):
        TorchFactor([X(0)], [2], matrix)


def test_non_float64_or_non_tensor_result_is_a_value_error_at_build():
    def single_precision(x):
        return x.float() * 2

    with pytest.raises(ValueError, match="'single_precision'.*torch.float32.*expected torch.float64"):
        TorchFactor([X(0)], [2], single_precision)

    def as_numpy(x):
        return np.zeros(2)

    with pytest.raises(ValueError, match="'as_numpy'.*"):
        TorchFactor([X(0)], [2], as_numpy)


def test_nan_residual_is_a_value_error_at_first_evaluation():
    def log_of(x):
        return torch.log(x)

    factor = TorchFactor([X(0)], [2], log_of)  # finite at the probe point
    values = gtsam.Values()
    values.insert(X(0), np.array([0.5, -1.0]))
    with pytest.raises(ValueError, match=r"'log_of' on keys \[x0\]: residual is not finite.*at finite values"):
        factor.error(values)
    with pytest.raises(ValueError, match="'log_of'.*not finite"):
        factor.log_potential({X(0): np.array([[1.0, 1.0], [0.5, -1.0]])})

    def kink(x):
        return torch.sqrt(x)

    sqrt_factor = TorchFactor([X(0)], [2], kink)
    with pytest.raises(ValueError, match="'kink'.*Jacobian of the residual is not finite"):
        sqrt_factor.residual({X(0): np.array([[1.0, 0.0]])}, jacobians=True)
    # in optimize's stacked path the graph evaluator names the factor
    graph = gtsam.NonlinearFactorGraph()
    for t in range(3):
        graph.add(TorchFactor([X(t)], [2], log_of))
    initial = gtsam.Values()
    for t in range(3):
        initial.insert(X(t), np.array([0.5, -1.0 if t == 1 else 1.0]))
    with pytest.raises(ValueError, match=r"TorchFactor 'log_of' on keys \['x1'\]|'log_of'.*not finite"):
        optimize(graph, initial)


def test_constant_of_the_wrong_shape_is_a_value_error_naming_it():
    with pytest.raises(ValueError, match=r"'pendulum' on keys \[x0, x1\]: constant 'u' must have shape \(1,\), "
                                         r"got \(2,\)"):
        pendulum(X(0), X(1), u=[0.1, 0.2])
    with pytest.raises(ValueError, match="'pendulum'.*constant 'u'.* not given"):
        pendulum(X(0), X(1))
    # undeclared shapes: the probe evaluation fails and the error lists the constants
    with pytest.raises(ValueError, match=r"TorchFactor 'between' on keys \[x0, x1\]: residual failed on a probe "
                                         r"evaluation .*constants z: \(3,\)"):
        TorchFactor([X(0), X(1)], [2, 2], between, z=[0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="'between'.*constant 'z' contains NaN"):
        TorchFactor([X(0), X(1)], [2, 2], between, z=[0.1, np.nan])
    with pytest.raises(ValueError, match="'between'.*constant 'w' is not an argument of the residual"):
        TorchFactor([X(0), X(1)], [2, 2], between, z=[0.1, 0.2], w=[1.0])
    with pytest.raises(ValueError, match="'between'.*needs the constant 'z'"):
        TorchFactor([X(0), X(1)], [2, 2], between)


def test_bad_keys_dims_and_functions():
    with pytest.raises(ValueError, match="residual must be a callable"):
        TorchFactor([X(0)], [2], "x - z")
    with pytest.raises(ValueError, match="keys and dims must have equal length"):
        TorchFactor([X(0), X(1)], [2], between, z=[0.0, 0.0])
    with pytest.raises(ValueError, match="dims must be positive"):
        TorchFactor([X(0), X(1)], [2, 0], between, z=[0.0, 0.0])
    with pytest.raises(ValueError, match="keys must be gtsam keys"):
        TorchFactor([-1, X(1)], [2, 2], between, z=[0.0, 0.0])
    with pytest.raises(ValueError, match="keys must be distinct"):
        TorchFactor([X(0), X(0)], [2, 2], between, z=[0.0, 0.0])
    with pytest.raises(ValueError, match="takes 2 positional argument.*3 key"):
        TorchFactor([X(0), X(1), X(2)], [2, 2, 2], between, z=[0.0, 0.0])
    with pytest.raises(ValueError, match="jacobian must be one of"):
        TorchFactor([X(0)], [2], prior, jacobian="numeric", z=[0.0, 0.0])
    with pytest.raises(ValueError, match="expected 2 key"):
        pendulum(X(0), u=[0.1])

    def branchy(x):
        if x[0] > 0:  # Python control flow on a tensor value: not vectorizable
            return x
        return -x

    with pytest.raises(ValueError, match="'branchy'.*(probe|torch.func)"):
        TorchFactor([X(0)], [2], branchy)


def test_sampler_output_is_checked():
    bad = TorchFactor([X(0), X(1)], [2, 2], random_walk, samplers={X(1): lambda x0, *, rng, z: x0[:, :1]},
                      z=[0.0, 0.0])
    with pytest.raises(ValueError, match="sampler for key x1 returned shape \\(3, 1\\), expected \\(3, 2\\)"):
        bad.sample(X(1), {X(0): np.zeros((3, 2))}, 0)
    with pytest.raises(ValueError, match="samplers has key"):
        TorchFactor([X(0), X(1)], [2, 2], random_walk, samplers={X(5): lambda *a, **k: None}, z=[0.0, 0.0])


def test_evaluation_runs_on_one_torch_thread_and_restores_the_callers():
    import sys

    module = sys.modules["gpfactors.factors.torch_factor"]  # the package name is the decorator
    seen = []

    def spy(x):
        seen.append(torch.get_num_threads())
        return x * 2.0

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        factor = TorchFactor([X(0)], [2], spy)
        factor.residual({X(0): np.ones((5, 2))}, jacobians=True)
        values = gtsam.Values()
        values.insert(X(0), np.ones(2))
        factor.linearize(values)
        assert seen and set(seen) == {module.EVALUATION_THREADS} and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_decorated_factory_accepts_a_key_list_and_shares_its_kernel():
    a = pendulum([X(0), X(1)], u=[0.1])
    b = pendulum(X(1), X(2), u=[0.2])
    assert isinstance(a, TorchFactor) and isinstance(a, BatchedFactor) and isinstance(a, gtsam.CustomFactor)
    assert a.kernel is b.kernel and a.stack_key() == b.stack_key()
    assert a.key_list == (X(0), X(1)) and a.name == "pendulum"
    assert "pendulum" in repr(pendulum) and "x0" in repr(a)
