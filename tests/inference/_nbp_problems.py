"""Small factor graphs with known answers, shared by the NBP tests (not a test module)."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from gpfactors.factors.base import BatchedFactor


class SquaredMeasurement(BatchedFactor):
    """Unary ``z = x_0^2 + v``, ``v ~ N(0, sigma^2)`` on a 1-D key: bimodal in x for z > 0."""

    def __init__(self, key: int, z: float, sigma: float):
        super().__init__([key], [1], 1)
        self.key, self.z, self.sigma = key, float(z), float(sigma)

    def residual(self, batch, jacobians=False):
        x = batch[self.key]
        r = (x**2 - self.z) / self.sigma
        if not jacobians:
            return r, None
        return r, [(2.0 * x / self.sigma)[:, :, None]]


class RangeMeasurement(BatchedFactor):
    """Unary ``z = ||p - beacon|| + v`` on a 2-D position key."""

    def __init__(self, key: int, beacon, z: float, sigma: float):
        super().__init__([key], [2], 1)
        self.key, self.beacon, self.z, self.sigma = key, np.asarray(beacon, float), float(z), float(sigma)

    def residual(self, batch, jacobians=False):
        diff = batch[self.key] - self.beacon
        dist = np.sqrt((diff**2).sum(1, keepdims=True))
        r = (dist - self.z) / self.sigma
        if not jacobians:
            return r, None
        return r, [(diff / np.maximum(dist, 1e-12) / self.sigma)[:, None, :]]


class NearlyLinearPull(BatchedFactor):
    """Unary ``r = (x - c) / sigma + a sin(x)`` on a d-D key: one minimum near ``c``, so a
    Gauss-Newton step from far away is about ``c - x`` long (nonlinear through the sine)."""

    def __init__(self, key: int, c, sigma: float, a: float = 0.05):
        self.c = np.asarray(c, dtype=np.float64)
        super().__init__([key], [self.c.shape[0]], self.c.shape[0])
        self.key, self.sigma, self.a = key, float(sigma), float(a)

    def residual(self, batch, jacobians=False):
        x = batch[self.key]
        r = (x - self.c) / self.sigma + self.a * np.sin(x)
        if not jacobians:
            return r, None
        S, d = x.shape
        J = np.zeros((S, d, d))
        J[:, np.arange(d), np.arange(d)] = 1.0 / self.sigma + self.a * np.cos(x)
        return r, [J]


class LinearTransition(BatchedFactor):
    """Three-key linear DBN step ``r = (s_next - s - B a) / sigma``: a state ``s`` (d), an
    action ``a`` (k) and the next state; ``B: (d, k)``."""

    def __init__(self, s: int, a: int, s_next: int, B, sigma: float):
        self.B = np.asarray(B, dtype=np.float64)
        d, k = self.B.shape
        super().__init__([s_next, s, a], [d, d, k], d)
        self.s, self.a, self.s_next, self.sigma = s, a, s_next, float(sigma)

    def residual(self, batch, jacobians=False):
        r = (batch[self.s_next] - batch[self.s] - batch[self.a] @ self.B.T) / self.sigma
        if not jacobians:
            return r, None
        S, d = r.shape
        eye = np.broadcast_to(np.eye(d) / self.sigma, (S, d, d))
        return r, [eye, -eye, np.broadcast_to(-self.B / self.sigma, (S, *self.B.shape))]


class HeteroscedasticPredictor:
    """A 1-D -> 1-D GPPredictor with closed forms: ``mean = 0.8 sin(z)``, ``var = 0.02 +
    0.6 sigmoid(3 z)`` (variance 30x larger on the right): the GP normaliser matters."""

    input_dim = 1
    output_dim = 1

    def mean_var(self, Z):
        Z = np.asarray(Z, dtype=np.float64)
        return 0.8 * np.sin(Z), 0.02 + 0.6 / (1.0 + np.exp(-3.0 * Z))

    def mean_var_jacobian(self, Z):
        Z = np.asarray(Z, dtype=np.float64)
        sig = 1.0 / (1.0 + np.exp(-3.0 * Z))
        return (0.8 * np.sin(Z), 0.02 + 0.6 * sig, (0.8 * np.cos(Z))[:, :, None],
                (1.8 * sig * (1.0 - sig))[:, :, None])


def linear_dbn(T: int = 4, seed: int = 2):
    """Loopy linear-Gaussian DBN: 2-D states ``x_t`` (prior on x0, noisy position priors on
    the others), 1-D actions ``a_t`` with NO unary factor, ``x_{t+1} = x_t + B a_t + noise``
    (``LinearTransition``) and action smoothness ``a_{t+1} - a_t ~ N(0, 0.5^2)``.

    In time-major order the first forward sweep reaches each action before any factor
    has sent it a message. Returns graph, initial and the keys.
    """
    from gtsam.symbol_shorthand import A as Act

    rng = np.random.default_rng(seed)
    B = np.array([[1.0], [0.5]])
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorVector(X(0), np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, 0.3)))
    x, a = np.zeros(2), 0.4
    for t in range(T):
        initial.insert(X(t), np.zeros(2))
        if t > 0:
            graph.add(gtsam.PriorFactorVector(X(t), x + rng.normal(size=2) * 0.3, gtsam.noiseModel.Isotropic.Sigma(2, 0.3)))
        if t + 1 < T:
            initial.insert(Act(t), np.zeros(1))
            graph.add(LinearTransition(X(t), Act(t), X(t + 1), B, 0.2))
            if t + 2 < T:
                graph.add(gtsam.BetweenFactorVector(Act(t), Act(t + 1), np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 0.5)))
            x = x + B[:, 0] * a + rng.normal(size=2) * 0.2
            a = a + rng.normal() * 0.5
    keys = [X(t) for t in range(T)] + [Act(t) for t in range(T - 1)]
    return graph, initial, keys


def linear_chain(T: int = 20, d: int = 2, seed: int = 1):
    """Prior on x0, correlated BetweenFactorVector steps, noisy position priors every 3rd step."""
    rng = np.random.default_rng(seed)
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorVector(X(0), np.zeros(d), gtsam.noiseModel.Isotropic.Sigma(d, 1.0)))
    Q = np.array([[0.3, 0.1], [0.1, 0.2]])
    for t in range(T - 1):
        graph.add(gtsam.BetweenFactorVector(X(t), X(t + 1), np.array([1.0, 0.5]), gtsam.noiseModel.Gaussian.Covariance(Q)))
    for t in range(T):
        if t % 3 == 0:
            z = np.array([t, 0.5 * t]) + rng.normal(size=d) * 0.5
            graph.add(gtsam.PriorFactorVector(X(t), z, gtsam.noiseModel.Diagonal.Sigmas(np.array([0.7, 1.2]))))
        initial.insert(X(t), np.zeros(d))
    return graph, initial, [X(t) for t in range(T)]


def loopy_cycle(K: int = 4, d: int = 2, seed: int = 3):
    """A K-cycle of BetweenFactorVector with a prior on every node, data drawn from the model."""
    rng = np.random.default_rng(seed)
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    truth = rng.normal(size=(K, d)) * 2.0
    Q = np.array([[0.5, 0.15], [0.15, 0.4]])
    for i in range(K):
        graph.add(gtsam.PriorFactorVector(X(i), truth[i] + rng.normal(size=d) * 0.5, gtsam.noiseModel.Isotropic.Sigma(d, 0.5)))
        initial.insert(X(i), np.zeros(d))
    L = np.linalg.cholesky(Q)
    for i in range(K):
        j = (i + 1) % K
        graph.add(gtsam.BetweenFactorVector(X(i), X(j), truth[j] - truth[i] + L @ rng.normal(size=d),
                                            gtsam.noiseModel.Gaussian.Covariance(Q)))
    return graph, initial, [X(i) for i in range(K)]


def exact_marginals(graph, initial, keys):
    """Means and covariances per key from gtsam (exact for linear-Gaussian graphs)."""
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    marginals = gtsam.Marginals(graph, result)
    return {k: (result.atVector(k), marginals.marginalCovariance(k)) for k in keys}


def bimodal_pair():
    """x (1-D): prior N(0, 2^2) and x^2 = 1 +- 0.3; y - x = 0.5 +- 0.5; prior y ~ N(0.8, 1.5^2).

    Returns graph, initial, keys and the brute-force grid marginals ``{key: (grid, density)}``.
    """
    x, y = X(0), X(1)
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorVector(x, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 2.0)))
    graph.add(SquaredMeasurement(x, 1.0, 0.3))
    graph.add(gtsam.BetweenFactorVector(x, y, np.array([0.5]), gtsam.noiseModel.Isotropic.Sigma(1, 0.5)))
    graph.add(gtsam.PriorFactorVector(y, np.array([0.8]), gtsam.noiseModel.Isotropic.Sigma(1, 1.5)))
    initial.insert(x, np.array([0.3]))
    initial.insert(y, np.array([0.3]))
    grid = np.linspace(-4.0, 5.0, 901)
    gx, gy = np.meshgrid(grid, grid, indexing="ij")
    logp = (-0.5 * (gx / 2.0) ** 2 - 0.5 * ((gx**2 - 1.0) / 0.3) ** 2
            - 0.5 * ((gy - gx - 0.5) / 0.5) ** 2 - 0.5 * ((gy - 0.8) / 1.5) ** 2)
    p = np.exp(logp - logp.max())
    px, py = p.sum(1), p.sum(0)
    return graph, initial, [x, y], {x: (grid, px / px.sum()), y: (grid, py / py.sum())}


def grid_kl(truth: np.ndarray, logq: np.ndarray) -> float:
    """KL(truth || q) in nats on a grid; ``truth`` normalized weights, ``logq`` log density."""
    q = np.exp(logq - logq.max())
    q /= q.sum()
    mask = truth > 0
    return float(np.sum(truth[mask] * (np.log(truth[mask]) - np.log(np.maximum(q[mask], 1e-300)))))
