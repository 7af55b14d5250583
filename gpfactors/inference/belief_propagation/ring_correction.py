"""Importance-corrected beliefs through the ring messages of gtsam range factors.

A range factor's message to a point is sampled (``FactorView.sample``: one ring point
per draw of the other key) and held as a kernel density estimate ``m^_g``, whose kernel
(sized to the whole ring's spread) widens the ring across its width, and whose draws
are spread over the whole ring, so only a few lie where the point's other information
is. ``NBPOptions(belief_correction=M)`` keeps the messages as they are and corrects the
beliefs (``ring_corrected``): a belief's draws ``x_i`` from the product of its messages
are weighted by

    w_i  ~  prod_g m_g(x_i) / m^_g(x_i),

over its sampled ring messages g, ``m_g(x) = (1/M) sum_s exp(-error_g(x, u_s))`` the ring
density averaged over M fresh draws ``u_s`` of the factor's other key from its message
to the factor (``FactorView.ring_log_message``). The kernel is the belief's own (the
product of the messages' kernels), scaled down by the weighted leave-one-out likelihood
of the draws (``loo_kernel_scale``), since the corrected draws are narrower than the
proposal where a ring message's kernel dominated it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from gpfactors.errors import NumericalError
from gpfactors.inference.kernel_density import row_logsumexp, systematic_indices
from gpfactors.inference.mixture import GaussianMixture

__all__ = ["KERNEL_SCALES", "loo_kernel_scale", "mixture_log_density", "ring_corrected"]

#: candidate factors s of the corrected belief's kernel ``s^2 K`` (K the belief's kernel)
KERNEL_SCALES = (1.0, 0.8, 0.64, 0.5, 0.4, 0.32, 0.25, 0.2)


def ring_corrected(belief: GaussianMixture, terms: Sequence, n_source: int, rng: np.random.Generator,
                   what: str = "belief") -> GaussianMixture:
    """``belief`` importance-corrected through ring messages: a mixture of ``N`` weighted
    components (N the belief's), one per draw of ``belief``.

    ``terms``: ``(view, target, message, source)`` per ring message, ``view`` the
    factor's ``FactorView``, ``message`` its ``GaussianMixture`` message to ``target``,
    ``source`` the ``GaussianMixture`` of the other key's message to the factor, of
    which ``n_source`` draws give the Monte-Carlo ring density. ``what`` names the
    belief in errors (all weights zero: NumericalError).
    """
    n = belief.n_components
    x = belief.sample(n, rng)
    log_w = np.zeros(n)
    for view, target, message, source in terms:
        draws = source.sample(n_source, rng, balanced=True)
        log_w += view.ring_log_message(target, x, draws) - mixture_log_density(message, x)
    finite = np.isfinite(log_w)
    if not np.any(finite):
        raise NumericalError(f"{what}: all ring-corrected weights are zero")
    log_w = np.where(finite, log_w, -np.inf)
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    kernel = belief.shared_kernel().shared_covariance
    s = loo_kernel_scale(x, w, kernel, rng)
    return GaussianMixture(x, (s * s) * kernel, log_weights=log_w)


def loo_kernel_scale(x: np.ndarray, weights: np.ndarray, kernel: np.ndarray, rng: np.random.Generator,
                     scales: Sequence[float] = KERNEL_SCALES, n_query: int = 500, cutoff: float = 5.0) -> float:
    """The factor s of ``scales`` for the kernel ``s^2 kernel`` of ``x: (N, d)``
    (``weights: (N,)``, normalized), by weighted leave-one-out log likelihood: the widest
    s whose likelihood is within one standard error (paired over the queries) of the
    best s's.

    The likelihood is summed over ``n_query`` draws picked by systematic resampling of
    the weights (all N where fewer), each against all other draws within ``cutoff``
    scaled kernel standard deviations (KD-tree pairs in the kernel's whitened
    coordinates; each farther pair adds below ``exp(-cutoff^2 / 2)`` of its weight); a
    query with no such pair counts at the floor ``1e-300``.
    """
    n, d = x.shape
    winv = np.linalg.inv(np.linalg.cholesky(kernel))
    z = x @ winv.T
    if n <= n_query:
        query = np.arange(n)
        qw = weights
    else:
        query = np.unique(systematic_indices(weights, n_query, rng))
        qw = np.full(len(query), 1.0 / len(query))  # resampled by weight: equal weights
    pairs = cKDTree(z[query]).sparse_distance_matrix(cKDTree(z), cutoff, output_type="ndarray")
    i, j, dist = pairs["i"], pairs["j"], pairs["v"]
    keep = query[i] != j
    i, j, d2 = i[keep], j[keep], dist[keep] ** 2
    loo = []
    for s in scales:
        near = d2 < (cutoff * s) ** 2  # the pairs within cutoff sd of the scaled kernel
        terms = weights[j[near]] * np.exp(-0.5 * d2[near] / (s * s))
        sums = np.bincount(i[near], weights=terms, minlength=len(query)) / np.maximum(1.0 - weights[query], 1e-12)
        loo.append(np.log(np.maximum(sums, 1e-300)) - d * np.log(s))
    loo = np.array(loo)  # (scales, queries)
    best = int(np.argmax(loo @ qw))
    # the widest scale within one standard error of the best (paired over the queries)
    diff = loo - loo[best]
    mean = diff @ qw
    se = np.sqrt(np.maximum(((diff - mean[:, None]) ** 2) @ qw, 0.0) / max(len(query) - 1, 1))
    ok = [k for k in range(len(scales)) if mean[k] >= -se[k]]
    return float(max(scales[k] for k in ok))


def mixture_log_density(mix: GaussianMixture, x: np.ndarray, cutoff: float = 7.0) -> np.ndarray:
    """``mix.logpdf(x)`` for ``x: (N, d)``: ``(N,)``.

    A shared-kernel mixture sums, per point, only the components within ``cutoff``
    kernel standard deviations (KD-tree pairs in the kernel's whitened coordinates)
    where its nearest component is within ``cutoff - 4`` of it, so that every left-out
    term is below ``exp(-20)`` of the nearest one's (weights equal); other points, and
    per-component mixtures, get the dense sum.
    """
    x = np.asarray(x, dtype=np.float64)
    if not mix.shared or mix.n_components < 64:
        return _dense_log_density(mix, x)
    winv = np.linalg.inv(np.linalg.cholesky(mix.shared_covariance))
    zx, zm = x @ winv.T, mix.means @ winv.T
    tree_m = cKDTree(zm)
    pairs = cKDTree(zx).sparse_distance_matrix(tree_m, cutoff, output_type="ndarray")
    i, j, dist = pairs["i"], pairs["j"], pairs["v"]
    top = mix.log_weights.max()
    terms = np.exp(-0.5 * dist * dist + mix.log_weights[j] - top)
    sums = np.bincount(i, weights=terms, minlength=x.shape[0])
    d = x.shape[1]
    log_norm = top - 0.5 * d * np.log(2.0 * np.pi) + np.log(abs(np.linalg.det(winv)))
    out = np.empty(x.shape[0])
    # a point whose nearest component is within cutoff - 4 sd: each left-out term is below
    # exp(-(cutoff^2 - (cutoff - 4)^2) / 2) of the nearest one's (e^-20 at cutoff 7)
    hit = tree_m.query(zx, k=1)[0] <= cutoff - 4.0
    out[hit] = np.log(sums[hit]) + log_norm
    if not np.all(hit):
        out[~hit] = _dense_log_density(mix, x[~hit])
    return out


def _dense_log_density(mix: GaussianMixture, x: np.ndarray, chunk: int = 2_000_000) -> np.ndarray:
    rows = max(1, chunk // mix.n_components)
    out = np.empty(x.shape[0])
    for i in range(0, x.shape[0], rows):
        out[i:i + rows] = row_logsumexp(mix.component_logpdf(x[i:i + rows]) + mix.log_weights[None, :])
    return out
