"""GaussianMixture: densities against scipy, moments, KDE bandwidths, sampling, modes."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from gpfactors.inference import GaussianMixture
from gpfactors.inference.mixture import bandwidth_factor, systematic_indices


def random_mixture(rng, n=5, d=3, shared=False):
    means = rng.normal(size=(n, d)) * 2.0
    if shared:
        a = rng.normal(size=(d, d))
        covs = a @ a.T + 0.5 * np.eye(d)
    else:
        a = rng.normal(size=(n, d, d))
        covs = a @ np.swapaxes(a, 1, 2) + 0.5 * np.eye(d)
    w = rng.random(n) + 0.1
    return GaussianMixture(means, covs, weights=w), means, covs, w / w.sum()


@pytest.mark.parametrize("shared", [False, True])
def test_logpdf_matches_scipy(shared):
    rng = np.random.default_rng(0)
    mix, means, covs, w = random_mixture(rng, shared=shared)
    x = rng.normal(size=(7, 3)) * 2.0
    cs = [covs] * len(w) if shared else covs
    expect = np.log(sum(wi * multivariate_normal(m, c).pdf(x) for wi, m, c in zip(w, means, cs)))
    np.testing.assert_allclose(mix.logpdf(x), expect, rtol=1e-10)
    assert isinstance(mix.logpdf(x[0]), float)


def test_logpdf_is_stable_far_away():
    mix = GaussianMixture(np.zeros((2, 1)), np.array([[1e-4]]))
    lp = mix.logpdf(np.array([[100.0]]))
    assert np.isfinite(lp).all() and lp[0] < -1e7


@pytest.mark.parametrize("shared", [False, True])
def test_moments_and_sampling(shared):
    rng = np.random.default_rng(1)
    mix, means, covs, w = random_mixture(rng, shared=shared)
    cs = np.broadcast_to(covs, (len(w), 3, 3)) if shared else covs
    mean = w @ means
    cov = sum(wi * (c + np.outer(m - mean, m - mean)) for wi, m, c in zip(w, means, cs))
    np.testing.assert_allclose(mix.mean(), mean, atol=1e-12)
    np.testing.assert_allclose(mix.covariance(), cov, atol=1e-10)
    x = mix.sample(40_000, np.random.default_rng(2))
    assert x.shape == (40_000, 3)
    assert np.all(np.abs(x.mean(0) - mean) < 4 * np.sqrt(np.diag(cov) / 40_000) + 1e-3)
    np.testing.assert_allclose(np.cov(x.T), cov, rtol=0.05, atol=0.05)
    xb = mix.sample(500, np.random.default_rng(3), balanced=True)  # moment matched exactly
    np.testing.assert_allclose(xb.mean(0), mean, atol=1e-10)
    np.testing.assert_allclose(np.cov(xb.T, bias=True), cov, atol=1e-9)


def test_same_generator_state_same_samples():
    mix, *_ = random_mixture(np.random.default_rng(4))
    a = mix.sample(10, np.random.default_rng(9))
    b = mix.sample(10, 9)
    np.testing.assert_array_equal(a, b)


def test_systematic_indices_are_balanced():
    w = np.array([0.5, 0.25, 0.125, 0.125])
    idx = systematic_indices(w, 80, np.random.default_rng(0))
    np.testing.assert_array_equal(np.bincount(idx, minlength=4), [40, 20, 10, 10])


def test_kde_preserves_mean_and_covariance():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(300, 2)) @ np.array([[1.0, 0.0], [0.8, 0.5]])
    w = rng.random(300)
    for bw in ("silverman", "scott", "loo", 0.3):
        kde = GaussianMixture.kde(x, weights=w, bandwidth=bw)
        wn = w / w.sum()
        m = wn @ x
        c = (x - m).T @ ((x - m) * wn[:, None])
        np.testing.assert_allclose(kde.mean(), m, atol=1e-12)
        np.testing.assert_allclose(kde.covariance(), c, atol=1e-10)
    plain = GaussianMixture.kde(x, bandwidth=0.3, preserve_variance=False)
    np.testing.assert_allclose(plain.covariance(), np.cov(x.T, bias=True) * 1.09, rtol=1e-10)


def test_bandwidth_rules():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(400, 2))
    n, d = 400, 2
    assert bandwidth_factor(x, rule="silverman") == pytest.approx((4 / (d + 2)) ** (1 / (d + 4)) * n ** (-1 / (d + 4)))
    assert bandwidth_factor(x, rule="scott") == pytest.approx(n ** (-1 / (d + 4)))
    # on well-separated clusters the leave-one-out bandwidth is far below the rule of thumb
    clusters = np.concatenate([rng.normal(size=(200, 1)) * 0.1 - 3, rng.normal(size=(200, 1)) * 0.1 + 3])
    assert bandwidth_factor(clusters, rule="loo") < 0.3 * bandwidth_factor(clusters, rule="silverman")
    with pytest.raises(ValueError, match="bandwidth rule"):
        bandwidth_factor(x, rule="nope")


def test_modes_by_mean_shift():
    mix = GaussianMixture(np.array([[-2.0, 0.0], [-1.8, 0.1], [2.0, 1.0]]), np.eye(2) * 0.1,
                          weights=[0.3, 0.3, 0.4])
    modes, lp = mix.modes()
    assert len(modes) == 2 and lp[0] >= lp[1]
    # the two close components (total weight 0.6) merge into the highest mode
    np.testing.assert_allclose(mix.mode(), [-1.9, 0.05], atol=1e-3)
    assert np.min(np.linalg.norm(modes - np.array([2.0, 1.0]), axis=1)) < 1e-3
    per = GaussianMixture(np.array([[0.0], [3.0]]), np.array([[[0.1]], [[0.5]]]), weights=[0.5, 0.5])
    assert per.mode()[0] == pytest.approx(0.0, abs=1e-3)


def test_resample_reduce_and_shared_kernel_keep_moments():
    rng = np.random.default_rng(7)
    mix, *_ = random_mixture(rng, n=50)
    sk = mix.shared_kernel()
    assert sk.shared
    np.testing.assert_allclose(sk.covariance(), mix.covariance(), atol=1e-10)
    red = mix.reduce(30, np.random.default_rng(0))
    assert red.n_components == 30 and red.shared
    np.testing.assert_allclose(red.mean(), mix.mean(), atol=1e-10)
    np.testing.assert_allclose(red.covariance(), mix.covariance(), atol=1e-8)
    res = mix.resample(200, np.random.default_rng(0))
    assert res.n_components == 200 and np.allclose(res.weights, 1 / 200)
    both = GaussianMixture.combine([mix, sk], [0.25, 0.75])
    np.testing.assert_allclose(both.mean(), mix.mean(), atol=1e-10)


def test_bad_input():
    with pytest.raises(ValueError, match="means"):
        GaussianMixture(np.array([[np.nan, 0.0]]), np.eye(2))
    with pytest.raises(ValueError, match="covariances must have shape"):
        GaussianMixture(np.zeros((3, 2)), np.eye(3))
    with pytest.raises(ValueError, match="positive definite"):
        GaussianMixture(np.zeros((1, 2)), np.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ValueError, match="weights"):
        GaussianMixture(np.zeros((2, 1)), np.eye(1), weights=[-1.0, 2.0])
    with pytest.raises(ValueError, match="samples"):
        GaussianMixture.kde(np.zeros((1, 2)))
    mix = GaussianMixture(np.zeros((2, 2)), np.eye(2))
    with pytest.raises(ValueError, match=r"x must have shape \(S, 2\)"):
        mix.logpdf(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="rng"):
        mix.sample(3, None)
    with pytest.raises(ValueError, match="n must be"):
        mix.sample(0, 0)
    # identical samples still give a valid (tiny-bandwidth) estimate
    assert np.isfinite(GaussianMixture.kde(np.ones((5, 2))).logpdf(np.ones((1, 2)))).all()
