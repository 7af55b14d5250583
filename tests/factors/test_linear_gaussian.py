"""LinearGaussianFactor: contract tests against gtsam's own factors, sampling and bad input."""

import gtsam
import numpy as np
import pytest
from factor_contract import FactorContract
from gtsam.symbol_shorthand import A, M

from gpfactors.factors import LinearGaussianFactor

RNG = np.random.default_rng(42)
C = RNG.normal(size=(4, 3))
_R = RNG.normal(size=(4, 4))
SIGMA = _R @ _R.T + 0.5 * np.eye(4)
MU = np.array([0.1, -0.2, 0.0, 0.3])
Z = np.array([0.5, 0.1, -0.4, 0.2])


def linear_container(keys, blocks, b, covariance):
    """gtsam's nonlinear wrapper of a linear factor sum_k A_k x_k - b with N(0, covariance)."""
    # gtsam's Gaussian noise model whitens the system (JacobianFactor takes diagonal models)
    model = gtsam.noiseModel.Gaussian.Covariance(covariance)
    pairs = [item for k, blk in zip(keys, blocks) for item in (k, model.Whiten(blk))]
    jf = gtsam.JacobianFactor(*pairs, model.whiten(b), gtsam.noiseModel.Unit.Create(len(b)))
    zero = gtsam.Values()
    for k, blk in zip(keys, blocks):
        zero.insert(k, np.zeros(blk.shape[1]))
    return gtsam.LinearContainerFactor(jf, zero)


class TestVariableZFullCovariance(FactorContract):
    def make_factor(self):
        return LinearGaussianFactor(A(0), C, SIGMA, z_key=M(0), mean=MU)

    def equivalent_gtsam_factor(self, factor):
        return linear_container([A(0), M(0)], [-C, np.eye(4)], MU, SIGMA)


class TestMeasuredZDiagonalCovariance(FactorContract):
    def make_factor(self):
        return LinearGaussianFactor(A(0), C, np.diag(SIGMA), measured=Z, mean=MU)

    def equivalent_gtsam_factor(self, factor):
        return linear_container([A(0)], [C], Z - MU, np.diag(np.diag(SIGMA)))


class TestIdentityMapIsABetweenFactor(FactorContract):
    """z = a + v, v ~ N(mu, Sigma) is gtsam's BetweenFactorVector(a, z, mu, Sigma)."""

    def make_factor(self):
        return LinearGaussianFactor(A(0), np.eye(4), SIGMA, z_key=M(0), mean=MU)

    def equivalent_gtsam_factor(self, factor):
        return gtsam.BetweenFactorVector(A(0), M(0), MU, gtsam.noiseModel.Gaussian.Covariance(SIGMA))


class TestIdentityMapMeasuredIsAPriorFactor(FactorContract):
    def make_factor(self):
        return LinearGaussianFactor(A(0), np.eye(4), np.diag(SIGMA), measured=Z)

    def equivalent_gtsam_factor(self, factor):
        return gtsam.PriorFactorVector(A(0), Z, gtsam.noiseModel.Diagonal.Variances(np.diag(SIGMA)))


def test_sample_covariance_is_sigma():
    f = TestVariableZFullCovariance().make_factor()
    a = np.tile([0.2, -0.1, 0.4], (40000, 1))
    z = f.sample(M(0), {A(0): a}, np.random.default_rng(0))
    np.testing.assert_allclose(z.mean(axis=0), C @ a[0] + MU, atol=0.05)
    np.testing.assert_allclose(np.cov(z.T), SIGMA, atol=0.1 * np.abs(SIGMA).max())


def test_measured_z_is_not_sampled():
    f = TestMeasuredZDiagonalCovariance().make_factor()
    assert f.sample_targets == ()
    with pytest.raises(NotImplementedError):
        f.sample(A(0), {A(0): np.zeros((1, 3))}, np.random.default_rng(0))


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((C, -np.eye(4)), dict(z_key=M(0)), "covariance is not positive definite"),
        ((C, np.diag([1.0, 0.0, 1.0, 1.0])), dict(z_key=M(0)), "covariance is not positive definite"),
        ((C, np.array([1.0, -1.0, 1.0, 1.0])), dict(z_key=M(0)), "covariance .* must be positive"),
        ((C, SIGMA + np.triu(np.ones((4, 4)), 1)), dict(z_key=M(0)), "covariance must be symmetric"),
        ((C, np.eye(3)), dict(z_key=M(0)), r"covariance must have shape \(4, 4\)"),
        ((C, SIGMA), dict(), "exactly one of z_key"),
        ((C, SIGMA), dict(z_key=M(0), measured=Z), "exactly one of z_key"),
        ((C, SIGMA), dict(measured=Z[:2]), r"measured must have shape \(4,\)"),
        ((C, SIGMA), dict(z_key=M(0), mean=np.ones(3)), r"mean must have shape \(4,\)"),
        ((C[0], SIGMA), dict(z_key=M(0)), "C must have shape"),
        ((np.full((4, 3), np.nan), SIGMA), dict(z_key=M(0)), "C contains NaN"),
        ((C, SIGMA), dict(z_key=A(0)), "z_key and a_key must differ"),
    ],
)
def test_bad_input_names_the_argument(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        LinearGaussianFactor(A(0), *args, **kwargs)
