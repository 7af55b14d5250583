"""Gates (Eq. 7), the gating prior factor, gating optimization (Eq. 19), GP expert
factors and the Eq. 20 mixture predictor."""

import numpy as np
import pytest
from scipy import stats

from gpfactors.inference import AssignmentFactor, DirichletProcessPrior, GibbsSampler, run_gibbs
from gpfactors.models.cloth.experts import GPExpertFactor
from gpfactors.models.cloth.gating import GatingPrior, fit_gating_lengthscales, log_gates
from gpfactors.models.gp.regression import ExactGPPredictor
from gpfactors.models.gp.kernels import NumpyRBF
from gpfactors.models.gp.threads import limited_threads
from gpfactors.models.cloth.mixture_predictor import MixtureGPPredictor, combine_expert_predictions


def dense_log_marginal(kernel, noise, w, X, Y):
    """log of Eq. 13 by a dense multivariate normal per output (the reference)."""
    K = kernel(X, X) + noise * np.eye(len(X))
    return sum(stats.multivariate_normal(np.zeros(len(X)), K / w[d] ** 2).logpdf(Y[:, d]) for d in range(Y.shape[1]))


def test_gp_expert_factor_scores_equal_dense_marginal_likelihoods():
    rng = np.random.default_rng(0)
    n, q, D = 14, 2, 3
    X = rng.normal(size=(n, q))
    Y = np.sin(X @ rng.normal(size=(q, D))) + 0.1 * rng.normal(size=(n, D))
    kern = NumpyRBF(np.array([0.8, 1.3]))
    w = np.array([1.0, 2.0, 0.5])
    f = GPExpertFactor(0, kern, 0.05, w, X, Y)
    assert isinstance(f, AssignmentFactor)
    z = np.where(np.arange(n) < 9, 0, 1)
    f.reset(z)
    members = list(range(9))
    assert f.log_value() == pytest.approx(dense_log_marginal(kern, 0.05, w, X[members], Y[members]), abs=1e-8)
    # score a single point and a block; add / remove keep the cache equal to a fresh one
    for block in ([10], [11, 12, 13]):
        s = f.log_score(np.array(block), np.array([0]))[0]
        ref = dense_log_marginal(kern, 0.05, w, X[members + block], Y[members + block]) - f.log_value()
        assert s == pytest.approx(ref, abs=1e-8)
    f.add(np.array([10]), 0)
    members.append(10)
    assert f.log_value() == pytest.approx(dense_log_marginal(kern, 0.05, w, X[members], Y[members]), abs=1e-8)
    for i in (3, 0, 10):
        f.remove(np.array([i]), 0)
        members.remove(i)
        assert f.log_value() == pytest.approx(dense_log_marginal(kern, 0.05, w, X[members], Y[members]), abs=1e-8)
    f.remove(np.array([1, 2]), 0)
    members = [m for m in members if m not in (1, 2)]
    assert f.log_value() == pytest.approx(dense_log_marginal(kern, 0.05, w, X[members], Y[members]), abs=1e-8)


def test_log_gates_are_normalized_and_never_nan_far_away():
    rng = np.random.default_rng(1)
    X = np.vstack([rng.normal(-3, 0.3, (20, 2)), rng.normal(3, 0.3, (20, 2))])
    labels = np.repeat([0, 1], 20)
    Z = np.array([[-3.0, 0.0], [3.0, 0.0], [0.0, 0.0], [1e4, 1e4], [-1e4, -1e4]])
    lg = log_gates(Z, X, labels, 2, np.array([0.5, 0.5]))
    P = np.exp(lg)
    assert np.isfinite(lg.max(1)).all()
    np.testing.assert_allclose(P.sum(1), 1.0, atol=1e-12)
    assert P[0, 0] > 0.999 and P[1, 1] > 0.999
    # far away: the naive ratio would be 0/0; the log-domain gate picks the nearest expert
    assert P[3, 1] == pytest.approx(1.0) and P[4, 0] == pytest.approx(1.0)


def test_gating_prior_is_equation_7():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(12, 2))
    phi = np.array([0.7, 1.1])
    z = rng.integers(0, 3, 12)
    prior = GatingPrior(X, phi, alpha=0.5)
    prior.reset(z)
    i = 5
    prior.remove(np.array([i]), int(z[i]))
    scores = prior.log_score(np.array([i]), np.array([0, 1, 2, 7]))
    k = np.exp(-0.5 * (((X[i] - X) / phi) ** 2).sum(1))
    k[i] = 0.0
    n_hat = [(12 - 1) * k[z == j].sum() / k.sum() for j in range(3)]
    np.testing.assert_allclose(np.exp(scores[:3]), n_hat, rtol=1e-10)
    assert scores[3] == pytest.approx(np.log(0.5))


def test_gating_optimization_moves_the_gates_towards_the_assignment():
    # two experts split along x0; x1 is irrelevant noise: the gate should learn a short
    # lengthscale on x0 relative to x1, and its objective must increase
    rng = np.random.default_rng(3)
    n_traj, T = 8, 25
    X = np.vstack([np.column_stack([np.linspace(-2, 2, T) + rng.normal(0, 0.1, T), rng.normal(0, 2, T)])
                   for _ in range(n_traj)])
    labels = (X[:, 0] > 0).astype(int)
    groups = np.repeat(np.arange(n_traj), T)
    start = np.array([5.0, 5.0])
    with limited_threads(1):
        _, obj0 = fit_gating_lengthscales(X, labels, groups, start, steps=0)
        phi, obj = fit_gating_lengthscales(X, labels, groups, start, steps=80, lr=0.1)
    assert obj > obj0 + 0.1
    assert phi[0] < phi[1]


def test_combine_expert_predictions_is_equation_20():
    gates = np.array([[0.25, 0.75], [1.0, 0.0]])
    means = np.array([[[1.0, 2.0], [3.0, 4.0]], [[5.0, 6.0], [7.0, 8.0]]])  # (K=2, S=2, D=2)
    var = np.array([[[1.0, 1.0], [2.0, 2.0]], [[4.0, 4.0], [9.0, 9.0]]])
    m, v = combine_expert_predictions(gates, means, var)
    np.testing.assert_allclose(m[0], 0.25 * means[0, 0] + 0.75 * means[1, 0])
    np.testing.assert_allclose(v[0], 0.25 ** 2 * var[0, 0] + 0.75 ** 2 * var[1, 0])
    np.testing.assert_allclose(m[1], means[0, 1])
    np.testing.assert_allclose(v[1], var[0, 1])


def make_mixture(rng):
    X = np.vstack([rng.normal(-1.5, 0.5, (15, 2)), rng.normal(1.5, 0.5, (15, 2))])
    Y = np.column_stack([np.sin(X[:, 0]), np.cos(X[:, 1]) * X[:, 0]])
    labels = np.repeat([0, 1], 15)
    experts = [ExactGPPredictor.from_data(NumpyRBF(np.array([1.0, 1.2])), X[labels == j], Y[labels == j], 0.01,
                                          np.array([1.0, 1.5])) for j in range(2)]
    return MixtureGPPredictor(experts, X, labels, np.array([1.0, 1.0])), experts


def test_mixture_predictor_matches_equation_20_and_its_jacobian_matches_finite_differences():
    rng = np.random.default_rng(4)
    mix, experts = make_mixture(rng)
    Z = np.array([[0.1, -0.2], [-1.0, 0.5], [1.4, 1.4]])
    P = mix.gates(Z)
    means = np.stack([e.mean_var(Z)[0] for e in experts])
    var = np.stack([e.mean_var(Z)[1] for e in experts])
    m_ref, v_ref = combine_expert_predictions(P, means, var)
    m, v = mix.mean_var(Z)
    np.testing.assert_allclose(m, m_ref, atol=1e-12)
    np.testing.assert_allclose(v, v_ref, atol=1e-12)
    np.testing.assert_allclose(np.stack([mix.mean_one(z) for z in Z]), m_ref, atol=1e-10)
    m2, v2, dm, dv = mix.mean_var_jacobian(Z)
    np.testing.assert_allclose(m2, m, atol=1e-12)
    m3, dm3 = mix.mean_jacobian(Z)  # the mean's part alone
    np.testing.assert_allclose(m3, m, atol=1e-12)
    np.testing.assert_allclose(dm3, dm, atol=1e-12)
    h = 1e-6
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        mp, vp = mix.mean_var(Z + e)
        mm, vm = mix.mean_var(Z - e)
        np.testing.assert_allclose(dm[:, :, k], (mp - mm) / (2 * h), atol=1e-6)
        np.testing.assert_allclose(dv[:, :, k], (vp - vm) / (2 * h), atol=1e-6)


def test_mixture_predictor_far_from_data_falls_back_to_the_nearest_expert():
    mix, experts = make_mixture(np.random.default_rng(5))
    Z = np.array([[300.0, 300.0], [-300.0, -300.0]])
    m, v = mix.mean_var(Z)
    assert np.isfinite(m).all() and np.isfinite(v).all()
    np.testing.assert_allclose(m[0], experts[1].mean_var(Z[:1])[0][0])
    np.testing.assert_allclose(m[1], experts[0].mean_var(Z[1:])[0][0])


def test_gibbs_with_gp_experts_separates_two_regimes():
    # two functions over the same inputs: no single GP explains both, so the GP-expert
    # factors (with the gating prior) recover the regimes from a random start, never
    # exceeding the capacity
    rng = np.random.default_rng(6)
    x = rng.uniform(-3, 3, 60)
    truth = np.repeat([0, 1], 30)
    y = np.where(truth == 0, np.sin(2 * x), 2.0 + 0.5 * x) + 0.02 * rng.normal(size=60)
    X, Y = x[:, None], y[:, None]
    kern = NumpyRBF(np.array([0.7]))

    def expert(label, rng_=None):
        return [GPExpertFactor(label, kern, 1e-3, np.array([1.0]), X, Y)]

    with limited_threads(1):
        sampler = GibbsSampler(60, [GatingPrior(X, np.array([0.5]), alpha=0.5)],
                               label_factors={0: expert(0), 1: expert(1)}, open_label=expert, capacity=40)
        state, infos = run_gibbs(sampler, rng.integers(0, 2, 60), 15, rng=7)
    assert all(max(i.sizes.values()) <= 40 for i in infos)
    assert all(np.isfinite(i.log_joint) for i in infos)
    # the gating prior may split a regime along x into local experts, but no expert
    # mixes the two regimes: every point's expert is dominated by its own regime
    purity = [np.mean(truth[state.z == j] == np.bincount(truth[state.z == j]).argmax()) for j in np.unique(state.z)]
    sizes = [np.sum(state.z == j) for j in np.unique(state.z)]
    assert np.average(purity, weights=sizes) > 0.85
    # a random assignment is far from pure (control)
    z0 = np.random.default_rng(8).integers(0, 2, 60)
    assert np.mean([np.mean(truth[z0 == j] == np.bincount(truth[z0 == j]).argmax()) for j in (0, 1)]) < 0.7
    assert infos[-1].log_joint > infos[0].log_joint
