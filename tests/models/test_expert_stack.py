"""The stacked fast path of the mixture of GP experts equals the per-expert path (1e-9),
and the gate truncation stays within its stated bound."""

import numpy as np
import pytest

from gpfactors.models.expert_stack import ExpertStack, stackable
from gpfactors.models.gp import ExactGPPredictor
from gpfactors.models.kernels import NumpyLinear, NumpyRBF, NumpySum
from gpfactors.models.mixture_predictor import MixtureGPPredictor, combine_expert_predictions

Q, D = 3, 4


def _experts(rng, linear: bool, sizes=(20, 35, 50, 12)):
    experts, Xs, labels = [], [], []
    for j, n in enumerate(sizes):
        X = rng.normal(size=(n, Q)) * 0.7 + rng.normal(size=Q) * 1.5
        Y = np.column_stack([np.sin(X @ rng.normal(size=Q)) for _ in range(D)]) + 0.3 * j
        k = NumpyRBF(rng.uniform(0.5, 1.5, Q), variance=rng.uniform(0.5, 2.0))
        if linear:
            k = NumpySum([k, NumpyLinear(np.append(rng.uniform(0.05, 0.3, Q), 0.1))])
        experts.append(ExactGPPredictor.from_data(k, X, Y, noise_var=rng.uniform(1e-3, 1e-2),
                                                  output_scales=rng.uniform(0.5, 2.0, D)))
        Xs.append(X)
        labels.append(np.full(n, j))
    return experts, np.vstack(Xs), np.concatenate(labels)


def _mixtures(rng, linear, min_gate=1e-4):
    experts, X, z = _experts(rng, linear)
    phi = np.full(Q, 0.8)
    fast = MixtureGPPredictor(experts, X, z, phi, min_gate=min_gate)
    slow = MixtureGPPredictor(experts, X, z, phi, min_gate=min_gate, stacked=False)
    return fast, slow, X


def _queries(rng, X):
    near = X[rng.choice(len(X), 9, replace=False)] + 0.2 * rng.normal(size=(9, Q))
    far = X.mean(0) + np.array([[30.0, -20.0, 5.0], [-50.0, 0.0, 0.0]])  # gates fall back to one expert
    return np.vstack([near, far])


@pytest.mark.parametrize("linear", [False, True])
@pytest.mark.parametrize("min_gate", [0.0, 1e-4, 0.05])
def test_stacked_path_equals_per_expert_path(linear, min_gate):
    rng = np.random.default_rng(3)
    fast, slow, X = _mixtures(rng, linear, min_gate)
    assert fast.stacked and not slow.stacked
    Z = _queries(rng, X)
    m_f, v_f = fast.mean_var(Z)
    m_s, v_s = slow.mean_var(Z)
    np.testing.assert_allclose(m_f, m_s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(v_f, v_s, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast.mean(Z), m_s, rtol=0, atol=1e-9)
    for s in range(Z.shape[0]):  # the single-point paths (factor and rollout)
        m1, v1 = fast.mean_var(Z[s:s + 1])
        np.testing.assert_allclose(m1, m_s[s:s + 1], rtol=0, atol=1e-9)
        np.testing.assert_allclose(v1, v_s[s:s + 1], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(fast.mean_one(Z[s]), slow.mean_one(Z[s]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.gates(Z), slow.gates(Z), rtol=0, atol=1e-12)


def test_stack_means_and_variances_equal_each_expert():
    rng = np.random.default_rng(4)
    experts, X, _ = _experts(rng, linear=True)
    stack = ExpertStack(experts)
    Z = _queries(rng, X)
    means, var = stack.means_vars(Z)
    for j, e in enumerate(experts):
        m, v = e.mean_var(Z)
        np.testing.assert_allclose(means[j], m, rtol=0, atol=1e-9)
        np.testing.assert_allclose(var[j], v, rtol=1e-9, atol=1e-12)
    assert stack.max_points == 50 and stack.sizes.tolist() == [20, 35, 50, 12]


def test_unsupported_kernels_keep_the_per_expert_path():
    rng = np.random.default_rng(5)
    experts, X, z = _experts(rng, linear=False)
    two_rbf = NumpySum([NumpyRBF(np.ones(Q)), NumpyRBF(2 * np.ones(Q))])
    odd = ExactGPPredictor.from_data(two_rbf, X[:10], np.ones((10, D)), noise_var=1e-2, output_scales=np.ones(D))
    assert not stackable(experts + [odd])
    mix = MixtureGPPredictor(experts + [odd], X, z, np.ones(Q))
    assert not mix.stacked
    with pytest.raises(ValueError, match="experts"):
        ExpertStack(experts + [odd])


@pytest.mark.parametrize("min_gate", [1e-3, 0.05, 0.2])
def test_gate_truncation_error_is_within_its_bound(min_gate):
    """|mu' - mu| <= delta * (max_j mu_j - min_j mu_j) and
    |v' - v| <= ((1 - delta)^-2 - 1) * sum_kept P_j^2 s_j^2 + sum_dropped P_j^2 s_j^2,
    with delta the dropped gate mass (mixture_predictor's docstring)."""
    rng = np.random.default_rng(6)
    experts, X, z = _experts(rng, linear=True)
    phi = np.full(Q, 0.5 if min_gate < 0.01 else 1.0)  # gates of every size: some below each min_gate
    exact = MixtureGPPredictor(experts, X, z, phi, min_gate=0.0)
    trunc = MixtureGPPredictor(experts, X, z, phi, min_gate=min_gate)
    Z = _queries(rng, X)[:9]
    P = exact.gates(Z)
    _, delta = trunc.gates(Z, return_dropped=True)
    assert (delta > 0).any(), "the test must exercise a truncation"
    assert (delta <= (len(experts) - 1) * min_gate + 1e-15).all()
    means = np.stack([e.mean_var(Z)[0] for e in experts])
    var = np.stack([e.mean_var(Z)[1] for e in experts])
    m, v = combine_expert_predictions(P, means, var)
    np.testing.assert_allclose(exact.mean_var(Z)[0], m, atol=1e-9)
    m_t, v_t = trunc.mean_var(Z)
    spread = means.max(0) - means.min(0)  # (S, D)
    assert (np.abs(m_t - m) <= delta[:, None] * spread + 1e-12).all()
    dropped = P < min_gate
    kept_var = np.einsum("sk,ksd->sd", np.where(dropped, 0.0, P) ** 2, var)
    drop_var = np.einsum("sk,ksd->sd", np.where(dropped, P, 0.0) ** 2, var)
    bound = ((1.0 - delta) ** -2 - 1.0)[:, None] * kept_var + drop_var
    assert (np.abs(v_t - v) <= bound + 1e-12).all()
    # and the bound is not vacuous: where nothing was dropped, nothing changed
    same = delta == 0
    np.testing.assert_allclose(m_t[same], m[same], atol=1e-9)


def test_min_gate_is_checked():
    rng = np.random.default_rng(7)
    experts, X, z = _experts(rng, linear=False)
    with pytest.raises(ValueError, match="min_gate"):
        MixtureGPPredictor(experts, X, z, np.ones(Q), min_gate=1.0)
