"""Kernel density estimation and resampling helpers for ``GaussianMixture``.

Bandwidths for kernel density estimates (``GaussianMixture.kde``):

- ``"silverman"``: ``H = h^2 C`` with ``h = (4 / (d + 2))^(1/(d+4)) n_eff^(-1/(d+4))``;
- ``"scott"``:     ``h = n_eff^(-1/(d+4))``;
- ``"loo"``:       ``h`` maximizing the leave-one-out log likelihood of the samples;

where C is the weighted sample covariance and ``n_eff = 1 / sum w_i^2``.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

BANDWIDTH_RULES = ("silverman", "scott", "loo")


def row_logsumexp(a: np.ndarray) -> np.ndarray:
    """``log sum_j exp(a_ij)`` per row of ``a: (N, M)``: ``(N,)`` (-inf for an all -inf row).

    Plain numpy (max-shifted), for the large dense arrays of NBP's belief corrections.
    """
    top = np.max(a, axis=1)
    safe = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(divide="ignore"):
        return safe + np.log(np.sum(np.exp(a - safe[:, None]), axis=1))


def systematic_indices(weights: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` indices drawn by systematic resampling from normalized ``weights: (N,)``.

    Each index i appears ``floor(n w_i)`` or ``ceil(n w_i)`` times (low-variance
    resampling); the returned order is shuffled.
    """
    cdf = np.cumsum(weights)
    cdf[-1] = 1.0
    u = (rng.random() + np.arange(n)) / n
    idx = np.minimum(np.searchsorted(cdf, u, side="right"), len(weights) - 1)
    return rng.permutation(idx)


def weighted_moments(x: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean ``(d,)`` and covariance ``(d, d)`` of ``x: (N, d)`` (weights normalized)."""
    if weights is None:
        weights = np.full(x.shape[0], 1.0 / x.shape[0])
    mean = weights @ x
    xc = x - mean
    cov = (xc * weights[:, None]).T @ xc
    return mean, 0.5 * (cov + cov.T)


def effective_sample_size(weights: np.ndarray) -> float:
    """``1 / sum w_i^2`` for normalized ``weights: (N,)``."""
    return float(1.0 / np.sum(weights**2))


def floor_covariance(cov: np.ndarray, min_variance: float) -> np.ndarray:
    """``cov: (d, d)`` with its eigenvalues floored at ``min_variance * (largest + 1)``."""
    vals, vecs = np.linalg.eigh(cov)
    scale = max(float(vals.max()), 0.0)
    floor = min_variance * (scale + 1.0)
    if vals.min() >= floor:
        return cov
    vals = np.maximum(vals, floor)
    return (vecs * vals) @ vecs.T


def bandwidth_factor(samples: np.ndarray, weights: np.ndarray | None = None, rule: str = "silverman",
                     cov: np.ndarray | None = None) -> float:
    """Relative kernel bandwidth h (kernel covariance ``h^2 C``) for ``samples: (N, d)``.

    ``rule``: ``"silverman"``, ``"scott"`` or ``"loo"`` (leave-one-out likelihood,
    maximized over ``log h`` by a coarse grid and golden-section refinement).
    """
    x = np.asarray(samples, dtype=np.float64)
    n, d = x.shape
    w = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, dtype=np.float64) / np.sum(weights)
    n_eff = max(effective_sample_size(w), 1.0)
    if rule == "silverman":
        return float((4.0 / (d + 2.0)) ** (1.0 / (d + 4.0)) * n_eff ** (-1.0 / (d + 4.0)))
    if rule == "scott":
        return float(n_eff ** (-1.0 / (d + 4.0)))
    if rule == "loo":
        if cov is None:
            cov = floor_covariance(weighted_moments(x, w)[1], 1e-12)
        return _loo_bandwidth(x, w, cov)
    raise ValueError(f"bandwidth rule must be one of {BANDWIDTH_RULES}, got {rule!r}")


def _loo_bandwidth(x: np.ndarray, w: np.ndarray, cov: np.ndarray) -> float:
    n, d = x.shape
    winv = np.linalg.inv(np.linalg.cholesky(cov))
    z = x @ winv.T
    sq = (z**2).sum(1)
    dist = np.maximum(sq[:, None] + sq[None, :] - 2.0 * z @ z.T, 0.0)  # (N, N) whitened
    np.fill_diagonal(dist, np.inf)
    with np.errstate(divide="ignore"):
        logw = np.log(w)

    def score(log_h: float) -> float:
        h2 = np.exp(2.0 * log_h)
        lk = -0.5 * dist / h2 - 0.5 * d * np.log(h2) + logw[None, :]
        loo = logsumexp(lk, axis=1) - np.log1p(-np.minimum(w, 1 - 1e-12))
        return float(w @ loo)

    grid = np.linspace(np.log(0.02), np.log(2.0), 25)
    vals = [score(g) for g in grid]
    i = int(np.argmax(vals))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    phi = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo + (1 - phi) * (hi - lo), lo + phi * (hi - lo)
    fa, fb = score(a), score(b)
    for _ in range(30):
        if fa > fb:
            hi, b, fb = b, a, fa
            a = lo + (1 - phi) * (hi - lo)
            fa = score(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + phi * (hi - lo)
            fb = score(b)
    return float(np.exp(0.5 * (lo + hi)))
