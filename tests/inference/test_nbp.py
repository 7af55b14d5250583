"""NBP against exact answers: gtsam.Marginals on linear-Gaussian graphs, grids on bimodal ones."""

import pickle
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import A, X

from gpfactors.factors import LinearGaussianFactor, SmoothnessFactor
from gpfactors.inference import GaussianMixture, NBPOptions, NBPProblem, nbp, nbp_beliefs, nbp_init, nbp_step

sys.path.insert(0, str(Path(__file__).parent))
from _nbp_problems import (HeteroscedasticPredictor, LinearTransition, NearlyLinearPull,  # noqa: E402
                           RangeMeasurement, bimodal_pair, exact_marginals, grid_kl, linear_chain,
                           linear_dbn, loopy_cycle)

MEAN_TOL = 0.1  # belief mean error in posterior standard deviations
VAR_TOL = 0.15  # relative error of each marginal variance


def assert_matches_marginals(beliefs, exact):
    for k, (mean, cov) in exact.items():
        b = beliefs[k]
        sd = np.sqrt(np.diag(cov))
        z = np.abs(b.mean() - mean) / sd
        rel = np.abs(np.diag(b.covariance()) / np.diag(cov) - 1.0)
        assert z.max() < MEAN_TOL, (gtsam.DefaultKeyFormatter(k), z)
        assert rel.max() < VAR_TOL, (gtsam.DefaultKeyFormatter(k), rel)


@pytest.mark.parametrize("mode", ["auto", "laplace"])
def test_linear_chain_matches_marginals(mode):
    """``auto``: exact linear messages; ``laplace``: Monte-Carlo messages from 500 draws."""
    graph, initial, keys = linear_chain(T=20, d=2)
    exact = exact_marginals(graph, initial, keys)
    beliefs = nbp(graph, initial, n_particles=500, seed=0, options=NBPOptions(message_mode=mode))
    assert beliefs.diagnostics.tree and beliefs.converged and beliefs.iterations == 1
    assert_matches_marginals(beliefs, exact)
    if mode == "auto":  # linear factors integrate the source mixture exactly
        for k, (mean, cov) in exact.items():
            np.testing.assert_allclose(beliefs[k].mean(), mean, atol=1e-6)
            np.testing.assert_allclose(beliefs[k].covariance(), cov, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("schedule,damping,mode", [("synchronous", 0.0, "laplace"), ("residual", 0.0, "laplace"),
                                                   ("forward-backward", 0.3, "laplace"), ("synchronous", 0.0, "auto")])
def test_loopy_cycle_matches_marginals(schedule, damping, mode):
    graph, initial, keys = loopy_cycle()
    exact = exact_marginals(graph, initial, keys)
    beliefs = nbp(graph, initial, n_particles=500, iterations=8, seed=0, schedule=schedule,
                  options=NBPOptions(damping=damping, tol=0.0, message_mode=mode))
    assert not beliefs.diagnostics.tree and beliefs.iterations == 8
    assert len(beliefs.changes) == 8 and np.isinf(beliefs.changes[0])
    assert max(beliefs.changes[-3:]) < 0.1  # the beliefs have settled (Hellinger per iteration)
    assert_matches_marginals(beliefs, exact)


def test_loopy_convergence_flag_and_early_stop():
    graph, initial, _ = loopy_cycle()
    beliefs = nbp(graph, initial, n_particles=300, iterations=30, seed=1, schedule="synchronous",
                  options=NBPOptions(tol=0.05))
    assert beliefs.converged
    assert beliefs.iterations < 30 and beliefs.changes[-1] < 0.05


def test_batched_factors_chain_matches_marginals():
    """Our factors (fast path, ``sample`` messages): smoothness chain with linear observations."""
    rng = np.random.default_rng(5)
    T, d = 12, 2
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorVector(A(0), np.zeros(d), gtsam.noiseModel.Isotropic.Sigma(d, 1.0)))
    C = np.array([[1.0, 0.5], [0.0, 1.0]])
    truth = np.cumsum(rng.normal(size=(T, d)) * 0.4, axis=0)
    for t in range(T):
        initial.insert(A(t), np.zeros(d))
        if t + 1 < T:
            graph.add(SmoothnessFactor(A(t), A(t + 1), np.array([0.4, 0.3])))
        z = C @ truth[t] + rng.normal(size=2) * np.array([0.3, 0.5])
        graph.add(LinearGaussianFactor(A(t), C, np.array([0.09, 0.25]), measured=z))
    exact = exact_marginals(graph, initial, [A(t) for t in range(T)])
    for mode in ("auto", "laplace"):
        beliefs = nbp(graph, initial, n_particles=500, seed=2, options=NBPOptions(message_mode=mode))
        assert_matches_marginals(beliefs, exact)


def test_bimodal_pair_against_grid():
    graph, initial, keys, truth = bimodal_pair()
    beliefs = nbp(graph, initial, n_particles=1000, seed=0)
    for k in keys:
        grid, p = truth[k]
        kl = grid_kl(p, beliefs[k].logpdf(grid[:, None]))
        assert kl < 0.05, (gtsam.DefaultKeyFormatter(k), kl)
    # the Gaussian answer is unimodal; the belief has two modes near +-1
    modes, _ = beliefs[keys[0]].modes()
    assert np.any(np.abs(modes[:, 0] - 1.0) < 0.15) and np.any(np.abs(modes[:, 0] + 1.0) < 0.15)


def range_localization():
    """Two 2-D positions: p0 ranged from two beacons (mirror-bimodal), p1 = p0 + step with a weak prior.

    Returns graph, initial, keys, the grid points ``(G, 2)`` and the brute-force grid
    marginals ``{key: (G,) weights}`` (the isotropic step factor is separable per axis).
    """
    p0, p1 = X(0), X(1)
    beacons = [np.array([-1.0, 0.0]), np.array([1.0, 0.0])]
    true_p0 = np.array([0.3, 1.2])
    r_sigma, s_sigma, step = 0.25, 0.3, np.array([0.5, 0.2])
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorVector(p0, np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, 2.0)))
    ranges = [float(np.linalg.norm(true_p0 - bc)) for bc in beacons]
    for bc, z in zip(beacons, ranges):
        graph.add(RangeMeasurement(p0, bc, z, r_sigma))
    graph.add(gtsam.BetweenFactorVector(p0, p1, step, gtsam.noiseModel.Isotropic.Sigma(2, s_sigma)))
    graph.add(gtsam.PriorFactorVector(p1, np.array([0.5, 0.5]), gtsam.noiseModel.Isotropic.Sigma(2, 2.5)))
    initial.insert(p0, np.array([0.1, 0.1]))
    initial.insert(p1, np.array([0.1, 0.1]))
    g = np.linspace(-4.0, 4.0, 121)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], 1)  # (G, 2)
    lp0 = -0.5 * (pts**2).sum(1) / 4.0
    for bc, z in zip(beacons, ranges):
        lp0 += -0.5 * ((np.linalg.norm(pts - bc, axis=1) - z) / r_sigma) ** 2
    P0 = np.exp(lp0 - lp0.max()).reshape(g.size, g.size)
    P1 = np.exp(-0.5 * ((pts - 0.5) ** 2).sum(1) / 2.5**2).reshape(g.size, g.size)
    K = [np.exp(-0.5 * ((g[None, :] - g[:, None] - step[a]) / s_sigma) ** 2) for a in range(2)]  # [x, y]
    m0 = P0 * (K[0] @ P1 @ K[1].T)
    m1 = P1 * (K[0].T @ P0 @ K[1])
    return graph, initial, (p0, p1), pts, {p0: m0.ravel() / m0.sum(), p1: m1.ravel() / m1.sum()}


@pytest.mark.slow
def test_bimodal_2d_localization_against_grid():
    graph, initial, keys, pts, truth = range_localization()
    beliefs = nbp(graph, initial, n_particles=1000, seed=0)
    for k in keys:
        kl = grid_kl(truth[k], beliefs[k].logpdf(pts))
        assert kl < 0.05, (gtsam.DefaultKeyFormatter(k), kl)
    # gtsam's Gaussian answer sits at one mirror image only; the belief keeps both
    modes, _ = beliefs[keys[0]].modes()
    assert np.any(modes[:, 1] > 0.8) and np.any(modes[:, 1] < -0.8)


def test_same_seed_same_beliefs_and_step_driver():
    graph, initial, keys = loopy_cycle()
    options = NBPOptions(n_particles=100, iterations=3, schedule="synchronous", tol=0.0, message_mode="laplace")
    a = nbp(graph, initial, seed=11, options=options)
    b = nbp(graph, initial, seed=11, options=options)
    c = nbp(graph, initial, seed=12, options=options)
    for k in keys:
        np.testing.assert_array_equal(a[k].means, b[k].means)
        assert not np.array_equal(a[k].means, c[k].means)
    # the init/step driver with the same generator reproduces nbp
    problem = NBPProblem(graph, initial, options)
    state = nbp_init(problem)
    rng = np.random.default_rng(11)
    for _ in range(3):
        state, info = nbp_step(problem, state, rng)
        assert info.messages == len(problem.edges)
    assert state.iteration == 3 and len(state.changes) == 3
    for k in keys:
        np.testing.assert_array_equal(state.beliefs[k].means, a[k].means)
    assert nbp_beliefs(problem, state).diagnostics == a.diagnostics._replace(seconds=state.seconds)


def test_step_returns_a_new_state_and_leaves_the_old_one():
    """``nbp_step`` is a function of (problem, state, generator state): the input state is
    unchanged, stepping it again from the same generator state gives the same new state,
    and a state's mappings are read-only."""
    graph, initial, keys = loopy_cycle()
    problem = NBPProblem(graph, initial, NBPOptions(n_particles=60, schedule="synchronous", message_mode="laplace"))
    s0 = nbp_init(problem)
    s1, _ = nbp_step(problem, s0, np.random.default_rng(5))
    assert s0.iteration == 0 and all(m is None for m in s0.messages.values()) and not s0.beliefs
    assert set(s0.versions.values()) == {0} and s1.iteration == 1
    s2a, _ = nbp_step(problem, s1, np.random.default_rng(6))
    s2b, _ = nbp_step(problem, s1, np.random.default_rng(6))
    for k in keys:
        np.testing.assert_array_equal(s2a.beliefs[k].means, s2b.beliefs[k].means)
    for e in problem.edges:
        np.testing.assert_array_equal(s2a.messages[e].means, s2b.messages[e].means)
    assert s1.iteration == 1 and s2a.iteration == 2 and s2a.versions[problem.edges[0]] == 2
    with pytest.raises(TypeError):
        s1.messages[problem.edges[0]] = None
    copy = pickle.loads(pickle.dumps(s1))  # a state can be saved and stepped later
    s2c, _ = nbp_step(problem, copy, np.random.default_rng(6))
    for k in keys:
        np.testing.assert_array_equal(s2c.beliefs[k].means, s2a.beliefs[k].means)
    with pytest.raises(ValueError, match="state must be an NBPState"):
        nbp_step(problem, {"messages": {}}, 0)


def test_options_are_validated_naming_the_field():
    for field, value in [("n_particles", 1), ("iterations", 0), ("schedule", "bogus"), ("damping", 1.0),
                         ("tol", -1.0), ("product_method", "bogus"), ("message_mode", "bogus"),
                         ("bandwidth", "wide"), ("bandwidth", 0.0), ("prior_scale", 0.0), ("null_precision", -1.0),
                         ("max_newton", -1), ("belief_particles", 1), ("max_step", 0.0),
                         ("integrate_kernels", "always")]:
        with pytest.raises(ValueError, match=field):
            NBPOptions(**{field: value})
    opts = NBPOptions(n_particles=50)
    assert opts.belief_components == 200 and opts.replace(belief_particles=7).belief_components == 7
    with pytest.raises(ValueError, match="n_particles"):
        opts.replace(n_particles=1)
    with pytest.raises(Exception):  # frozen
        opts.n_particles = 3
    assert NBPOptions(max_step=None).max_step is None and NBPOptions(bandwidth=0.5).bandwidth == 0.5


def test_setting_keywords_are_deprecated_but_give_the_same_beliefs():
    graph, initial, keys = loopy_cycle()
    with pytest.warns(DeprecationWarning, match="NBPOptions"):
        old = nbp(graph, initial, n_particles=80, iterations=2, seed=3, tol=0.0, message_mode="laplace")
    new = nbp(graph, initial, n_particles=80, iterations=2, seed=3, options=NBPOptions(tol=0.0, message_mode="laplace"))
    for k in keys:
        np.testing.assert_array_equal(old[k].means, new[k].means)
    with pytest.raises(TypeError, match="unexpected keyword argument 'n_particle'"):
        nbp(graph, initial, n_particle=80)


def test_deprecated_mutable_init_and_step_reproduce_nbp():
    from gpfactors.inference.belief_propagation import state_beliefs

    graph, initial, keys = loopy_cycle()
    with pytest.warns(DeprecationWarning, match="nbp_init"):
        run = nbp_init(graph, initial, 100, schedule="synchronous", tol=0.0, message_mode="laplace")
    rng = np.random.default_rng(11)
    for _ in range(3):
        with pytest.warns(DeprecationWarning, match="nbp_step"):
            same, info = nbp_step(run, rng)
        assert same is run and info.messages == len(run.edges)
    with pytest.warns(DeprecationWarning, match="nbp_beliefs"):
        beliefs = state_beliefs(run)
    a = nbp(graph, initial, n_particles=100, iterations=3, seed=11,
            options=NBPOptions(schedule="synchronous", tol=0.0, message_mode="laplace"))
    assert run.iterations == 3 and not run.tree
    for k in keys:
        np.testing.assert_array_equal(beliefs[k].means, a[k].means)


def test_evidence_clamps_keys_and_beliefs_api():
    graph, initial, keys = linear_chain(T=6, d=2)
    observed = {keys[3]: np.array([3.0, 1.5])}
    beliefs = nbp(graph, initial, n_particles=200, seed=0, evidence=observed)
    assert keys[3] not in beliefs and len(beliefs) == 5
    with pytest.raises(KeyError, match="observed"):
        beliefs[keys[3]]
    # same answer as a graph with a very tight prior on the observed key
    tight = gtsam.NonlinearFactorGraph(graph)
    tight.add(gtsam.PriorFactorVector(keys[3], observed[keys[3]], gtsam.noiseModel.Isotropic.Sigma(2, 1e-4)))
    exact = exact_marginals(tight, initial, [k for k in keys if k != keys[3]])
    assert_matches_marginals(beliefs, exact)
    b = beliefs[keys[2]]
    assert isinstance(b, GaussianMixture)
    assert b.sample(7, np.random.default_rng(0)).shape == (7, 2)
    assert b.logpdf(np.zeros((3, 2))).shape == (3,)
    assert b.mode().shape == (2,) and np.linalg.norm(b.mode() - b.mean()) < 0.2
    modes = beliefs.modes()
    assert modes.exists(keys[0]) and not modes.exists(keys[3])
    assert beliefs.means().atVector(keys[2]).shape == (2,)


# ---- bad input ------------------------------------------------------------------------------
def test_key_missing_from_initial_is_named():
    graph, initial, keys = linear_chain(T=4, d=2)
    graph.add(gtsam.BetweenFactorVector(keys[3], X(99), np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, 1.0)))
    with pytest.raises(ValueError, match="x99.*initial does not give"):
        nbp(graph, initial, n_particles=10)


def test_unsupported_initial_value_type_rejected():
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorRot2(X(0), gtsam.Rot2(0.0), gtsam.noiseModel.Isotropic.Sigma(1, 1.0)))
    initial = gtsam.Values()
    initial.insert(X(0), gtsam.Rot2(0.0))
    with pytest.raises(ValueError, match="key x0 holds a Rot2, an unsupported value type"):
        nbp(graph, initial, n_particles=10)


@pytest.mark.parametrize("n", [1, 0, -3, 2.5, True])
def test_particle_count_below_two_rejected(n):
    graph, initial, _ = linear_chain(T=3)
    with pytest.raises(ValueError, match="n_particles"):
        nbp(graph, initial, n_particles=n)


def test_non_finite_evidence_rejected():
    graph, initial, keys = linear_chain(T=3)
    with pytest.raises(ValueError, match=r"evidence\[x1\].*NaN"):
        nbp(graph, initial, n_particles=10, evidence={keys[1]: np.array([np.nan, 0.0])})
    bad = gtsam.NonlinearFactorGraph(graph)
    bad.add(gtsam.PriorFactorVector(keys[2], np.array([np.inf, 0.0]), gtsam.noiseModel.Isotropic.Sigma(2, 1.0)))
    with pytest.raises(ValueError, match="non-finite error"):
        nbp(bad, initial, n_particles=10)


def test_other_bad_arguments_rejected():
    graph, initial, keys = linear_chain(T=3)
    with pytest.raises(ValueError, match="schedule"):
        nbp(graph, initial, schedule="bogus")
    with pytest.raises(ValueError, match="graph must be"):
        nbp([1, 2], initial)
    with pytest.raises(ValueError, match="initial must be"):
        nbp(graph, {keys[0]: np.zeros(2)})
    with pytest.raises(ValueError, match="ordering"):
        nbp(graph, initial, ordering=[keys[0], keys[1], X(42)])
    with pytest.raises(ValueError, match="damping"):
        nbp(graph, initial, options=NBPOptions(damping=1.0))
    with pytest.raises(ValueError, match="iterations"):
        nbp(graph, initial, iterations=0)
    with pytest.raises(ValueError, match="options must be an NBPOptions"):
        nbp(graph, initial, options={"damping": 0.5})
    with pytest.raises(ValueError, match="no factor of the graph involves"):
        nbp(graph, initial, evidence={X(77): np.zeros(2)})


def test_dbn_with_gp_dynamics_and_balance_prior():
    """Imitation-style DBN (loopy): actions a_t (smoothness, observed kinematics), states s_t with
    ``s_{t+1} ~ GP(s_t, a_t)`` and a balance prior on s_t[0]; NBP runs and the prior acts on s."""
    from gtsam.symbol_shorthand import S

    from gpfactors.factors import BalancePrior, GPDynamicsFactor
    from gpfactors.models.gp.regression import ExactGPPredictor
    from gpfactors.models.gp.kernels import NumpyRBF

    rng = np.random.default_rng(0)
    Z = rng.uniform(-2, 2, size=(80, 3))  # [s (2), a (1)]
    Y = np.stack([0.3 * np.sin(Z[:, 0]) + 0.5 * Z[:, 2], 0.2 * Z[:, 1] - 0.1 * Z[:, 0]], 1)
    gp = ExactGPPredictor.from_data(NumpyRBF(np.full(3, 1.0), variance=0.5), Z, Y, noise_var=1e-2,
                                    output_scales=np.ones(2))
    T = 5

    def graph_for(balance: bool):
        graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.add(gtsam.PriorFactorVector(S(0), np.array([0.8, 0.0]), gtsam.noiseModel.Isotropic.Sigma(2, 0.1)))
        for t in range(T):
            initial.insert(A(t), np.zeros(1))
            initial.insert(S(t), np.zeros(2))
            graph.add(LinearGaussianFactor(A(t), np.eye(1), np.array([0.25]), measured=np.array([0.8])))
            if t + 1 < T:
                graph.add(SmoothnessFactor(A(t), A(t + 1), np.array([0.3])))
                graph.add(GPDynamicsFactor(gp, S(t + 1), [S(t), A(t)], input_dims=[2, 1], base=S(t)))
            if balance and t > 0:
                graph.add(BalancePrior(S(t), 2, [0], 0.2))
        return graph, initial

    free = nbp(*graph_for(False), n_particles=200, iterations=3, seed=0)
    held = nbp(*graph_for(True), n_particles=200, iterations=3, seed=0)
    assert not held.diagnostics.tree and held.iterations == 3 and len(held.changes) == 3
    for b in (free, held):
        for t in range(T):
            assert np.all(np.isfinite(b[S(t)].mean())) and np.all(np.isfinite(b[A(t)].covariance()))
    # the balance prior pulls the balanced component of the later states towards 0
    for t in range(2, T):
        assert abs(held[S(t)].mean()[0]) < 0.5 * abs(free[S(t)].mean()[0]), t
    # (known limitation: with a few hundred particles the three-key GP factor's Monte-Carlo
    # messages to the actions are weight-degenerate, so the action beliefs move far less than
    # the MAP actions do; not asserted here)


# ---- robustness: bounded Gauss-Newton steps, fallback draws, ESS diagnostics ----------------
def test_bounded_gauss_newton_step_respects_the_metric_and_still_converges():
    from gpfactors.inference.belief_propagation.factor_view import FactorView
    from gpfactors.inference.belief_propagation.gauss_newton import laplace

    c = np.array([8.0, -6.0])
    view = FactorView(NearlyLinearPull(X(0), c, sigma=0.5), 0, {X(0): 2}, {}, {X(0): np.zeros(2)})
    assert not view.linear_in(X(0))
    start = np.random.default_rng(0).normal(size=(50, 2)) * 0.1
    metric = np.diag([4.0, 1.0])  # sds 0.5 and 1
    free, *_ = laplace([view], X(0), {}, start, max_iter=1)
    assert np.abs(free - c).max() < 0.5  # one unbounded step lands near the minimum ...
    one, *_ = laplace([view], X(0), {}, start, max_iter=1, max_step=1.0, step_metric=metric)
    dx = one - start
    length = np.sqrt(np.einsum("si,ij,sj->s", dx, metric, dx))
    assert length.max() <= 1.0 + 1e-9 and length.min() > 0.999  # ... a bounded one moves 1 sd
    # along the Gauss-Newton direction
    cosine = np.einsum("si,si->s", dx, free - start) / np.linalg.norm(dx, axis=1) / np.linalg.norm(free - start, axis=1)
    assert cosine.min() > 0.99
    bounded, *_ = laplace([view], X(0), {}, start, max_iter=30, max_step=1.0, step_metric=metric)
    # the minimum, per coordinate (the residual is separable): Newton to machine precision
    sigma, a = 0.5, 0.05
    x_min = c.copy()
    for _ in range(50):
        x_min -= ((x_min - c) / sigma + a * np.sin(x_min)) / (1.0 / sigma + a * np.cos(x_min))
    sd = 1.0 / np.abs(1.0 / sigma + a * np.cos(x_min))
    # Gauss-Newton stops once a particle's next step is below 0.1 of its sd
    assert np.all(np.abs(bounded - x_min) < 0.1 * sd)
    with pytest.raises(ValueError, match="max_step"):
        nbp(*linear_chain(T=3)[:2], n_particles=10, options=NBPOptions(max_step=0.0))


@pytest.mark.slow
def test_keys_awaiting_their_first_message_get_fallback_draws():
    """Actions without unary factors: the first forward sweep reaches a_t before any factor
    has spoken about it. The three-key transition still sends its forward messages (a_t drawn
    from its reference prior), and the loopy run settles on gtsam's means."""
    graph, initial, keys = linear_dbn(T=4)
    problem = NBPProblem(graph, initial, NBPOptions(n_particles=300, schedule="forward-backward",
                                                    message_mode="laplace"))
    assert not problem.tree
    state, _ = nbp_step(problem, nbp_init(problem), np.random.default_rng(0))
    assert state.fallbacks > 0
    forward = [(f, view.free[0]) for f, view in problem.views.items() if len(view.free) == 3]
    assert forward and all(state.messages[e] is not None for e in forward)
    # the fallback only starts the loop: the run settles on gtsam's means (loopy Gaussian BP
    # has exact means at its fixed point, not exact variances, so only means are compared)
    exact = exact_marginals(graph, initial, keys)
    beliefs = nbp(graph, initial, n_particles=1000, iterations=5, seed=0, schedule="forward-backward",
                  options=NBPOptions(tol=0.0, message_mode="laplace"))
    assert beliefs.diagnostics.fallbacks > 0
    for k, (mean, cov) in exact.items():
        z = np.abs(beliefs[k].mean() - mean) / np.sqrt(np.diag(cov))
        assert z.max() < MEAN_TOL, (gtsam.DefaultKeyFormatter(k), z)


def test_free_leaf_stays_uninformative_on_a_tree():
    """A key with no evidence and no other factor is not given the fallback prior: on a tree
    its factor's message stays empty and the answer stays exact."""
    graph, initial, keys = linear_chain(T=6, d=2)
    graph.add(gtsam.BetweenFactorVector(keys[-1], X(50), np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, 0.5)))
    initial.insert(X(50), np.zeros(2))
    exact = exact_marginals(graph, initial, keys)  # x50 itself has an improper marginal
    beliefs = nbp(graph, initial, n_particles=200, seed=0)
    assert beliefs.diagnostics.fallbacks == 0
    for k, (mean, cov) in exact.items():
        np.testing.assert_allclose(beliefs[k].mean(), mean, atol=1e-6)


def test_message_effective_sample_sizes_are_reported():
    n = 300
    graph, initial, _ = linear_chain(T=8, d=2)
    for mode in ("laplace", "auto"):
        problem = NBPProblem(graph, initial, NBPOptions(n_particles=n, message_mode=mode))
        state, _ = nbp_step(problem, nbp_init(problem), np.random.default_rng(1))
        d = nbp_beliefs(problem, state).diagnostics
        assert set(d.ess) == {e for e in problem.edges if state.messages[e] is not None}
        ess = np.array(list(d.ess.values()))
        assert np.all((ess >= 1.0) & (ess <= n + 1e-9)) and d.min_ess() == ess.min()
    # a two-key linear step fixes the target exactly per draw (equal weights, ESS = n); the
    # three-key transition's messages to the 1-D action are overdetermined per draw: the
    # weights vary with how well each (x_t, x_{t+1}) pair fits, so the ESS drops
    # with point draws; integrating x_{t+1} over its kernels (the default for linear
    # factors) removes that share of the weight noise
    graph, initial, keys = linear_dbn(T=4)
    mean_ess = {}
    for integrate in (False, "linear"):
        d = nbp(graph, initial, n_particles=n, iterations=1, seed=0, schedule="forward-backward",
                options=NBPOptions(message_mode="laplace", integrate_kernels=integrate)).diagnostics
        to_actions = [v for (f, k), v in d.ess.items()
                      if gtsam.Symbol(k).chr() == ord("a") and isinstance(graph.at(f), LinearTransition)]
        assert to_actions and d.min_ess() == min(d.ess.values()) >= 1.0
        mean_ess[integrate] = float(np.mean(to_actions))
    assert mean_ess[False] < 0.5 * n and mean_ess["linear"] > 1.5 * mean_ess[False]


def test_shared_kernel_kalman_update_matches_the_per_component_path():
    """Linear evidence on a shared-kernel mixture (one Kalman gain for all components)
    equals the per-component Laplace update of the same mixture stored unshared."""
    from gpfactors.inference.belief_propagation.evidence import apply_evidence
    from gpfactors.inference.belief_propagation.factor_view import FactorView

    rng = np.random.default_rng(4)
    C = np.array([[1.0, 0.5], [0.0, 1.0], [0.3, -0.2]])
    f = LinearGaussianFactor(X(0), C, np.array([0.2, 0.3, 0.5]), measured=np.array([0.4, -0.1, 0.2]))
    g = gtsam.PriorFactorVector(X(0), np.array([0.1, 0.3]), gtsam.noiseModel.Isotropic.Sigma(2, 0.8))
    views = [FactorView(h, i, {X(0): 2}, {}, {X(0): np.zeros(2)}) for i, h in enumerate([f, g])]
    means, cov = rng.normal(size=(200, 2)), np.array([[0.3, 0.1], [0.1, 0.2]])
    log_w = rng.normal(size=200)
    shared = GaussianMixture(means, cov, log_weights=log_w)
    unshared = GaussianMixture(means, np.broadcast_to(cov, (200, 2, 2)).copy(), log_weights=log_w)
    assert shared.shared and not unshared.shared
    a = apply_evidence(shared, views, X(0), np.random.default_rng(0))
    b = apply_evidence(unshared, views, X(0), np.random.default_rng(0))
    np.testing.assert_allclose(a.means, b.means, atol=1e-12)
    np.testing.assert_allclose(a.covariances, b.covariances, atol=1e-12)
    np.testing.assert_allclose(a.log_weights, b.log_weights, atol=1e-10)


def test_kernel_integrated_linear_messages_are_exact():
    """Laplace-mode messages through linear factors with the other key integrated over its
    kernels (``integrate_kernels="linear"``, the default) are exact per component: the
    Monte-Carlo chain matches gtsam.Marginals to round-off, and point draws
    (``integrate_kernels=False``) only to Monte-Carlo accuracy."""
    graph, initial, keys = linear_chain(T=20, d=2)
    exact = exact_marginals(graph, initial, keys)
    integrated = nbp(graph, initial, n_particles=300, seed=0, options=NBPOptions(message_mode="laplace"))
    points = nbp(graph, initial, n_particles=300, seed=0,
                 options=NBPOptions(message_mode="laplace", integrate_kernels=False))
    err_i = max(np.abs(integrated[k].mean() - m).max() for k, (m, _) in exact.items())
    err_p = max(np.abs(points[k].mean() - m).max() for k, (m, _) in exact.items())
    assert err_i < 1e-6 < 1e-3 < err_p
    for k, (mean, cov) in exact.items():
        np.testing.assert_allclose(integrated[k].covariance(), cov, rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError, match="integrate_kernels"):
        NBPOptions(integrate_kernels="always")


def test_gp_messages_weight_with_the_normalised_predictive():
    """x1 ~ N(m(x0), v(x0)) with v 30x larger on one side, x0 ~ N(0, 1). Linearization
    messages weight each draw with the factor's density (normaliser -0.5 log 2 pi v(x0)
    included), so they agree with the exact predictive marginal; with exp(-error) alone
    the draws with large v would be up-weighted by sqrt(v)."""
    from gpfactors.factors import GPDynamicsFactor

    pred = HeteroscedasticPredictor()
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorVector(X(0), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 1.0)))
    graph.add(GPDynamicsFactor(pred, X(1), [X(0)]))
    initial.insert(X(0), np.zeros(1))
    initial.insert(X(1), np.zeros(1))
    x0 = np.linspace(-7.0, 7.0, 4001)
    m, v = (a[:, 0] for a in pred.mean_var(x0[:, None]))
    w = np.exp(-0.5 * x0**2)
    w /= w.sum()
    mean_true = float(w @ m)
    var_true = float(w @ (v + m**2)) - mean_true**2
    for mode in ("laplace", "sample"):
        b = nbp(graph, initial, n_particles=1000, seed=0, options=NBPOptions(message_mode=mode))
        assert abs(b[X(1)].mean()[0] - mean_true) < 0.05 * np.sqrt(var_true), mode
        assert abs(b[X(1)].covariance()[0, 0] / var_true - 1.0) < 0.05, mode
