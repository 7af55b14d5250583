"""GPDynamicsFactor: contract tests (analytic and trained-GP predictors) and bad input."""

import gtsam
import numpy as np
import pytest
from analytic_predictor import AnalyticPredictor
from factor_contract import FactorContract
from gtsam.symbol_shorthand import U, X

from gpfactors.factors import GPDynamicsFactor

D, U_DIM = 3, 2


class TestSecondOrderWithControl(FactorContract):
    """CGPDM case: x_{t+1} | x_{t-1}, x_t with a fixed control, delta on x_t."""

    def make_factor(self):
        predictor = AnalyticPredictor(2 * D + U_DIM, D, seed=1)
        return GPDynamicsFactor.second_order(predictor, X(0), X(1), X(2), control=np.array([0.3, -0.2]))


class TestKeysOnlyNoDelta(FactorContract):
    """Imitation DBN case: s_{t+1} | s_t, a_t (different dims), no delta."""

    def make_factor(self):
        predictor = AnalyticPredictor(D + 2, D, seed=2)
        return GPDynamicsFactor(predictor, X(1), [X(0), U(0)], input_dims=[D, 2])


class TestBaseOutsideInputs(FactorContract):
    """Delta on a key that is not a GP input (it becomes an extra factor key)."""

    def make_factor(self):
        predictor = AnalyticPredictor(2, D, seed=3)
        return GPDynamicsFactor(predictor, X(2), [U(0)], input_dims=[2], base=X(1))


def test_second_order_layout():
    f = TestSecondOrderWithControl().make_factor()
    assert f.key_list == (X(2), X(0), X(1))
    assert f.inputs == (X(0), X(1)) and f.base == X(1) and f.sample_targets == (X(2),)
    Z = f.gp_inputs({X(0): np.ones((2, D)), X(1): 2 * np.ones((2, D)), X(2): np.zeros((2, D))})
    np.testing.assert_array_equal(Z[1], [1, 1, 1, 2, 2, 2, 0.3, -0.2])


def test_residual_is_the_whitened_delta():
    f = TestSecondOrderWithControl().make_factor()
    rng = np.random.default_rng(0)
    batch = {k: rng.normal(size=(5, D)) for k in f.key_list}
    mean, var = f.predictor.mean_var(f.gp_inputs(batch))
    r, _ = f.residual(batch)
    np.testing.assert_allclose(r, (batch[X(2)] - batch[X(1)] - mean) / np.sqrt(var), rtol=1e-13)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(inputs=[X(0), X(1)], control=np.ones(3)), "predictor.input_dim is 8"),
        (dict(inputs=[X(0), X(1)], control=[np.nan, 0.0]), "control contains NaN"),
        (dict(inputs=[X(0), X(0)], control=np.ones(2)), "inputs must be distinct"),
        (dict(inputs=[X(2), X(1)], control=np.ones(2)), "target x2 must not be one of the inputs"),
        (dict(inputs=[X(0), X(1)], input_dims=[3], control=np.ones(2)), "input_dims"),
        (dict(inputs=[X(0), X(1)], control=np.ones(2), base=X(2)), "base x2 must differ"),
        (dict(inputs=[], control=np.ones(2)), "inputs must name at least one key"),
        (dict(inputs=[X(0), -1], control=np.ones(2)), "inputs must be a gtsam key"),
    ],
)
def test_bad_construction_names_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GPDynamicsFactor(AnalyticPredictor(2 * D + U_DIM, D), X(2), **kwargs)


def test_not_a_predictor_is_rejected():
    with pytest.raises(ValueError, match="predictor must implement the GPPredictor protocol"):
        GPDynamicsFactor(object(), X(1), [X(0)])


def test_non_positive_predictive_variance_is_reported():
    predictor = AnalyticPredictor(D, D, v0=-1.0, v1=0.1)
    f = GPDynamicsFactor(predictor, X(1), [X(0)], base=X(0))
    with pytest.raises(ValueError, match="non-positive or NaN variance"):
        f.log_potential({X(0): np.zeros((2, D)), X(1): np.zeros((2, D))})


def test_sample_only_the_target():
    f = TestSecondOrderWithControl().make_factor()
    with pytest.raises(NotImplementedError, match="not a conditional density of x0"):
        f.sample(X(0), {X(1): np.zeros((1, D)), X(2): np.zeros((1, D))}, np.random.default_rng(0))


def test_unknown_key_in_values_is_a_value_error():
    f = TestSecondOrderWithControl().make_factor()
    values = gtsam.Values()
    values.insert(X(0), np.zeros(D))
    values.insert(X(2), np.zeros(D))
    with pytest.raises(ValueError, match="no vector entry for key x1"):
        f.error(values)


class TestSecondOrderWithTrainedGP(FactorContract):
    """The CGPDM case with a real trained GP predictor (gpfactors.models.gp.regression)."""

    scale = 0.6

    def make_factor(self):
        from trained_gp import trained_predictor

        return GPDynamicsFactor.second_order(trained_predictor(2 * D + U_DIM, D), X(0), X(1), X(2),
                                             control=np.array([0.3, -0.2]))


@pytest.mark.parametrize("which", ["analytic", "trained"])
def test_proposal_jacobians_leave_out_only_the_variance_term(which):
    """``proposal_residual``: the same r, Jacobians ``-dmean / sd`` (no ``dvar`` term): equal to
    the exact ones where r = 0, different elsewhere. The trained GP uses its
    ``mean_var_mean_jacobian``, the analytic predictor the generic fallback."""
    from trained_gp import trained_predictor

    predictor = AnalyticPredictor(D + 2, D, seed=4) if which == "analytic" else trained_predictor(D + 2, D)
    f = GPDynamicsFactor(predictor, X(1), [X(0), U(0)], input_dims=[D, 2], base=X(0))
    rng = np.random.default_rng(3)
    batch = {X(0): rng.normal(size=(6, D)), U(0): rng.normal(size=(6, 2)), X(1): rng.normal(size=(6, D))}
    r, exact = f.residual(batch, jacobians=True)
    rp, prop = f.proposal_residual(batch)
    np.testing.assert_array_equal(rp, r)
    mean, var, dmean, _ = predictor.mean_var_jacobian(f.gp_inputs(batch))
    np.testing.assert_allclose(prop[2], -dmean[:, :, D:] / np.sqrt(var)[:, :, None], rtol=1e-10, atol=1e-13)
    assert np.abs(prop[2] - exact[2]).max() > 1e-6  # r != 0: the variance term matters
    at_mean = {**batch, X(1): batch[X(0)] + mean}  # r = 0: the dvar term vanishes
    r0, exact0 = f.residual(at_mean, jacobians=True)
    _, prop0 = f.proposal_residual(at_mean)
    assert np.abs(r0).max() < 1e-12
    for a, b in zip(exact0, prop0):
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12)


def test_exact_gp_mean_var_mean_jacobian_matches_the_full_jacobian():
    from trained_gp import trained_predictor

    from gpfactors.models.gp.regression import ExactGPPredictor
    from gpfactors.models.gp.kernels import NumpyRBF

    rng = np.random.default_rng(0)
    X_tr = rng.uniform(-2, 2, size=(50, 3))
    rbf = ExactGPPredictor.from_data(NumpyRBF(np.array([0.8, 1.2, 1.0]), variance=0.5), X_tr,
                                     np.sin(X_tr[:, :2]), noise_var=1e-2, output_scales=np.ones(2))
    for gp in (rbf, trained_predictor(3, 2)):
        Z = rng.normal(size=(300, 3))  # >= the in-place triangular-product threshold
        m, v, dm, _ = gp.mean_var_jacobian(Z)
        m2, v2, dm2 = gp.mean_var_mean_jacobian(Z)
        np.testing.assert_allclose(m2, m, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(v2, v, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(dm2, dm, rtol=1e-12, atol=1e-14)


def test_log_density_is_the_predictive_gaussian_logpdf():
    """``log_density``: the full predictive log density (normaliser included), while
    ``log_potential`` stays ``-error``."""
    from scipy.stats import multivariate_normal

    f = TestSecondOrderWithControl().make_factor()
    rng = np.random.default_rng(7)
    batch = {k: rng.normal(size=(5, D)) for k in f.key_list}
    mean, var = f.predictor.mean_var(f.gp_inputs(batch))
    expected = [multivariate_normal.logpdf(batch[X(2)][s], batch[X(1)][s] + mean[s], np.diag(var[s])) for s in range(5)]
    np.testing.assert_allclose(f.log_density(batch), expected, rtol=1e-12)
    r, _ = f.residual(batch)
    np.testing.assert_allclose(f.log_potential(batch), -0.5 * (r**2).sum(1), rtol=1e-13)
    assert np.all(np.abs(f.log_density(batch) - f.log_potential(batch)) > 1e-3)


@pytest.mark.parametrize("particles", [3, 700])
def test_log_potential_of_a_trained_gp_equals_the_direct_formula(particles):
    """An exact RBF + linear GP (the benchmarked kind, whose large batches take the fast
    exponential and the triangular product): log_potential equals the predictive
    formula written out with dense solves, to 1e-10 relative."""
    from gpfactors.models.gp.numpy_kernels import NumpyLinear, NumpyRBF, NumpySum
    from gpfactors.models.gp.predictor import ExactGPPredictor

    rng = np.random.default_rng(4)
    q, N = 2 * D + U_DIM, 60
    Xtr = rng.normal(size=(N, q))
    Ytr = np.tanh(Xtr[:, :D]) + 0.05 * rng.normal(size=(N, D))
    ell, s2, w, b, noise = np.linspace(1.0, 2.0, q), 1.3, np.full(q, 0.1), 0.2, 0.01
    scales = np.array([1.0, 2.0, 0.5])
    kernel = NumpySum([NumpyRBF(ell, s2), NumpyLinear(np.append(w, b))])
    predictor = ExactGPPredictor.from_data(kernel, Xtr, Ytr, noise, scales)
    control = np.array([0.3, -0.2])
    f = GPDynamicsFactor.second_order(predictor, X(0), X(1), X(2), control=control)
    batch = {k: rng.normal(size=(particles, D)) for k in f.key_list}

    def k(A, B):
        d2 = (((A[:, None, :] - B[None, :, :]) / ell) ** 2).sum(2)
        return s2 * np.exp(-0.5 * d2) + (A * w) @ B.T + b

    Z = np.hstack([batch[X(0)], batch[X(1)], np.tile(control, (particles, 1))])
    K = k(Xtr, Xtr) + noise * np.eye(N)
    Ks = k(Z, Xtr)
    mean = Ks @ np.linalg.solve(K, Ytr)
    lat = s2 + (Z * Z) @ w + b - np.einsum("sn,sn->s", Ks, np.linalg.solve(K, Ks.T).T)
    var = (lat + noise)[:, None] / scales ** 2
    r = (batch[X(2)] - batch[X(1)] - mean) / np.sqrt(var)
    np.testing.assert_allclose(f.log_potential(batch), -0.5 * (r * r).sum(1), rtol=1e-10)
