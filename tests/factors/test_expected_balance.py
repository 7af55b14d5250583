"""ExpectedBalanceFactor: the factor contract, the expected-cost identity, bad input."""

import numpy as np
import pytest
from factor_contract import FactorContract
from gtsam.symbol_shorthand import A, S
from trained_gp import trained_predictor

from gpfactors.factors import BalancePrior, ExpectedBalanceFactor

N, D = 3, 2  # state and action dimensions of the toy forward model (input N + D, output N)


def make(weight=1.0, indices=(0, 2), sigmas=(0.2, 0.5)):
    return ExpectedBalanceFactor(trained_predictor(N + D, N), S(0), A(0), state_dim=N, action_dim=D,
                                 indices=list(indices), sigmas=list(sigmas), weight=weight)


class TestExpectedBalance(FactorContract):
    def make_factor(self):
        return make(weight=0.7)


class TestExpectedBalanceWithControl(FactorContract):
    """A fixed last GP input (the slice's phase): ``z = [s_t; a_t; control]``."""

    def make_factor(self):
        return ExpectedBalanceFactor(trained_predictor(N + D + 1, N), S(0), A(0), state_dim=N, action_dim=D,
                                     indices=[1], sigmas=[0.3], control=[0.25])


def test_cost_is_the_balance_prior_in_expectation_minus_the_mean_term():
    """2 error = E[||BalancePrior residual||^2] - ||BalancePrior residual at the mean||^2,
    the expectation by Monte Carlo over the GP's predictive distribution (40000 draws;
    tolerance 3 % of the expectation, about 10 standard errors)."""
    f = make()
    gp = f.predictor
    rng = np.random.default_rng(0)
    s, a = rng.normal(size=N), rng.normal(size=D)
    mean, var = gp.mean_var(np.concatenate([s, a])[None])
    draws = mean + np.sqrt(var) * rng.standard_normal((40000, N))
    prior = BalancePrior(S(1), N, [0, 2], [0.2, 0.5])
    r_draws, _ = prior.residual({S(1): draws})
    r_mean, _ = prior.residual({S(1): mean})
    expected = float((r_draws ** 2).sum(1).mean() - (r_mean ** 2).sum())
    r, _ = f.residual({S(0): s[None], A(0): a[None]})
    assert r.shape == (1, 1)
    assert r[0, 0] ** 2 == pytest.approx(expected, rel=0.03)


def test_cost_grows_away_from_the_training_inputs():
    """Far from the data the predictive variance, and so the cost, is larger than at a
    training input."""
    f = make()
    near = np.zeros((1, N + D))
    far = np.full((1, N + D), 6.0)
    r_near, _ = f.residual({S(0): near[:, :N], A(0): near[:, N:]})
    r_far, _ = f.residual({S(0): far[:, :N], A(0): far[:, N:]})
    assert r_far[0, 0] > 2 * r_near[0, 0]


def test_weight_scales_the_squared_residual():
    batch = {S(0): np.ones((2, N)) * 0.3, A(0): np.ones((2, D)) * -0.2}
    r1, _ = make(1.0).residual(batch)
    r4, _ = make(4.0).residual(batch)
    np.testing.assert_allclose(r4, 2.0 * r1, rtol=1e-12)


@pytest.mark.parametrize("kwargs, match", [
    ({"weight": 0.0}, "weight: expected a positive number"),
    ({"weight": float("nan")}, "weight"),
    ({"indices": (0, 3)}, r"indices: expected components in \[0, 3\)"),
    ({"indices": ()}, "indices: expected a non-empty"),
    ({"sigmas": (0.2, 0.0)}, "sigmas"),
])
def test_bad_input_names_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make(**kwargs)


def test_predictor_of_the_wrong_input_dimension_is_rejected():
    with pytest.raises(ValueError, match=r"predictor: expected input_dim 5 "):
        ExpectedBalanceFactor(trained_predictor(4, N), S(0), A(0), state_dim=N, action_dim=D, indices=[0],
                              sigmas=[0.1])
