"""Bayes-tree NBP (``schedule="bayes_tree"``): exact on Gaussian graphs, particles on the rest."""

import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from gpfactors.inference import NBPOptions, NBPProblem, nbp
from gpfactors.inference.belief_propagation.bayes_tree import BayesTreeProblem

sys.path.insert(0, str(Path(__file__).parent))
from _nbp_problems import SquaredMeasurement, exact_marginals, grid_kl, loopy_cycle  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from nbp_loopy import point_grid  # noqa: E402  (the benchmark's n x n grid of 2-D points)

EXACT = 1e-8


def assert_exact(beliefs, exact, tol=EXACT):
    for k, (mean, cov) in exact.items():
        np.testing.assert_allclose(beliefs[k].mean(), mean, atol=tol, err_msg=gtsam.DefaultKeyFormatter(k))
        np.testing.assert_allclose(beliefs[k].covariance(), cov, atol=tol, err_msg=gtsam.DefaultKeyFormatter(k))


def test_grid_3x3_matches_marginals_exactly():
    graph, initial, keys = point_grid(3)
    beliefs = nbp(graph, initial, n_particles=50, schedule="bayes_tree")
    d = beliefs.diagnostics
    assert d.schedule == "bayes_tree" and not d.tree and d.converged and d.iterations == 1
    assert d.cliques and all(c.kind == "gaussian" for c in d.cliques)
    assert sorted(k for c in d.cliques for k in c.frontals) == sorted(keys)
    assert_exact(beliefs, exact_marginals(graph, initial, keys))


def test_four_cycle_matches_marginals_exactly():
    graph, initial, keys = loopy_cycle(K=4)
    beliefs = nbp(graph, initial, schedule="bayes_tree")
    assert_exact(beliefs, exact_marginals(graph, initial, keys))


def test_given_elimination_ordering_is_used_and_stays_exact():
    graph, initial, keys = point_grid(3)
    order = keys[::-1]  # X(8) first: the root clique holds X(0)
    problem = BayesTreeProblem(graph, initial, NBPOptions(schedule="bayes_tree"), ordering=order)
    root = problem.cliques[-1]
    assert root.parent is None and keys[0] in root.frontals
    assert_exact(problem.run(0), exact_marginals(graph, initial, keys))
    with pytest.raises(ValueError, match="ordering must list every"):
        nbp(graph, initial, schedule="bayes_tree", ordering=keys[1:])


def test_disconnected_part_gets_its_own_root():
    graph, initial, keys = point_grid(3)
    graph.add(gtsam.PriorFactorVector(L(0), np.array([5.0, 1.0]), gtsam.noiseModel.Isotropic.Sigma(2, 0.5)))
    graph.add(gtsam.BetweenFactorVector(L(0), L(1), np.array([1.0, 0.0]), gtsam.noiseModel.Isotropic.Sigma(2, 0.3)))
    for k in (L(0), L(1)):
        initial.insert(k, np.zeros(2))
    problem = BayesTreeProblem(graph, initial, NBPOptions(schedule="bayes_tree"))
    assert sum(c.parent is None for c in problem.cliques) == 2
    beliefs = problem.run(0)
    assert_exact(beliefs, exact_marginals(graph, initial, keys + [L(0), L(1)]))


def test_key_without_factor_gets_no_belief_and_an_improper_key_is_named():
    graph, initial, keys = point_grid(3)
    initial.insert(L(7), np.zeros(2))  # in initial, in no factor
    beliefs = nbp(graph, initial, schedule="bayes_tree")
    assert L(7) not in beliefs and len(beliefs) == len(keys)
    with pytest.raises(KeyError, match="not a variable of the graph"):
        beliefs[L(7)]
    # a key only tied by a relative factor: nothing fixes where it is
    graph2, initial2, _ = point_grid(2)
    graph2.add(gtsam.BetweenFactorVector(L(1), L(2), np.ones(2), gtsam.noiseModel.Isotropic.Sigma(2, 0.3)))
    initial2.insert(L(1), np.zeros(2))
    initial2.insert(L(2), np.zeros(2))
    with pytest.raises(ValueError, match="improper") as err:
        nbp(graph2, initial2, schedule="bayes_tree")
    assert "l1" in str(err.value) or "l2" in str(err.value)
    # "auto" leaves such a graph to the loopy schedule (its weak reference prior holds l1, l2)
    graph2.add(gtsam.BetweenFactorVector(L(1), L(2), np.ones(2), gtsam.noiseModel.Isotropic.Sigma(2, 0.4)))
    assert nbp(graph2, initial2, n_particles=50, iterations=2).diagnostics.schedule == "forward-backward"


def test_evidence_is_clamped_like_a_conditioned_gaussian():
    graph, initial, keys = point_grid(3)
    observed = keys[4]
    value = np.array([1.3, 0.8])
    beliefs = nbp(graph, initial, schedule="bayes_tree", evidence={observed: value})
    assert observed not in beliefs
    pinned = gtsam.NonlinearFactorGraph(graph)  # the same graph with the key pinned by a tight prior
    pinned.add(gtsam.PriorFactorVector(observed, value, gtsam.noiseModel.Isotropic.Sigma(2, 1e-7)))
    exact = exact_marginals(pinned, initial, [k for k in keys if k != observed])
    assert_exact(beliefs, exact, tol=1e-6)


def test_auto_runs_bayes_tree_on_loopy_graphs_and_says_so():
    graph, initial, keys = point_grid(3)
    beliefs = nbp(graph, initial, n_particles=50)
    assert beliefs.diagnostics.schedule == "bayes_tree"
    assert_exact(beliefs, exact_marginals(graph, initial, keys))
    chain = gtsam.NonlinearFactorGraph()
    chain.add(gtsam.PriorFactorVector(X(0), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 1.0)))
    chain.add(gtsam.BetweenFactorVector(X(0), X(1), np.ones(1), gtsam.noiseModel.Isotropic.Sigma(1, 1.0)))
    vals = gtsam.Values()
    vals.insert(X(0), np.zeros(1))
    vals.insert(X(1), np.zeros(1))
    assert nbp(chain, vals, n_particles=50).diagnostics.schedule == "forward-backward"


def test_bayes_tree_is_not_a_step_schedule_and_options_are_checked():
    graph, initial, _ = point_grid(2)
    with pytest.raises(ValueError, match="bayes_tree"):
        NBPProblem(graph, initial, NBPOptions(schedule="bayes_tree"))
    with pytest.raises(ValueError, match="clique_mode"):
        NBPOptions(clique_mode="exact")
    with pytest.raises(ValueError, match="clique_dim_limit"):
        NBPOptions(clique_dim_limit=0)


def test_unsupported_key_type_is_named():
    graph, initial, _ = point_grid(2)
    graph.add(gtsam.PriorFactorCal3_S2(L(3), gtsam.Cal3_S2(), gtsam.noiseModel.Isotropic.Sigma(5, 1.0)))
    initial.insert(L(3), gtsam.Cal3_S2())
    with pytest.raises(ValueError, match="l3") as err:
        nbp(graph, initial, schedule="bayes_tree")
    assert "Cal3_S2" in str(err.value) or "vector" in str(err.value)


# ---- a clique that is not Gaussian -------------------------------------------------------------
def bimodal_triangle():
    """Three 1-D keys in a loop; ``x0^2 = 1 +- 0.3`` makes x0 bimodal. Returns the graph,
    initial values, keys and the grid marginals ``(grid, [p0, p1, p2])``."""
    noise = lambda s: gtsam.noiseModel.Isotropic.Sigma(1, s)  # noqa: E731
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorVector(X(0), np.zeros(1), noise(2.0)))
    graph.add(SquaredMeasurement(X(0), 1.0, 0.3))
    graph.add(gtsam.BetweenFactorVector(X(0), X(1), np.array([0.5]), noise(0.5)))
    graph.add(gtsam.BetweenFactorVector(X(1), X(2), np.array([0.3]), noise(0.5)))
    graph.add(gtsam.BetweenFactorVector(X(2), X(0), np.array([-0.8]), noise(0.5)))
    graph.add(gtsam.PriorFactorVector(X(2), np.array([0.5]), noise(1.5)))
    for i in range(3):
        initial.insert(X(i), np.array([0.3]))
    grid = np.linspace(-4.0, 5.0, 121)
    a, b, c = np.meshgrid(grid, grid, grid, indexing="ij")
    logp = (-0.5 * (a / 2.0) ** 2 - 0.5 * ((a**2 - 1.0) / 0.3) ** 2 - 0.5 * ((b - a - 0.5) / 0.5) ** 2
            - 0.5 * ((c - b - 0.3) / 0.5) ** 2 - 0.5 * ((a - c + 0.8) / 0.5) ** 2 - 0.5 * ((c - 0.5) / 1.5) ** 2)
    p = np.exp(logp - logp.max())
    p /= p.sum()
    return graph, initial, [X(0), X(1), X(2)], (grid, [p.sum((1, 2)), p.sum((0, 2)), p.sum((0, 1))])


def test_bimodal_clique_matches_grid_posterior():
    graph, initial, keys, (grid, margs) = bimodal_triangle()
    beliefs = nbp(graph, initial, n_particles=400, seed=0, schedule="bayes_tree")
    (clique,) = beliefs.diagnostics.cliques
    assert clique.kind == "particles" and clique.ess_up > 100
    for k, p in zip(keys, margs):
        assert grid_kl(p, beliefs[k].logpdf(grid[:, None])) < 0.05, gtsam.DefaultKeyFormatter(k)
    # the mass of x0's left mode (x0 < 0.25, 0.56 under the grid posterior)
    draws = beliefs[X(0)].sample(20000, np.random.default_rng(1))[:, 0]
    assert abs(np.mean(draws < 0.25) - margs[0][grid < 0.25].sum()) < 0.05


def test_particle_clique_with_gaussian_children_and_separators():
    """A 4-cycle with a pendant key, bimodal on x1, eliminated x1 first: particle cliques
    send messages over two-key separators; beliefs against a 5-D grid posterior."""
    noise = lambda s: gtsam.noiseModel.Isotropic.Sigma(1, s)  # noqa: E731
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorVector(X(0), np.array([0.2]), noise(1.0)))
    graph.add(SquaredMeasurement(X(1), 1.0, 0.3))
    edges = [(0, 1, 0.1, 0.7), (1, 2, 0.4, 0.5), (2, 3, -0.2, 0.5), (3, 0, -0.1, 0.6), (3, 4, 0.5, 0.4)]
    for a, b, z, s in edges:
        graph.add(gtsam.BetweenFactorVector(X(a), X(b), np.array([z]), noise(s)))
    graph.add(gtsam.PriorFactorVector(X(4), np.array([0.6]), noise(2.0)))
    for i in range(5):
        initial.insert(X(i), np.array([0.3]))
    grid = np.linspace(-4.0, 4.0, 27)
    G = np.meshgrid(*([grid] * 5), indexing="ij")
    logp = -0.5 * (G[0] - 0.2) ** 2 - 0.5 * ((G[1] ** 2 - 1.0) / 0.3) ** 2 - 0.5 * ((G[4] - 0.6) / 2.0) ** 2
    for a, b, z, s in edges:
        logp = logp - 0.5 * ((G[b] - G[a] - z) / s) ** 2
    p = np.exp(logp - logp.max())
    p /= p.sum()
    for order in ([X(4), X(3), X(2), X(1), X(0)], [X(1), X(0), X(2), X(3), X(4)]):
        beliefs = nbp(graph, initial, n_particles=400, seed=0, schedule="bayes_tree", ordering=order)
        kinds = {c.kind for c in beliefs.diagnostics.cliques}
        assert "particles" in kinds
        for i in range(5):
            marg = p.sum(tuple(j for j in range(5) if j != i))
            mean = (grid * marg).sum()
            sd = np.sqrt((grid**2 * marg).sum() - mean**2)
            assert abs(beliefs[X(i)].mean()[0] - mean) < 0.25 * sd, (order[0], i)
            assert grid_kl(marg, beliefs[X(i)].logpdf(grid[:, None])) < 0.1, (order[0], i)


def test_same_seed_same_beliefs():
    graph, initial, keys, _ = bimodal_triangle()
    a = nbp(graph, initial, n_particles=200, seed=3, schedule="bayes_tree")
    b = nbp(graph, initial, n_particles=200, seed=3, schedule="bayes_tree")
    c = nbp(graph, initial, n_particles=200, seed=4, schedule="bayes_tree")
    for k in keys:
        np.testing.assert_array_equal(a[k].means, b[k].means)
        np.testing.assert_array_equal(a[k].covariance(), b[k].covariance())
    assert any(not np.array_equal(a[k].means, c[k].means) for k in keys)


# ---- Pose2 keys ---------------------------------------------------------------------------------
def pose2_triangle():
    """Three Pose2 keys in a loop (prior on the first, small noise), initial values off the MAP."""
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.1, 0.05]))
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(0.0, 0.0, 0.0), noise))
    graph.add(gtsam.BetweenFactorPose2(X(0), X(1), gtsam.Pose2(1.0, 0.0, np.pi / 2), noise))
    graph.add(gtsam.BetweenFactorPose2(X(1), X(2), gtsam.Pose2(1.0, 0.0, np.pi / 2), noise))
    graph.add(gtsam.BetweenFactorPose2(X(2), X(0), gtsam.Pose2(1.4, -1.4, -3 * np.pi / 4 + 0.05), noise))
    initial.insert(X(0), gtsam.Pose2(0.1, -0.1, 0.05))
    initial.insert(X(1), gtsam.Pose2(1.1, 0.1, 1.5))
    initial.insert(X(2), gtsam.Pose2(0.9, 1.1, 3.0))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    marginals = gtsam.Marginals(graph, result)
    keys = [X(0), X(1), X(2)]
    return graph, initial, keys, result, {k: marginals.marginalCovariance(k) for k in keys}


def test_pose2_triangle_laplace_matches_marginals_exactly():
    graph, initial, keys, result, covs = pose2_triangle()
    beliefs = nbp(graph, initial, schedule="bayes_tree", options=NBPOptions(clique_mode="laplace"))
    for k in keys:
        b = beliefs[k]
        assert isinstance(b.mean(), gtsam.Pose2)
        # LM stops within its tolerance of the MAP; the clique's Gauss-Newton mean is that close
        np.testing.assert_allclose(result.atPose2(k).localCoordinates(b.mean()), 0.0, atol=1e-6)
        np.testing.assert_allclose(b.covariance(), covs[k], atol=EXACT)
        draws = b.sample(5, np.random.default_rng(0))
        assert len(draws) == 5 and all(isinstance(p, gtsam.Pose2) for p in draws)


def test_pose2_triangle_particles_match_marginals():
    """``clique_mode="auto"``: the Pose2 factors are not linear, so the clique is sampled
    (9-D, on the manifold); with small noise the posterior is nearly Gaussian."""
    graph, initial, keys, result, covs = pose2_triangle()
    beliefs = nbp(graph, initial, n_particles=400, seed=0, schedule="bayes_tree")
    assert [c.kind for c in beliefs.diagnostics.cliques] == ["particles"]
    for k in keys:
        sd = np.sqrt(np.diag(covs[k]))
        z = np.abs(result.atPose2(k).localCoordinates(beliefs[k].mean())) / sd
        rel = np.abs(np.diag(beliefs[k].covariance()) / np.diag(covs[k]) - 1.0)
        assert z.max() < 0.15 and rel.max() < 0.2, (gtsam.DefaultKeyFormatter(k), z, rel)


def test_laplace_takes_no_evidence():
    graph, initial, keys = point_grid(2)
    with pytest.raises(ValueError, match="laplace"):
        nbp(graph, initial, schedule="bayes_tree", evidence={keys[1]: np.zeros(2)},
            options=NBPOptions(clique_mode="laplace"))


def test_particle_cliques_on_a_pose2_chain_match_marginals():
    """``clique_mode="auto"`` on a 12-pose chain with one loop closure (benchmarks/nbp_loopy.py's
    ``pose2_chain(12, 1)``, small noise): every clique is sampled, fits its Laplace
    approximation and sends its Gaussian message; after the relinearizing pass every mean is
    within 0.1 sd and every variance within 10% of ``gtsam.Marginals`` (seed 0, 200 particles)."""
    from nbp_loopy import errors, exact, pose2_chain

    graph, initial, keys = pose2_chain(12, 1)
    result, covs = exact(graph, initial, keys)
    beliefs = nbp(graph, initial, n_particles=200, seed=0, schedule="bayes_tree")
    cliques = beliefs.diagnostics.cliques
    assert {c.kind for c in cliques} == {"particles"} and all(c.laplace_fit for c in cliques)
    assert min(c.ess_up for c in cliques) > 0.2 * 4 * 200
    z, rel, _, _ = errors(beliefs, result, covs, pose=True)
    assert z < 0.1 and rel < 0.1, (z, rel)
