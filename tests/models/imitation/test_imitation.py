"""The imitation DBN (Fig. 1) as a gtsam graph: structure, the exact human-only posterior,
the forward GP factor with its backward samplers."""

import gtsam
import numpy as np
import pytest

from gpfactors.factors import BalancePrior, LinearGaussianFactor, SmoothnessFactor
from gpfactors.models.imitation.action_space import ActionSpace
from gpfactors.models.gp.regression import GPRegression
from gpfactors.models.imitation.dbn import (
    DYNAMICS_DIM,
    ConcatPredictor,
    ImitationDynamicsFactor,
    ImitationNoise,
    action_key,
    build_imitation_graph,
    kinematic_posterior,
    kinematic_probes,
    sample_kinematic_posterior,
    state_key,
)
from gpfactors.models.gp.kernels import RBFKernel

D, d = 21, 4
n = d + DYNAMICS_DIM


def _space(seed=0, T=12):
    rng = np.random.default_rng(seed)
    demos = [np.cumsum(rng.normal(0, 0.05, (T, D)), axis=0) for _ in range(3)]
    return ActionSpace.fit(demos, d), np.mean(demos, axis=0)


def _gp(q, out, seed):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((30, q))
    Y = np.tanh(X[:, :out]) + 0.1 * rng.standard_normal((30, out))
    return GPRegression(X, Y, RBFKernel(q, lengthscale=1.5), noise_var=0.05).predictor()


def _models():
    forward = ConcatPredictor([_gp(n + d, d, 1), _gp(n + d, DYNAMICS_DIM, 2)], skip=list(range(d)) + [-1] * 6)
    back_s = ConcatPredictor([_gp(n + d, n, 3)])
    back_a = ConcatPredictor([_gp(2 * n, d, 4)], skip=[n + i for i in range(d)])
    return forward, back_s, back_a


def test_graph_structure_small_T():
    space, m = _space(T=5)
    forward, back_s, back_a = _models()
    dbn = build_imitation_graph(space, m, forward=forward, backward_state=back_s, backward_action=back_a,
                                start_joints=m[0], start_dynamics=np.zeros(6), balance=True)
    T = 5
    assert dbn.factor_counts == {"human": T, "smoothness": T - 1, "action_prior": 1, "robot_kinematics": 1,
                                 "sensors": 1, "dynamics": T, "balance": T}
    assert dbn.graph.size() == sum(dbn.factor_counts.values())
    assert dbn.actions == [action_key(t) for t in range(T)]
    assert dbn.states == [state_key(t) for t in range(T + 1)]
    kinds = {}
    for i in range(dbn.graph.size()):
        f = dbn.graph.at(i)
        keys = [int(k) for k in f.keys()]
        kinds.setdefault(type(f).__name__, []).append(keys)
        if isinstance(f, ImitationDynamicsFactor):
            t = dbn.states.index(keys[0]) - 1
            # s_{t+1} | s_t, a_t: the arrows of Fig. 1
            assert keys == [state_key(t + 1), state_key(t), action_key(t)]
            assert set(f.sample_targets) == set(keys)
        if isinstance(f, BalancePrior):
            assert f.indices.tolist() == list(range(d, n))      # only the d_t part of s_t
        if isinstance(f, SmoothnessFactor):
            t = dbn.actions.index(keys[0])
            assert keys == [action_key(t), action_key(t + 1)]
    # every variable has an initial value; the DBN is loopy (a_t and s_t both feed s_{t+1})
    for k in dbn.actions + dbn.states:
        assert dbn.initial.exists(k)
    assert dbn.ordering[0] == state_key(0) and len(dbn.ordering) == 2 * T + 1
    # without the forward model: the human-only graph, and no balance evidence allowed
    kin = build_imitation_graph(space, m)
    assert kin.states == [] and kin.graph.size() == 2 * T
    with pytest.raises(ValueError, match="balance"):
        build_imitation_graph(space, m, balance=True)
    with pytest.raises(ValueError, match="human_motion"):
        build_imitation_graph(space, m[:, :5])
    with pytest.raises(ValueError, match="action_message"):
        build_imitation_graph(space, m, forward=forward, action_message="sideways")
    # the forward lambda-messages make a_t a sample target even without the action GP
    fwd = build_imitation_graph(space, m, forward=forward, action_message="forward")
    dyn = [fwd.graph.at(i) for i in range(fwd.graph.size()) if isinstance(fwd.graph.at(i), ImitationDynamicsFactor)]
    assert all(action_key(t) in f.sample_targets for t, f in enumerate(dyn))


def test_kinematic_posterior_matches_gtsam_map_and_marginals():
    space, m = _space(T=8)
    noise = ImitationNoise(sigma_w=0.1, sigma_a=0.05)
    mean, L = kinematic_posterior(space, m, noise)
    dbn = build_imitation_graph(space, m, noise)
    params = gtsam.LevenbergMarquardtParams()
    result = gtsam.LevenbergMarquardtOptimizer(dbn.graph, dbn.initial, params).optimize()
    got = np.stack([result.atVector(k) for k in dbn.actions])
    np.testing.assert_allclose(mean, got, atol=1e-8)
    marg = gtsam.Marginals(dbn.graph, result)
    cov = np.linalg.inv(L @ L.T)
    for t in (0, 3, 7):
        np.testing.assert_allclose(cov[t * d:(t + 1) * d, t * d:(t + 1) * d],
                                   marg.marginalCovariance(action_key(t)), rtol=1e-6, atol=1e-12)
    # joint draws have the posterior's moments (2000 draws: 5% relative on the variances)
    draws = sample_kinematic_posterior(mean, L, 2000, np.random.default_rng(0))
    assert draws.shape == (2000, 8, d)
    np.testing.assert_allclose(draws.reshape(2000, -1).var(0), np.diag(cov), rtol=0.12)
    # the human factor is Eq. 1: residual zero where m_t = C a_t + mean
    f = LinearGaussianFactor(action_key(0), space.C, noise.human_covariance(D), measured=space.decode(mean[0]),
                             mean=space.mean)
    assert f.log_potential({action_key(0): mean[:1]})[0] == pytest.approx(0.0, abs=1e-20)


def test_kinematic_probes_are_the_mean_offset_along_each_component():
    space, m = _space(T=9)
    noise = ImitationNoise(sigma_w=0.1, sigma_a=0.05)
    mean, L = kinematic_posterior(space, m, noise)
    # the marginal standard deviations from gtsam's marginals at the MAP (an independent path)
    dbn = build_imitation_graph(space, m, noise)
    result = gtsam.LevenbergMarquardtOptimizer(dbn.graph, dbn.initial, gtsam.LevenbergMarquardtParams()).optimize()
    marg = gtsam.Marginals(dbn.graph, result)
    sd = np.median([np.sqrt(np.diag(marg.marginalCovariance(action_key(t)))) for t in range(9)], axis=0)
    probes = kinematic_probes(mean, L, 2.5)
    assert probes.shape == (2 * d, 9, d)
    for k in range(d):
        step = np.zeros(d)
        step[k] = 2.5 * sd[k]
        np.testing.assert_allclose(probes[2 * k], mean + step, rtol=0, atol=1e-9)
        np.testing.assert_allclose(probes[2 * k + 1], mean - step, rtol=0, atol=1e-9)
    # the chain's end slices are less certain than its middle: the median is a middle slice's
    ends = np.sqrt(np.diag(marg.marginalCovariance(action_key(0))))
    assert np.all(ends > sd)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="amplitude"):
            kinematic_probes(mean, L, bad)


def test_dynamics_factor_samples_every_key_from_its_gp():
    forward, back_s, back_a = _models()
    f = ImitationDynamicsFactor(forward, state_key(1), state_key(0), action_key(0), state_dim=n, action_dim=d,
                                backward_state=back_s, backward_action=back_a)
    rng = np.random.default_rng(0)
    S0, S1, A0 = rng.standard_normal((50, n)), rng.standard_normal((50, n)), rng.standard_normal((50, d))
    draw = f.sample(state_key(1), {state_key(0): S0, action_key(0): A0}, np.random.default_rng(1))
    mean, var = forward.mean_var(np.hstack([S0, A0]))
    assert draw.shape == (50, n)
    assert np.all(np.abs(draw - mean) < 6 * np.sqrt(var))
    s_draw = f.sample(state_key(0), {state_key(1): S1, action_key(0): A0}, np.random.default_rng(1))
    ms, vs = back_s.mean_var(np.hstack([S1, A0]))
    assert s_draw.shape == (50, n) and np.all(np.abs(s_draw - ms) < 6 * np.sqrt(vs))
    a_draw = f.sample(action_key(0), {state_key(0): S0, state_key(1): S1}, np.random.default_rng(1))
    ma, va = back_a.mean_var(np.hstack([S0, S1]))
    assert a_draw.shape == (50, d) and np.all(np.abs(a_draw - ma) < 6 * np.sqrt(va))
    # the skip makes the action GP predict a change of k_{t+1}
    np.testing.assert_allclose(ma - S1[:, :d], back_a.parts[0].mean_var(np.hstack([S0, S1]))[0])
    # without backward GPs only s_{t+1} can be sampled
    g = ImitationDynamicsFactor(forward, state_key(1), state_key(0), action_key(0), state_dim=n, action_dim=d)
    assert g.sample_targets == (state_key(1),)
    with pytest.raises(NotImplementedError):
        g.sample(action_key(0), {state_key(0): S0, state_key(1): S1}, rng)
    with pytest.raises(ValueError, match="backward_action"):
        ImitationDynamicsFactor(forward, state_key(1), state_key(0), action_key(0), state_dim=n, action_dim=d,
                                backward_action=back_s)


def test_concat_predictor_jacobian_and_factor_linearization():
    forward, _, _ = _models()
    Z = np.random.default_rng(3).standard_normal((3, n + d))
    mean, var, dmean, dvar = forward.mean_var_jacobian(Z)
    eps = 1e-6
    for j in range(n + d):
        Zp, Zm = Z.copy(), Z.copy()
        Zp[:, j] += eps
        Zm[:, j] -= eps
        mp, vp = forward.mean_var(Zp)
        mm, vm = forward.mean_var(Zm)
        np.testing.assert_allclose(dmean[:, :, j], (mp - mm) / (2 * eps), atol=1e-6)
        np.testing.assert_allclose(dvar[:, :, j], (vp - vm) / (2 * eps), atol=1e-6)
    # the gtsam view: linearize() Jacobians equal central differences of the whitened residual
    f = ImitationDynamicsFactor(forward, state_key(1), state_key(0), action_key(0), state_dim=n, action_dim=d)
    vals = gtsam.Values()
    rng = np.random.default_rng(4)
    for k, dim in ((state_key(1), n), (state_key(0), n), (action_key(0), d)):
        vals.insert(k, rng.standard_normal(dim))
    A, b = f.linearize(vals).jacobian()
    batch = f.values_batch(vals)
    col = 0
    for k in f.key_list:
        for i in range(f.key_dims[k]):
            bp = {kk: v.copy() for kk, v in batch.items()}
            bm = {kk: v.copy() for kk, v in batch.items()}
            bp[k][0, i] += eps
            bm[k][0, i] -= eps
            num = (f.residual(bp)[0][0] - f.residual(bm)[0][0]) / (2 * eps)
            np.testing.assert_allclose(A[:, col], num, atol=1e-5)
            col += 1


class _LinearDynamics:
    """A forward model ``s_{t+1} = [a_t; B (a_t - a_bal)] + N(0, var (1 + 0.01 tanh(s_t[0])^2))``:
    linear in a_t, so the action beliefs are Gaussian and gtsam's MAP is their mean (to
    ~1e-3); the variance's tiny dependence on s_t keeps the factor nonlinear, so NBP
    samples its messages (``sample_action_forward``) instead of linearising them."""

    def __init__(self, B, a_bal, var):
        self.B, self.a_bal, self.var = B, a_bal, var
        self.input_dim, self.output_dim = n + d, n

    def mean_var(self, Z):
        a = Z[:, n:]
        mean = np.hstack([a, (a - self.a_bal) @ self.B.T])
        scale = 1.0 + 0.01 * np.tanh(Z[:, :1]) ** 2
        return mean, self.var * np.broadcast_to(scale, mean.shape).copy()

    def mean_var_jacobian(self, Z):
        mean, var = self.mean_var(Z)
        dmean = np.zeros((Z.shape[0], n, n + d))
        dmean[:, :d, n:] = np.eye(d)
        dmean[:, d:, n:] = self.B
        th = np.tanh(Z[:, 0])
        dvar = np.zeros_like(dmean)
        dvar[:, :, 0] = (self.var * 0.02 * th * (1 - th**2))[:, None]
        return mean, var, dmean, dvar


@pytest.mark.parametrize("seed", [0, 1])
def test_nbp_balance_evidence_moves_the_action_beliefs_to_the_exact_posterior(seed):
    """The forward lambda-messages to a_t carry the balance evidence on d_{t+1}: with it the
    NBP action beliefs move from the human-only posterior to the exact (linear-Gaussian)
    posterior, by several belief sd."""
    from gpfactors.inference import OptimizeOptions, nbp, optimize

    space, m = _space(seed=seed, T=4)
    prior_mean, _ = kinematic_posterior(space, m)
    a_bal = prior_mean.mean(0) + 0.4          # the balanced action, away from the human's
    B = np.zeros((DYNAMICS_DIM, d))
    B[:d, :d] = 3.0 * np.eye(d)
    fwd = _LinearDynamics(B, a_bal, 0.01)
    kw = dict(forward=fwd, start_joints=m[0], start_dynamics=np.zeros(6), action_message="forward")
    free = build_imitation_graph(space, m, balance=False, **kw)
    held = build_imitation_graph(space, m, balance=True, **kw)
    exact = optimize(held.graph, held.initial, OptimizeOptions(max_iterations=50))
    b_free = nbp(free.graph, free.initial, n_particles=150, iterations=1, seed=seed, ordering=free.ordering)
    b_held = nbp(held.graph, held.initial, n_particles=150, iterations=1, seed=seed, ordering=held.ordering)
    for t, k in enumerate(held.actions):
        before, after, want = b_free[k].mean(), b_held[k].mean(), exact.atVector(k)
        sd = np.sqrt(np.diag(b_free[k].covariance()))
        # without balance evidence the beliefs are the human-only posterior
        np.testing.assert_allclose(before, prior_mean[t], atol=0.5 * sd.max())
        shift = want - before
        assert np.max(np.abs(shift) / sd) > 2.0           # the exact answer is far away
        frac = (after - before) @ shift / (shift @ shift)
        assert 0.6 < frac < 1.4, (t, frac)                  # NBP gets there (Monte Carlo, loopy)
        mode_frac = (b_held[k].mode() - before) @ shift / (shift @ shift)
        assert 0.5 < mode_frac < 1.5, (t, mode_frac)        # and so does the executed argmax


def test_expected_balance_adds_the_forward_models_variance_cost_per_slice():
    """With ``expected_balance=w`` the DBN has one ExpectedBalanceFactor per slice on
    (s_t, a_t); the graph's error grows by w/2 sum_t sum_i var_i(z_t) / b_i^2, the
    balance components' predictive variances of the unscaled forward model."""
    from gpfactors.factors import ExpectedBalanceFactor
    from gpfactors.models.imitation.dbn import ScaledVariancePredictor

    space, m = _space(T=5)
    forward, back_s, back_a = _models()
    noise = ImitationNoise()
    kw = dict(backward_state=back_s, backward_action=back_a, start_joints=m[0], start_dynamics=np.zeros(6),
              balance=True)
    plain = build_imitation_graph(space, m, noise, forward=ScaledVariancePredictor(forward, 0.01), **kw)
    risk = build_imitation_graph(space, m, noise, forward=ScaledVariancePredictor(forward, 0.01), **kw,
                                 expected_balance=2.0, balance_forward=forward)
    assert risk.factor_counts["expected_balance"] == 5
    added = [risk.graph.at(i) for i in range(risk.graph.size()) if isinstance(risk.graph.at(i), ExpectedBalanceFactor)]
    assert [[int(k) for k in f.keys()] for f in added] == [[state_key(t), action_key(t)] for t in range(5)]
    values = risk.initial
    Z = np.stack([np.concatenate([values.atVector(state_key(t)), values.atVector(action_key(t))]) for t in range(5)])
    _, var = forward.mean_var(Z)
    sig = np.asarray(noise.balance, dtype=np.float64)
    used = np.flatnonzero(np.isfinite(sig))
    expected = 0.5 * 2.0 * (var[:, d + used] / sig[used] ** 2).sum()
    assert risk.graph.error(values) - plain.graph.error(values) == pytest.approx(expected, rel=1e-9)
    assert "expected_balance" not in plain.factor_counts or plain.factor_counts["expected_balance"] == 0


def test_last_evaluation_predictor_calls_the_gp_once_per_input():
    """An equal Z again returns the kept arrays without a GP call (``mean_var`` also from a
    kept ``mean_var_jacobian``); another Z calls the GP; the values are the GP's."""
    from gpfactors.models.imitation.predictors import LastEvaluationPredictor

    gp = _gp(5, 3, 0)
    calls = []

    class Counting:
        input_dim, output_dim = gp.input_dim, gp.output_dim

        def mean_var(self, Z):
            calls.append("mean_var")
            return gp.mean_var(Z)

        def mean_var_jacobian(self, Z):
            calls.append("jacobian")
            return gp.mean_var_jacobian(Z)

    kept = LastEvaluationPredictor(Counting())
    rng = np.random.default_rng(0)
    Z, Z2 = rng.normal(size=(4, 5)), rng.normal(size=(4, 5))
    first = kept.mean_var_jacobian(Z)
    again = kept.mean_var_jacobian(Z.copy())
    mean, var = kept.mean_var(Z)
    assert calls == ["jacobian"]
    for a, b in zip(first, gp.mean_var_jacobian(Z)):
        np.testing.assert_array_equal(a, b)
    assert all(a is b for a, b in zip(first, again)) and mean is first[0] and var is first[1]
    kept.mean_var(Z2)
    kept.mean_var_jacobian(Z2)  # a kept mean_var has no Jacobians
    np.testing.assert_array_equal(kept.mean_var(Z2)[0], gp.mean_var(Z2)[0])
    assert calls == ["jacobian", "mean_var", "jacobian"]
