"""ImitationDynamicsFactor: contract tests (analytic and trained GPs), its sample towards
every key against the model that key's draws come from, and bad input."""

import numpy as np
import pytest
from analytic_predictor import AnalyticPredictor
from factor_contract import FactorContract
from gtsam.symbol_shorthand import A, S

from gpfactors.errors import NumericalError
from gpfactors.factors import ImitationDynamicsFactor

N, D = 3, 2  # state and action dimensions
DRAWS = 20000


def make(forward=None, backward_state=None, backward_action=None, **kw):
    forward = AnalyticPredictor(N + D, N, seed=1) if forward is None else forward
    return ImitationDynamicsFactor(forward, S(1), S(0), A(0), state_dim=N, action_dim=D,
                                   backward_state=backward_state, backward_action=backward_action, **kw)


class TestWithBackwardGPs(FactorContract):
    """s_{t+1} | s_t, a_t with backward GPs for s_t and a_t (analytic predictors)."""

    def make_factor(self):
        return make(backward_state=AnalyticPredictor(N + D, N, seed=2),
                    backward_action=AnalyticPredictor(2 * N, D, seed=3))

    def whitened_targets(self, factor):
        return (factor.next_state,)  # s_t and a_t are drawn from the backward GPs (tested below)


class TestWithTrainedGPs(FactorContract):
    """The same factor with real trained GPs (gpfactors.models.gp.regression)."""

    scale = 0.6

    def make_factor(self):
        from trained_gp import trained_predictor

        return make(forward=trained_predictor(N + D, N), backward_state=trained_predictor(N + D, N, seed=1),
                    backward_action=trained_predictor(2 * N, D))

    def whitened_targets(self, factor):
        return (factor.next_state,)


class TestForwardOnly(FactorContract):
    """No backward GP: a conditional density of s_{t+1} only, like GPDynamicsFactor."""

    def make_factor(self):
        return make()


class TestWithControl(FactorContract):
    """A fixed last GP input (the slice's phase): ``z = [s_t; a_t; control]``."""

    def make_factor(self):
        return make(forward=AnalyticPredictor(N + D + 1, N, seed=1), control=[0.4])


def test_control_is_the_forward_gps_last_input_in_the_residual_and_the_action_message():
    """With ``control=c`` the factor equals the same factor on the predictor with c fixed
    (``FixedInputPredictor``), in its residual and Jacobians and in the forward-GP message
    to a_t (same draws for the same seed)."""
    from gpfactors.models.imitation.predictors import FixedInputPredictor

    gp = AnalyticPredictor(N + D + 1, N, seed=5)
    proposal = (np.zeros(D), np.eye(D))
    with_control = make(forward=gp, control=[0.7], action_proposal=proposal)
    fixed = make(forward=FixedInputPredictor(gp, [0.7]), action_proposal=proposal)
    rng = np.random.default_rng(0)
    batch = {S(1): rng.normal(size=(6, N)), S(0): rng.normal(size=(6, N)), A(0): rng.normal(size=(6, D))}
    r1, J1 = with_control.residual(batch, jacobians=True)
    r2, J2 = fixed.residual(batch, jacobians=True)
    np.testing.assert_allclose(r1, r2, rtol=1e-12, atol=1e-12)
    for a, b in zip(J1, J2):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    given = {S(0): batch[S(0)], S(1): batch[S(1)]}
    np.testing.assert_allclose(with_control.sample(A(0), given, 3), fixed.sample(A(0), given, 3), rtol=1e-10)


def test_layout_and_sample_targets():
    f = make()
    assert f.key_list == (S(1), S(0), A(0)) and f.sample_targets == (S(1),)
    assert make(backward_state=AnalyticPredictor(N + D, N)).sample_targets == (S(1), S(0))
    both = make(backward_state=AnalyticPredictor(N + D, N), backward_action=AnalyticPredictor(2 * N, D))
    assert both.sample_targets == (S(1), S(0), A(0)) and both.has_log_normalizer
    forward_msg = make(action_proposal=(np.zeros(D), np.eye(D)))
    assert forward_msg.sample_targets == (S(1), A(0))
    with pytest.raises(NotImplementedError, match="no sampler of s0"):
        f.sample(S(0), {S(1): np.zeros((2, N)), A(0): np.zeros((2, D))}, 0)


def standardized(draws, mean, var):
    return (draws - mean) / np.sqrt(var)


@pytest.mark.parametrize("target", ["state", "action"])
def test_sample_against_the_backward_gp(target):
    """s_t | s_{t+1}, a_t from ``backward_state`` (input ``[s_{t+1}; a_t]``), a_t | s_t, s_{t+1}
    from ``backward_action`` (input ``[s_t; s_{t+1}]``): standardized draws are N(0, I)."""
    back_s, back_a = AnalyticPredictor(N + D, N, seed=2), AnalyticPredictor(2 * N, D, seed=3)
    f = make(backward_state=back_s, backward_action=back_a)
    rng = np.random.default_rng(0)
    s0, s1, a0 = rng.normal(size=N) * 0.7, rng.normal(size=N) * 0.7, rng.normal(size=D) * 0.7
    if target == "state":
        key, given, z, gp = S(0), {S(1): np.tile(s1, (DRAWS, 1)), A(0): np.tile(a0, (DRAWS, 1))}, np.r_[s1, a0], back_s
    else:
        key, given, z, gp = A(0), {S(0): np.tile(s0, (DRAWS, 1)), S(1): np.tile(s1, (DRAWS, 1))}, np.r_[s0, s1], back_a
    draws = f.sample(key, given, np.random.default_rng(4))
    mean, var = gp.mean_var(z[None])
    u = standardized(draws, mean, var)
    assert draws.shape == (DRAWS, mean.shape[1])
    # sd of the mean 1/sqrt(20000) ~ 0.007
    np.testing.assert_allclose(u.mean(0), 0.0, atol=0.03)
    np.testing.assert_allclose(np.cov(u.T), np.eye(u.shape[1]), atol=0.05)
    np.testing.assert_array_equal(f.sample(key, given, 4), draws)  # an int is a seed
    with pytest.raises(ValueError, match="rng must be a numpy.random.Generator"):
        f.sample(key, given, "seed")


class LinearGaussianPredictor:
    """``mean = z M + c``, ``var = v`` (constant): the forward lambda-message is Gaussian in a."""

    def __init__(self, seed=0):
        rng = np.random.default_rng(seed)
        self.input_dim, self.output_dim = N + D, N
        self.M = rng.normal(size=(N + D, N))
        self.c = rng.normal(size=N) * 0.1
        self.v = np.array([0.05, 0.1, 0.2])

    def mean_var(self, Z):
        return Z @ self.M + self.c, np.broadcast_to(self.v, (Z.shape[0], N)).copy()

    def mean_var_jacobian(self, Z):
        mean, var = self.mean_var(Z)
        S_ = Z.shape[0]
        return mean, var, np.broadcast_to(self.M.T, (S_, N, N + D)).copy(), np.zeros((S_, N, N + D))


def test_sample_action_forward_matches_the_closed_form_message():
    """With a linear-Gaussian forward GP and a fixed s_t, the lambda-message to a_t is
    ``N(a*, H^-1)``: ``H = beta G' (C + c V)^-1 G + 1e-2 P``, ``a*`` its minimiser (one
    Newton step is exact), with (m, C) the moments of the s_{t+1} draws, P the proposal
    precision, c ``message_variance_scale`` and beta ``message_tempering``."""
    fwd = LinearGaussianPredictor()
    pm, pc = np.array([0.2, -0.1]), np.array([[0.5, 0.1], [0.1, 0.3]])
    c, beta = 1.5, 2.0
    f = make(forward=fwd, action_proposal=(pm, pc), message_variance_scale=c, message_tempering=beta)
    rng = np.random.default_rng(1)
    s0 = rng.normal(size=N)
    s1 = rng.normal(size=(DRAWS, N)) * np.array([0.3, 0.5, 0.4]) + rng.normal(size=N)
    draws = f.sample(A(0), {S(0): np.tile(s0, (DRAWS, 1)), S(1): s1}, np.random.default_rng(2))
    m, C = s1.mean(0), np.cov(s1, rowvar=False) + 1e-9 * np.eye(N)
    G = fwd.M[N:].T                                   # (N, D): d mean / d a
    b = s0 @ fwd.M[:N] + fwd.c                        # the mean at a = 0
    W = beta * np.linalg.inv(C + c * np.diag(fwd.v))
    ridge = 1e-2 * np.linalg.inv(pc)
    H = G.T @ W @ G + ridge
    a_star = np.linalg.solve(H, G.T @ W @ (m - b) + ridge @ pm)
    cov = np.linalg.inv(H)
    L = np.linalg.cholesky(cov)
    u = np.linalg.solve(L, (draws - a_star).T).T
    np.testing.assert_allclose(u.mean(0), 0.0, atol=0.03)
    np.testing.assert_allclose(np.cov(u.T), np.eye(D), atol=0.05)
    # every state draw is the same s_t: equally weighted components
    assert f.last_action_ess == pytest.approx(f.state_draws, rel=1e-9)
    np.testing.assert_array_equal(f.sample(A(0), {S(0): np.tile(s0, (DRAWS, 1)), S(1): s1}, 2), draws)


class BadVariance:
    input_dim, output_dim = N + D, N

    def mean_var(self, Z):
        return np.zeros((Z.shape[0], N)), np.full((Z.shape[0], N), -1.0)

    def mean_var_jacobian(self, Z):
        m, v = self.mean_var(Z)
        return m, v, np.zeros((Z.shape[0], N, N + D)), np.zeros((Z.shape[0], N, N + D))


def test_non_positive_backward_prediction_is_a_numerical_error():
    f = make(backward_state=BadVariance())
    with pytest.raises(NumericalError, match="backward GP of s0"):
        f.sample(S(0), {S(1): np.zeros((3, N)), A(0): np.zeros((3, D))}, 0)
    g = make(forward=BadVariance(), action_proposal=(np.zeros(D), np.eye(D)))
    with pytest.raises(FloatingPointError, match="forward GP of the action message"):  # NumericalError is one
        g.sample(A(0), {S(0): np.zeros((3, N)), S(1): np.ones((3, N))}, 0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(forward=AnalyticPredictor(N + D, N + 1)), "forward: expected output_dim 3"),
    (dict(backward_state=AnalyticPredictor(N, N)), "backward_state: expected input_dim 5"),
    (dict(backward_action=AnalyticPredictor(2 * N, D + 1)), "backward_action: expected input_dim 6 and output_dim 2"),
    (dict(action_proposal=(np.zeros(D + 1), np.eye(D))), "action_proposal"),
    (dict(message_variance_scale=0.0), "message_variance_scale"),
    (dict(newton_steps=0), "newton_steps"),
    (dict(state_draws=0), "state_draws"),
    (dict(message_tempering=-1.0), "message_tempering"),
])
def test_bad_construction_names_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make(**kwargs)
