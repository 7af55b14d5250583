"""The stacked fast path of the mixture of GP experts equals the per-expert path (1e-9) and
the generic path of kernels it does not know; experts with such kernels match the dense
Eq. 20; the gate truncation stays within its stated bound."""

import numpy as np
import pytest

from gpfactors.models.cloth.expert_stack import ExpertStack, stackable
from gpfactors.models.gp.regression import ExactGPPredictor
from gpfactors.models.gp.kernels import NumpyKernel, NumpyLinear, NumpyRBF, NumpySum
from gpfactors.models.cloth.mixture_predictor import MixtureGPPredictor, combine_expert_predictions

Q, D = 3, 4


def _experts(rng, linear: bool, sizes=(20, 35, 50, 12), rbf: bool = True):
    experts, Xs, labels = [], [], []
    for j, n in enumerate(sizes):
        X = rng.normal(size=(n, Q)) * 0.7 + rng.normal(size=Q) * 1.5
        Y = np.column_stack([np.sin(X @ rng.normal(size=Q)) for _ in range(D)]) + 0.3 * j
        k = NumpyRBF(rng.uniform(0.5, 1.5, Q), variance=rng.uniform(0.5, 2.0))
        if not rbf:
            k = NumpyLinear(np.append(rng.uniform(0.05, 0.3, Q), 0.1))
        elif linear:
            k = NumpySum([k, NumpyLinear(np.append(rng.uniform(0.05, 0.3, Q), 0.1))])
        experts.append(ExactGPPredictor.from_data(k, X, Y, noise_var=rng.uniform(1e-3, 1e-2),
                                                  output_scales=rng.uniform(0.5, 2.0, D)))
        Xs.append(X)
        labels.append(np.full(n, j))
    return experts, np.vstack(Xs), np.concatenate(labels)


def _mixtures(rng, linear, min_gate=1e-4, rbf=True):
    experts, X, z = _experts(rng, linear, rbf=rbf)
    phi = np.full(Q, 0.8)
    fast = MixtureGPPredictor(experts, X, z, phi, min_gate=min_gate)
    slow = MixtureGPPredictor(experts, X, z, phi, min_gate=min_gate, stacked=False)
    return fast, slow, X


def _queries(rng, X):
    near = X[rng.choice(len(X), 9, replace=False)] + 0.2 * rng.normal(size=(9, Q))
    far = X.mean(0) + np.array([[30.0, -20.0, 5.0], [-50.0, 0.0, 0.0]])  # gates fall back to one expert
    return np.vstack([near, far])


@pytest.mark.parametrize("kernel", ["rbf", "rbf+linear", "linear"])
@pytest.mark.parametrize("min_gate", [0.0, 1e-4, 0.05])
@pytest.mark.parametrize("all_fraction", [0.0, 0.5, 2.0])
def test_stacked_path_equals_per_expert_path(kernel, min_gate, all_fraction):
    """Every single-query path (per selected expert; one product over every expert with
    some or all selected; all_fraction 2.0 never, 0.0 always) and the batched path equal
    the per-expert reference."""
    rng = np.random.default_rng(3)
    fast, slow, X = _mixtures(rng, kernel == "rbf+linear", min_gate, rbf=kernel != "linear")
    assert fast.stacked and not slow.stacked
    fast._stack.all_experts_fraction = all_fraction
    Z = _queries(rng, X)
    m_f, v_f = fast.mean_var(Z)
    m_s, v_s = slow.mean_var(Z)
    np.testing.assert_allclose(m_f, m_s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(v_f, v_s, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast.mean(Z), m_s, rtol=0, atol=1e-9)
    n_active = set()
    for s in range(Z.shape[0]):  # the single-point paths (factor and rollout)
        m1, v1 = fast.mean_var(Z[s:s + 1])
        np.testing.assert_allclose(m1, m_s[s:s + 1], rtol=0, atol=1e-9)
        np.testing.assert_allclose(v1, v_s[s:s + 1], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(fast.mean_one(Z[s]), slow.mean_one(Z[s]), rtol=0, atol=1e-9)
        n_active.add(int((fast.gates(Z[s:s + 1]) > 0).sum()))
    np.testing.assert_allclose(fast.gates(Z), slow.gates(Z), rtol=0, atol=1e-12)
    # the queries exercise one, some and (without truncation) all of the 4 experts
    assert (4 in n_active) if min_gate == 0.0 else (1 in n_active), n_active
    if min_gate == 1e-4:
        assert n_active & ({2, 3} if kernel == "rbf" else {4}), n_active


@pytest.mark.parametrize("min_gate", [0.5, 0.9])
def test_a_min_gate_above_one_over_k_keeps_each_querys_largest_gate(min_gate):
    """With min_gate above 1/K a query's gates can all lie below it: the largest one is
    kept (no 0/0, no NaN), on every path, and the prediction is that expert's alone
    wherever it is the only gate at or above min_gate."""
    rng = np.random.default_rng(5)
    fast, slow, X = _mixtures(rng, linear=True, min_gate=min_gate)
    mid = 0.5 * (X[:20].mean(0) + X[20:55].mean(0))  # between experts: gates near 1/2 or lower
    Z = np.vstack([_queries(rng, X), mid[None]])
    exact = MixtureGPPredictor(fast.experts, X, fast.gate_labels, fast.gate_lengthscales, min_gate=0.0).gates(Z)
    P = fast.gates(Z)
    assert np.isfinite(P).all()
    np.testing.assert_allclose(P.sum(1), 1.0, rtol=0, atol=1e-12)
    assert (exact < min_gate).all(1).any(), "no query exercises the all-below case"
    np.testing.assert_array_equal(P.argmax(1), exact.argmax(1))
    m_s, v_s = slow.mean_var(Z)
    m_f, v_f = fast.mean_var(Z)
    assert np.isfinite(m_f).all() and np.isfinite(v_f).all()
    np.testing.assert_allclose(m_f, m_s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(v_f, v_s, rtol=1e-9, atol=1e-12)
    for s in range(Z.shape[0]):
        np.testing.assert_allclose(fast.mean_one(Z[s]), m_s[s], rtol=0, atol=1e-9)
        np.testing.assert_allclose(slow.mean_one(Z[s]), m_s[s], rtol=0, atol=1e-9)
        m1, _ = fast.mean_var(Z[s:s + 1])
        np.testing.assert_allclose(m1[0], m_s[s], rtol=0, atol=1e-9)
        if (P[s] > 0).sum() == 1:
            j = int(P[s].argmax())
            np.testing.assert_allclose(m_s[s], fast.experts[j].mean(Z[s:s + 1])[0], rtol=0, atol=1e-9)


def test_gates_fall_back_to_the_log_domain_where_every_term_underflows():
    rng = np.random.default_rng(8)
    fast, slow, X = _mixtures(rng, linear=True)
    far = X.mean(0) + np.array([[300.0, -200.0, 50.0]])  # |z - x|^2 / (2 phi^2) >> 745
    F = fast._stack.features(far)
    assert fast._unusable(fast._point_weights_stacked(F).sum(1)).all()
    m_f, v_f = fast.mean_var(far)
    m_s, v_s = slow.mean_var(far)
    assert np.isfinite(m_f).all() and np.isfinite(v_f).all()
    np.testing.assert_allclose(m_f, m_s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(v_f, v_s, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast.mean_one(far[0]), m_s[0], rtol=0, atol=1e-9)
    m1, v1 = fast.mean_var(far)
    np.testing.assert_allclose(v1, v_s, rtol=1e-9, atol=1e-12)
    # a batch mixing near and far queries: only the far row takes the fallback
    both = np.vstack([X[:1] + 0.01, far])
    np.testing.assert_allclose(fast.mean(both), slow.mean(both), rtol=0, atol=1e-9)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_batched_gates_of_queries_far_from_the_centre_fall_back_without_a_warning():
    """Narrow gates (phi = 0.02, the inputs spread over about 100 phi): a batch leaves out
    each query's common factor exp(-|u/phi|^2 / 2), so the unnormalized sums of queries
    near inputs far from the centre overflow; those rows take the log-domain path, with
    the per-expert path's numbers and no overflow warning."""
    rng = np.random.default_rng(5)
    experts, X, labels = _experts(rng, linear=True)
    phi = np.full(Q, 0.02)
    fast = MixtureGPPredictor(experts, X, labels, phi)
    slow = MixtureGPPredictor(experts, X, labels, phi, stacked=False)
    Z = X[rng.choice(len(X), 40, replace=False)] + 0.005 * rng.normal(size=(40, Q))
    F = fast._stack.features(Z)
    unusable = fast._unusable(fast._point_weights_stacked(F).sum(1))
    assert 0 < unusable.sum() < len(Z)  # both paths are taken in this batch
    np.testing.assert_allclose(fast.mean(Z), slow.mean(Z), rtol=0, atol=1e-9)
    m_f, v_f = fast.mean_var(Z)
    m_s, v_s = slow.mean_var(Z)
    np.testing.assert_allclose(m_f, m_s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(v_f, v_s, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast._stacked_gates(Z, F), slow.gates(Z), rtol=0, atol=1e-12)


def test_gates_of_queries_whose_features_overflow_fall_back_to_the_nearest_expert():
    """|z| ~ 1e160: the stacked features' squares overflow; the gates come from the
    log-domain path (the nearest training input's expert), never NaN or 0/0."""
    rng = np.random.default_rng(8)
    fast, slow, X = _mixtures(rng, linear=True)
    huge = np.array([[1e160, -1e160, 1e159]])
    m_s = slow.mean(huge)
    assert np.isfinite(m_s).all()
    with np.errstate(over="ignore"):  # the features' squares overflow, by design of the test
        np.testing.assert_allclose(fast.mean(huge), m_s, rtol=1e-9)
        np.testing.assert_allclose(fast.mean_one(huge[0]), m_s[0], rtol=1e-9)
        np.testing.assert_allclose(fast.gates(huge), slow.gates(huge), rtol=0, atol=1e-12)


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
    # unselected experts add exactly nothing: gates on one expert give that expert's prediction
    P = np.zeros((Z.shape[0], len(experts)))
    P[:, 2] = 1.0
    # (the variances k(z,z) - |v|^2 cancel digits: 1e-10 relative is round-off of products
    # summed in another order, which differs between BLAS builds)
    m, v = stack.predict(stack.features(Z), P)
    np.testing.assert_allclose(m, means[2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(v, var[2], rtol=1e-10, atol=0)
    for s in range(Z.shape[0]):
        m1, v1 = stack.predict_one(stack.features_one(Z[s]), [2], [1.0])
        np.testing.assert_allclose(m1, means[2, s], rtol=0, atol=1e-12)
        np.testing.assert_allclose(v1, var[2, s], rtol=1e-10, atol=0)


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


class RationalQuadratic(NumpyKernel):
    """A kernel the stack does not know (no ``describe``):
    ``s2 (1 + |x - x'|^2 / (2 a ell^2))^-a``, with its input gradients."""

    def __init__(self, ell=0.9, a=1.5, s2=1.2):
        self.input_dim, self.ell, self.a, self.s2 = Q, ell, a, s2

    def _base(self, Z, X):
        return 1.0 + ((Z[:, None, :] - X[None, :, :]) ** 2).sum(-1) / (2 * self.a * self.ell ** 2)

    def __call__(self, X1, X2):
        return self.s2 * self._base(X1, X2) ** -self.a

    def diag(self, X):
        return np.full(len(X), self.s2)

    def cross_grad(self, Z, X):
        coef = -self.s2 * self._base(Z, X) ** (-self.a - 1) / self.ell ** 2  # dk/d|d|^2 * 2
        return coef[:, :, None] * (Z[:, None, :] - X[None, :, :])

    def diag_grad(self, Z):
        return np.zeros_like(Z)


class Opaque(NumpyKernel):
    """A stackable kernel with its description hidden."""

    def __init__(self, kernel):
        self.inner, self.input_dim = kernel, kernel.input_dim

    def __call__(self, X1, X2):
        return self.inner(X1, X2)

    def diag(self, X):
        return self.inner.diag(X)

    def cross_grad(self, Z, X):
        return self.inner.cross_grad(Z, X)

    def diag_grad(self, Z):
        return self.inner.diag_grad(Z)


def _dense_expert(e, k, X, Y, Z):
    """One expert's Eqs. 12-15 written out: mean and new-output variance at Z, (S, D)."""
    A = k(X, X) + e.noise_var * np.eye(len(X))
    Ks = k(Z, X)
    mu = e.mean_offset + Ks @ np.linalg.solve(A, Y - e.mean_offset)
    lat = k.diag(Z) - np.einsum("sn,sn->s", Ks, np.linalg.solve(A, Ks.T).T)
    return mu, (lat + e.noise_var)[:, None] * e.inv_w2


def test_mixture_of_experts_with_an_unknown_kernel_matches_the_dense_eq20():
    rng = np.random.default_rng(8)
    experts, data = [], []
    for j, n in enumerate((15, 22, 18)):
        X = rng.normal(size=(n, Q)) * 0.6 + rng.normal(size=Q)
        Y = np.column_stack([np.sin(X @ rng.normal(size=Q)) for _ in range(D)]) + 0.2 * j
        k = RationalQuadratic(ell=0.7 + 0.2 * j)
        experts.append(ExactGPPredictor.from_data(k, X, Y, noise_var=5e-3, output_scales=rng.uniform(0.5, 2.0, D),
                                                  mean=Y.mean(0)))
        data.append((k, X, Y))
    gate_X = np.vstack([X for _, X, _ in data])
    labels = np.concatenate([np.full(len(X), j) for j, (_, X, _) in enumerate(data)])
    mix = MixtureGPPredictor(experts, gate_X, labels, np.full(Q, 0.8), min_gate=0.0)
    assert not stackable(experts) and not mix.stacked
    Z = _queries(rng, gate_X)
    per = [_dense_expert(e, k, X, Y, Z) for e, (k, X, Y) in zip(experts, data)]
    m, v = combine_expert_predictions(mix.gates(Z), np.stack([p[0] for p in per]), np.stack([p[1] for p in per]))
    m_mix, v_mix = mix.mean_var(Z)
    np.testing.assert_allclose(m_mix, m, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(v_mix, v, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(mix.mean_one(Z[0]), m[0], rtol=1e-9, atol=1e-10)
    # the Jacobian of the mixture mean (gates included) against central differences
    h, Zn = 1e-6, Z[:4]
    fd = np.stack([(mix.mean(Zn + h * e) - mix.mean(Zn - h * e)) / (2 * h) for e in np.eye(Q)], -1)
    np.testing.assert_allclose(mix.mean_var_jacobian(Zn)[2], fd, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(mix.mean_jacobian(Zn)[1], fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("linear", [False, True])
def test_stacked_path_equals_the_generic_path_of_undescribed_kernels(linear):
    rng = np.random.default_rng(9)
    experts, X, z = _experts(rng, linear)
    hidden = [ExactGPPredictor(Opaque(e.kernel), e.X, e.alpha, e.L_inv, e.noise_var, e.output_scales, e.mean_offset)
              for e in experts]
    phi = np.full(Q, 0.8)
    fast = MixtureGPPredictor(experts, X, z, phi, min_gate=1e-4)
    generic = MixtureGPPredictor(hidden, X, z, phi, min_gate=1e-4)
    assert fast.stacked and not generic.stacked
    Z = _queries(rng, X)
    for a, b in zip(fast.mean_var(Z), generic.mean_var(Z)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    for s in range(3):
        np.testing.assert_allclose(fast.mean_one(Z[s]), generic.mean_one(Z[s]), rtol=0, atol=1e-9)
