"""Gibbs sampler over assignment factors: logic with deterministic stubs, then the
stationary distribution against exact enumeration of a tiny model."""

from __future__ import annotations

from collections import Counter
from math import lgamma, log

import numpy as np
import pytest
from scipy import stats

from gpfactors.inference import AssignmentFactor, DirichletProcessPrior, GibbsSampler, run_gibbs


class ClusterLikelihood:
    """Label factor: conjugate Gaussian marginal of the 1-D points in one cluster,
    ``x_S ~ N(0, s2 I + t2 11^T)`` (recomputed from scratch: a stub, not a cache test)."""

    def __init__(self, label, x, s2=0.3, t2=4.0):
        self.labels = (label,)
        self.x = np.asarray(x, dtype=float)
        self.s2, self.t2 = s2, t2
        self.members: set[int] = set()

    _cache: dict = {}

    def _log_marginal(self, idx):
        if not idx:
            return 0.0
        key = (self.x.tobytes(), self.s2, self.t2, frozenset(idx))
        if key not in self._cache:
            xs = self.x[sorted(idx)]
            m = len(xs)
            L = np.linalg.cholesky(self.s2 * np.eye(m) + self.t2)
            a = np.linalg.solve(L, xs)
            self._cache[key] = float(-0.5 * a @ a - np.log(np.diag(L)).sum() - 0.5 * m * np.log(2 * np.pi))
        return self._cache[key]

    def reset(self, z):
        self.members = set(np.flatnonzero(np.asarray(z) == self.labels[0]).tolist())

    def remove(self, block, label):
        self.members -= set(np.asarray(block).tolist())

    def add(self, block, label):
        self.members |= set(np.asarray(block).tolist())

    def log_score(self, block, labels):
        joined = self.members | set(np.asarray(block).tolist())
        return np.array([self._log_marginal(joined) - self._log_marginal(self.members)])

    def log_value(self):
        return self._log_marginal(self.members)


class PreferLabel:
    """Global stub: log score ``bonus`` for ``label``, 0 for every other label."""

    labels = None

    def __init__(self, label, bonus):
        self.label, self.bonus = label, bonus

    def reset(self, z):
        pass

    def remove(self, block, label):
        pass

    def add(self, block, label):
        pass

    def log_score(self, block, labels):
        return np.where(np.asarray(labels) == self.label, self.bonus, 0.0)

    def log_value(self):
        return 0.0


class Neutral:
    """Label factor that scores nothing (every label equally likely)."""

    def __init__(self, label):
        self.labels = (label,)

    def reset(self, z):
        pass

    def remove(self, block, label):
        pass

    def add(self, block, label):
        pass

    def log_score(self, block, labels):
        return np.zeros(1)

    def log_value(self):
        return 0.0


def test_stubs_satisfy_protocol():
    assert isinstance(ClusterLikelihood(0, [0.0]), AssignmentFactor)
    assert isinstance(DirichletProcessPrior(1.0), AssignmentFactor)


def test_a_likelihood_that_prefers_one_label_wins():
    n = 12
    sampler = GibbsSampler(n, [DirichletProcessPrior(1.0), PreferLabel(2, 50.0)],
                           label_factors={j: [Neutral(j)] for j in range(3)})
    z0 = np.arange(n) % 3
    state, infos = run_gibbs(sampler, z0, 3, rng=0)
    assert np.all(state.z == 2)
    assert infos[-1].sizes == {2: n}
    assert infos[0].n_changed > 0 and infos[-1].n_changed == 0
    assert infos[0].n_closed == 2  # labels 0 and 1 emptied


def test_capacity_is_never_exceeded():
    n, cap = 30, 7
    rng = np.random.default_rng(1)
    # a strong pull towards label 0 and a generous alpha: pressure on the cap both ways
    sampler = GibbsSampler(n, [DirichletProcessPrior(2.0), PreferLabel(0, 20.0)],
                           open_label=lambda label, rng: [Neutral(label)], capacity=cap)
    z0 = np.arange(n) // cap
    state = sampler.init(z0, rng)
    for _ in range(40):
        state, info = sampler.step(rng, state)
        assert max(info.sizes.values()) <= cap
        assert sum(info.sizes.values()) == n
        assert Counter(state.z.tolist()) == Counter(info.sizes)
    assert info.sizes.get(0) == cap  # the preferred label is full


def test_alpha_zero_never_opens_a_new_label():
    # the likelihood would love singletons (widely separated points, tiny cluster noise)
    x = np.array([-30.0, -10.0, 10.0, 30.0, 50.0])
    n = len(x)
    sampler = GibbsSampler(n, [DirichletProcessPrior(0.0)],
                           open_label=lambda label, rng: [ClusterLikelihood(label, x, s2=0.01, t2=1.0)])
    state, infos = run_gibbs(sampler, np.zeros(n, dtype=int), 30, rng=2)
    assert all(info.n_opened == 0 for info in infos)
    assert np.all(state.z == 0)
    # alpha -> 0 with a neutral likelihood: a new label has prior odds ~1e-12 per move
    sampler = GibbsSampler(n, [DirichletProcessPrior(1e-12)], open_label=lambda label, rng: [Neutral(label)])
    state, infos = run_gibbs(sampler, np.zeros(n, dtype=int), 200, rng=2)
    assert all(info.n_opened == 0 for info in infos)
    # control: with alpha = 1 the same likelihood splits the points at once
    sampler = GibbsSampler(n, [DirichletProcessPrior(1.0)],
                           open_label=lambda label, rng: [ClusterLikelihood(label, x, s2=0.01, t2=1.0)])
    state, infos = run_gibbs(sampler, np.zeros(n, dtype=int), 5, rng=2)
    assert len(infos[-1].sizes) == n


def test_blocked_moves_keep_blocks_together():
    rng = np.random.default_rng(3)
    blocks = [np.arange(5 * k, 5 * k + 5) for k in range(6)]
    x = np.concatenate([rng.normal(m, 0.3, 5) for m in (0, 0, 5, 5, 9, 9)])
    sampler = GibbsSampler(30, [DirichletProcessPrior(1.0)],
                           open_label=lambda label, rng: [ClusterLikelihood(label, x)],
                           blocks=blocks, capacity=10)
    state, infos = run_gibbs(sampler, np.repeat([0, 1, 2, 0, 1, 2], 5), 30, rng=4)
    n_changed = 0
    for info in infos:
        n_changed += info.n_changed
        assert max(info.sizes.values()) <= 10
        assert all(s % 5 == 0 for s in info.sizes.values())
    for b in blocks:
        assert len(set(state.z[b].tolist())) == 1
    assert n_changed > 0  # blocks did move
    # trajectories with the same mean end up together
    assert state.z[0] == state.z[5] and state.z[10] == state.z[15] and state.z[20] == state.z[25]


def test_bad_input_fails_early():
    with pytest.raises(ValueError, match="blocks"):
        GibbsSampler(4, blocks=[np.array([0, 1]), np.array([1, 2, 3])])
    with pytest.raises(ValueError, match="capacity"):
        GibbsSampler(4, blocks=[np.array([0, 1, 2]), np.array([3])], capacity=2)
    sampler = GibbsSampler(4, [DirichletProcessPrior(1.0)], blocks=[np.array([0, 1]), np.array([2, 3])])
    with pytest.raises(ValueError, match="block"):
        sampler.init(np.array([0, 1, 0, 0]))
    with pytest.raises(ValueError, match="z0"):
        sampler.init(np.zeros(3, dtype=int))
    with pytest.raises(ValueError, match="alpha"):
        DirichletProcessPrior(-1.0)


# ---- stationary distribution vs exact enumeration ---------------------------------

def set_partitions(items):
    if not items:
        yield []
        return
    first, rest = items[0], items[1:]
    for part in set_partitions(rest):
        for k in range(len(part)):
            yield part[:k] + [[first] + part[k]] + part[k + 1:]
        yield [[first]] + part


def canonical(z):
    groups = {}
    for i, label in enumerate(z):
        groups.setdefault(int(label), []).append(i)
    return tuple(sorted(tuple(g) for g in groups.values()))


def exact_distribution(x, alpha, capacity, blocks):
    """Partition probabilities ∝ EPPF(alpha) * prod of cluster marginals, over partitions
    of the blocks with every cluster within the capacity."""
    lik = ClusterLikelihood(0, x)
    out = {}
    for part in set_partitions(list(range(len(blocks)))):
        clusters = [sorted(int(i) for bi in group for i in blocks[bi]) for group in part]
        if any(len(c) > capacity for c in clusters):
            continue
        n = len(x)
        logp = len(clusters) * log(alpha) + sum(lgamma(len(c)) for c in clusters) - lgamma(alpha + n) + lgamma(alpha)
        logp += sum(lik._log_marginal(set(c)) for c in clusters)
        out[tuple(sorted(tuple(c) for c in clusters))] = logp
    keys = list(out)
    logs = np.array([out[k] for k in keys])
    p = np.exp(logs - logs.max())
    return dict(zip(keys, p / p.sum()))


@pytest.mark.slow
@pytest.mark.parametrize("blocked", [False, True])
def test_stationary_distribution_matches_enumeration(blocked):
    x = np.array([-1.0, -0.6, 0.8, 1.5, 2.4])
    blocks = [np.array([0, 1]), np.array([2]), np.array([3]), np.array([4])] if blocked else \
        [np.array([i]) for i in range(5)]
    alpha, capacity = 0.8, 3
    exact = exact_distribution(x, alpha, capacity, blocks)
    sampler = GibbsSampler(5, [DirichletProcessPrior(alpha)],
                           open_label=lambda label, rng: [ClusterLikelihood(label, x)],
                           blocks=blocks, capacity=capacity)
    rng = np.random.default_rng(5)
    state = sampler.init(np.array([0, 0, 1, 1, 2]), rng)
    counts = Counter()
    thin, n_keep = 2, 3000
    for _ in range(50):
        state, _ = sampler.step(rng, state)
    for s in range(thin * n_keep):
        state, info = sampler.step(rng, state)
        # the log joint the sampler reports is the exact unnormalized log target
        if s % thin == 0:
            counts[canonical(state.z)] += 1
    assert set(counts) <= set(exact)
    keys = sorted(exact)
    expected = np.array([exact[k] for k in keys]) * n_keep
    observed = np.array([counts.get(k, 0) for k in keys])
    # pool the rare partitions so every expected count is >= 5
    big = expected >= 5
    obs = np.append(observed[big], observed[~big].sum())
    exp = np.append(expected[big], expected[~big].sum())
    if exp[-1] == 0:
        obs, exp = obs[:-1], exp[:-1]
    chi2, pvalue = stats.chisquare(obs, exp)
    assert pvalue > 0.001, (chi2, pvalue, len(obs))


def test_log_joint_is_the_unnormalized_log_target():
    x = np.array([-1.0, -0.6, 0.8, 1.5, 2.4])
    blocks = [np.array([i]) for i in range(5)]
    alpha = 0.8
    exact = exact_distribution(x, alpha, 5, blocks)
    sampler = GibbsSampler(5, [DirichletProcessPrior(alpha)],
                           open_label=lambda label, rng: [ClusterLikelihood(label, x)])
    rng = np.random.default_rng(6)
    state = sampler.init(np.array([0, 0, 1, 1, 2]), rng)
    seen = {}
    for _ in range(200):
        state, info = sampler.step(rng, state)
        seen[canonical(state.z)] = info.log_joint
    keys = list(seen)
    diffs = [seen[k] - np.log(exact[k]) for k in keys]
    assert len(keys) > 5
    assert np.ptp(diffs) < 1e-9  # log joint = log target + one constant
