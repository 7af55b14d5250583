"""Sampling from products of Gaussian mixtures, the core operation of NBP.

The product of k mixtures ``p_j(x) = sum_l w_jl N(x; mu_jl, S_jl)`` is itself a mixture
over label tuples ``L = (l_1, ..., l_k)``:

    prod_j p_j(x) = sum_L  w_L N(x; mu_L, S_L),
    S_L^-1 = sum_j S_{j l_j}^-1,   mu_L = S_L sum_j S_{j l_j}^-1 mu_{j l_j},
    w_L   ~ prod_j w_{j l_j} N(x*; mu_{j l_j}, S_{j l_j}) / N(x*; mu_L, S_L)  (any x*),

with ``prod_j M_j`` terms, far too many to enumerate for NBP-sized messages. Every
method here draws label tuples L (one per output sample), then ``x ~ N(mu_L, S_L)``
(the mixture-proposal importance sampler draws x directly):

``"exact"``
    Exact draws. Two mixtures: all ``M_1 M_2`` weights. Three mixtures that each share
    one covariance (kernel density estimates): the label weights factor into unary and
    pairwise terms, ``log w_L = sum_j u_j(l_j) + sum_{i<j} P_ij(l_i, l_j)``, so the label
    marginals are matrix products, O(M^3) flops in BLAS but no O(M^3) memory. Otherwise
    enumeration, refused above ``max_components`` tuples.
``"gibbs-sequential"``
    Sudderth et al. (2003): n independent chains; each label ``l_j`` is redrawn given
    the others with x integrated out, ``p(l_j | L_-j) ~ w_jl N(mu_jl; mu_-j, S_jl + S_-j)``.
``"gibbs-parallel"``
    Sudderth et al. (2003): alternate ``x ~ N(mu_L, S_L)`` and, given x, all labels at
    once, ``p(l_j | x) ~ w_jl N(x; mu_jl, S_jl)``.
``"importance"``
    Three or more shared-covariance inputs (kernel density estimates): importance
    sampling over label tuples. The first two labels are proposed exactly from all
    ``M_0 M_1`` pair weights, times a Gaussian summary of the other inputs (mixed with a
    pair-only share, chosen on a pilot, so a mode the summary misses is still proposed);
    each further label from its exact conditional given the labels before it (x
    integrated out). The weights are smooth (effective sample size ~0.9 of the 2n
    proposals on the benchmark), proposals and resampling are systematic along Z-order
    curves of the means (stratified in space). O(M^2 + n M) instead of O(M^3). Other
    inputs: mixture importance sampling, propose from ``(1/k) sum_j p_j``, weight by
    ``prod_j p_j / q``, resample.
``"multiscale"``
    Multiscale Gibbs sampling after Ihler, Sudderth, Freeman & Willsky (NIPS 2003): a
    KD-tree over each mixture's components, each node summarised by the moment-matched
    Gaussian of its components; labels are sampled coarse to fine (Gibbs over all nodes
    at the coarse levels, then a descent to children), and finished by sequential
    Gibbs sweeps over the leaves (the original components).

``product(mixtures, n_samples, rng, method=DEFAULT_PRODUCT_METHOD)`` is the one entry
point; the default ``"auto"`` (``auto_method``) is ``"exact"`` where that is cheap (one
or two mixtures; three kernel density estimates up to ``EXACT_LIMIT`` = 3e7 label
tuples, about M = 310 each), ``"importance"`` for three or more kernel density
estimates beyond that (at M = 1000 in 4-D as accurate as exact sampling in 1/6 to 1/7
of its time, see ``benchmarks/nbp_products.py``), and ``"multiscale"`` otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from gpfactors.inference.mixture import (
    logsumexp,
    GaussianMixture,
    _as_generator,
    _check_count,
    systematic_indices,
)

PRODUCT_METHODS = ("auto", "exact", "gibbs-sequential", "gibbs-parallel", "importance", "multiscale")
DEFAULT_PRODUCT_METHOD = "auto"
_LOG_2PI = np.log(2.0 * np.pi)


class ProductResult(NamedTuple):
    """Draws from a product of mixtures.

    samples : (n, d) draws from the product.
    mixture : GaussianMixture with n equally weighted components, the Gaussian each
        draw came from (``N(mu_L, S_L)`` of its label tuple) -- a representation of the
        product density with no extra kernel bandwidth.
    labels  : (n, k) the label tuples (component index in each input), or None
        (importance sampling).
    method  : the method that produced them (``"auto"`` resolved).
    """

    samples: np.ndarray
    mixture: GaussianMixture
    labels: np.ndarray | None
    method: str


class _Info:
    """Information form of one mixture: ``log_w (N,)``, ``mu (N, d)``, precisions, ``eta = P mu``."""

    def __init__(self, m: GaussianMixture):
        self.log_w = m.log_weights
        self.mu = m.means
        self.n, self.d = m.means.shape
        self.shared = m.shared
        if m.shared:
            self.cov = m.shared_covariance
            self.prec = np.linalg.inv(self.cov)
            self.eta = self.mu @ self.prec  # prec symmetric
            self.chol = np.linalg.cholesky(self.cov)
            self.winv = np.linalg.inv(self.chol)
            self.half_logdet = float(np.sum(np.log(np.diag(self.chol))))
        else:
            self.cov = m.covariances
            self.prec = np.linalg.inv(self.cov)
            self.eta = np.einsum("nij,nj->ni", self.prec, self.mu)
            self.chol = np.linalg.cholesky(self.cov)
            self.winv = np.linalg.inv(self.chol)
            self.half_logdet = np.sum(np.log(np.diagonal(self.chol, axis1=-2, axis2=-1)), axis=-1)

    def prec_of(self, labels: np.ndarray) -> np.ndarray:
        return self.prec if self.shared else self.prec[labels]

    def loglik_at(self, x: np.ndarray) -> np.ndarray:
        """``log w_l + log N(x_c; mu_l, S_l)`` for ``x: (n, d)``: ``(n, N)``."""
        d = self.d
        if self.shared:
            zx = x @ self.winv.T
            zm = self.mu @ self.winv.T
            quad = np.maximum((zx**2).sum(1)[:, None] + (zm**2).sum(1)[None, :] - 2.0 * zx @ zm.T, 0.0)
            return self.log_w[None, :] - 0.5 * quad - self.half_logdet - 0.5 * d * _LOG_2PI
        diff = x[:, None, :] - self.mu[None, :, :]
        z = np.einsum("lij,clj->cli", self.winv, diff)
        return self.log_w[None, :] - 0.5 * (z**2).sum(-1) - self.half_logdet[None, :] - 0.5 * d * _LOG_2PI


def _check_mixtures(mixtures) -> list[GaussianMixture]:
    if isinstance(mixtures, GaussianMixture):
        mixtures = [mixtures]
    mixtures = list(mixtures)
    if not mixtures:
        raise ValueError("mixtures must be a non-empty sequence of GaussianMixture")
    for i, m in enumerate(mixtures):
        if not isinstance(m, GaussianMixture):
            raise ValueError(f"mixtures[{i}] must be a GaussianMixture, got {type(m).__name__}")
    d = mixtures[0].dim
    for i, m in enumerate(mixtures):
        if m.dim != d:
            raise ValueError(f"mixtures[{i}] has dimension {m.dim}, mixtures[0] has {d}")
    return mixtures


def _categorical(logp: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One draw per row of unnormalized ``logp: (n, N)``: ``(n,)``."""
    p = np.exp(logp - logp.max(1, keepdims=True))
    cdf = np.cumsum(p, axis=1)
    u = rng.random(len(p)) * cdf[:, -1]
    return np.minimum((cdf < u[:, None]).sum(1), logp.shape[1] - 1)


def _label_product(infos: Sequence[_Info], labels: np.ndarray, skip: int | None = None):
    """Product Gaussian of the selected components per chain (optionally leaving one out).

    Returns ``mean: (n, d)`` and ``cov``: ``(d, d)`` when every used input shares its
    covariance, else ``(n, d, d)``.
    """
    n = labels.shape[0]
    used = [j for j in range(len(infos)) if j != skip]
    eta = sum(infos[j].eta[labels[:, j]] for j in used)
    if all(infos[j].shared for j in used):
        prec = sum(infos[j].prec for j in used)
        cov = np.linalg.inv(prec)
        return eta @ cov, 0.5 * (cov + cov.T)
    prec = np.zeros((n, infos[0].d, infos[0].d))
    for j in used:
        prec = prec + infos[j].prec_of(labels[:, j])
    cov = np.linalg.inv(prec)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return np.einsum("nij,nj->ni", cov, eta), cov


def _draw(mean: np.ndarray, cov: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    eps = rng.standard_normal(mean.shape)
    if cov.ndim == 2:
        return mean + eps @ np.linalg.cholesky(cov).T
    return mean + np.einsum("nij,nj->ni", np.linalg.cholesky(cov), eps)


def _result(infos, labels, rng, method) -> ProductResult:
    mean, cov = _label_product(infos, labels)
    x = _draw(mean, cov, rng)
    return ProductResult(x, GaussianMixture(mean, cov), labels, method)


# ---- exact ------------------------------------------------------------------------------
def _pair_log_norm(a_mu, a_cov, b_mu, b_cov):
    """``log N(a_mu_i; b_mu_j, a_cov_i + b_cov_j)`` for all pairs: ``(Na, Nb)``."""
    d = a_mu.shape[1]
    if a_cov.ndim == 2 and b_cov.ndim == 2:
        s = a_cov + b_cov
        l = np.linalg.cholesky(s)
        w = np.linalg.inv(l)
        za, zb = a_mu @ w.T, b_mu @ w.T
        quad = np.maximum((za**2).sum(1)[:, None] + (zb**2).sum(1)[None, :] - 2.0 * za @ zb.T, 0.0)
        return -0.5 * quad - np.sum(np.log(np.diag(l))) - 0.5 * d * _LOG_2PI
    ac = np.broadcast_to(a_cov, (a_mu.shape[0], d, d)) if a_cov.ndim == 2 else a_cov
    bc = np.broadcast_to(b_cov, (b_mu.shape[0], d, d)) if b_cov.ndim == 2 else b_cov
    s = ac[:, None] + bc[None, :]
    l = np.linalg.cholesky(s)
    diff = a_mu[:, None, :] - b_mu[None, :, :]
    z = np.linalg.solve(l, diff[..., None])[..., 0]
    return -0.5 * (z**2).sum(-1) - np.sum(np.log(np.diagonal(l, axis1=-2, axis2=-1)), -1) - 0.5 * d * _LOG_2PI


def exact_product(mixtures: Sequence[GaussianMixture], max_components: int = 2_000_000) -> GaussianMixture:
    """The product of ``mixtures`` (all ``dim`` d) as one normalized GaussianMixture.

    Enumerates all ``prod_j M_j`` label tuples (ValueError above ``max_components``).
    Components of shared-covariance inputs share the product covariance.
    """
    mixtures = _check_mixtures(mixtures)
    total = int(np.prod([m.n_components for m in mixtures], dtype=np.float64))
    if total > max_components:
        raise ValueError(f"exact product has {total} components, more than max_components={max_components}")
    acc = mixtures[0]
    for m in mixtures[1:]:
        acc = _pair_product(acc, m)
    return acc


def _pair_product(a: GaussianMixture, b: GaussianMixture) -> GaussianMixture:
    ca = a.shared_covariance if a.shared else a.covariances
    cb = b.shared_covariance if b.shared else b.covariances
    logz = _pair_log_norm(a.means, ca, b.means, cb)
    lw = (a.log_weights[:, None] + b.log_weights[None, :] + logz).ravel()
    if a.shared and b.shared:
        pa, pb = np.linalg.inv(ca), np.linalg.inv(cb)
        cov = np.linalg.inv(pa + pb)
        mean = ((a.means @ pa)[:, None, :] + (b.means @ pb)[None, :, :]).reshape(-1, a.dim) @ cov
        return GaussianMixture(mean, cov, log_weights=lw)
    pa = np.linalg.inv(a.covariances)
    pb = np.linalg.inv(b.covariances)
    prec = (pa[:, None] + pb[None, :]).reshape(-1, a.dim, a.dim)
    eta = (np.einsum("nij,nj->ni", pa, a.means)[:, None, :] + np.einsum("nij,nj->ni", pb, b.means)[None]).reshape(-1, a.dim)
    cov = np.linalg.inv(prec)
    return GaussianMixture(np.einsum("nij,nj->ni", cov, eta), cov, log_weights=lw)


def _exact_three_shared(infos: Sequence[_Info], n: int, rng: np.random.Generator) -> np.ndarray:
    """Exact label tuples for three shared-covariance mixtures via matrix products: ``(n, 3)``."""
    prec = sum(f.prec for f in infos)
    cov = np.linalg.inv(prec)
    # unary terms: log w - 0.5 mu' P mu + 0.5 eta' S eta ; pairwise: eta_i' S eta_j
    unary = [f.log_w - 0.5 * np.einsum("ni,ni->n", f.mu, f.eta) + 0.5 * np.einsum("ni,ij,nj->n", f.eta, cov, f.eta)
             for f in infos]
    e0, e1, e2 = (f.eta for f in infos)
    p01 = e0 @ cov @ e1.T + unary[1][None, :]
    p02 = e0 @ cov @ e2.T + unary[2][None, :]
    p12 = e1 @ cov @ e2.T
    a_shift = p01.max(1, keepdims=True)
    b_shift = p02.max(1, keepdims=True)
    c_shift = p12.max()
    A = np.exp(p01 - a_shift)
    B = np.exp(p02 - b_shift)
    C = np.exp(p12 - c_shift)
    AC = A @ C  # (M0, M2)
    inner = np.einsum("ik,ik->i", AC, B)
    with np.errstate(divide="ignore"):
        log_m0 = unary[0] + a_shift[:, 0] + b_shift[:, 0] + np.log(inner)
    if not np.any(np.isfinite(log_m0)):
        raise FloatingPointError("exact three-way product underflowed")
    l0 = systematic_indices(np.exp(log_m0 - logsumexp(log_m0)), n, rng)
    # l1 | l0 : A[l0, l1] * sum_l2 C[l1, l2] B[l0, l2]
    cb = B[l0] @ C.T  # (n, M1)
    w1 = A[l0] * cb
    with np.errstate(divide="ignore"):
        l1 = _categorical(np.log(w1), rng)
    w2 = B[l0] * C[l1]
    with np.errstate(divide="ignore"):
        l2 = _categorical(np.log(w2), rng)
    return np.stack([l0, l1, l2], axis=1)


def _pair_labels_shared(fa: _Info, fb: _Info, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` exact label pairs ``(n, 2)`` of the product of two shared-kernel mixtures.

    The pair weight is ``w_a,i w_b,j N(mu_a,i; mu_b,j, S_a + S_b)``. In whitened means
    ``z = W mu`` (``W = chol(S_a + S_b)^-1``) its log is ``la_i + lb_j + z_a,i . z_b,j``
    with ``la = log w_a - |z_a|^2 / 2`` (``lb`` alike) plus a constant, so one matrix
    product of augmented matrices gives all ``Na Nb`` log weights. The quadratic part
    ``-|z_a,i - z_b,j|^2 / 2`` is <= 0, so ``max log w_a + max log w_b`` bounds every entry
    and no max pass is needed before the one in-place ``exp`` and ``cumsum`` of the
    systematic draw. Raises FloatingPointError when the weights' sum underflows (all
    pairs far apart); the caller then takes the log-sum-exp path. Labels are shuffled
    as ``systematic_indices`` shuffles them.
    """
    w = np.linalg.inv(np.linalg.cholesky(fa.cov + fb.cov))
    za, zb = fa.mu @ w.T, fb.mu @ w.T
    la = fa.log_w - 0.5 * np.einsum("ij,ij->i", za, za) - fa.log_w.max()
    lb = fb.log_w - 0.5 * np.einsum("ij,ij->i", zb, zb) - fb.log_w.max()
    left = np.hstack([za, la[:, None], np.ones((fa.n, 1))])
    right = np.vstack([zb.T, np.ones((1, fb.n)), lb[None, :]])
    cdf = (left @ right).reshape(-1)
    np.exp(cdf, out=cdf)
    np.cumsum(cdf, out=cdf)
    total = cdf[-1]
    if not total > 1e-250:
        raise FloatingPointError("product of two mixtures: every pair weight underflows")
    u = (rng.random() + np.arange(n)) * (total / n)
    flat = rng.permutation(np.minimum(np.searchsorted(cdf, u, side="right"), cdf.size - 1))
    return np.stack(np.unravel_index(flat, (fa.n, fb.n)), axis=1)


def _exact_labels(mixtures, infos, n, rng, max_components) -> np.ndarray:
    k = len(infos)
    sizes = [f.n for f in infos]
    if k == 1:
        return systematic_indices(np.exp(infos[0].log_w), n, rng)[:, None]
    if k == 2 and all(f.shared for f in infos):
        try:
            return _pair_labels_shared(infos[0], infos[1], n, rng)
        except FloatingPointError:  # every pair weight underflows: the log-sum-exp path
            logz = _pair_log_norm(infos[0].mu, infos[0].cov, infos[1].mu, infos[1].cov)
            lw = (infos[0].log_w[:, None] + infos[1].log_w[None, :] + logz).ravel()
            flat = systematic_indices(np.exp(lw - logsumexp(lw)), n, rng)
            return np.stack(np.unravel_index(flat, sizes), axis=1)
    if k == 3 and all(f.shared for f in infos):
        return _exact_three_shared(infos, n, rng)
    total = int(np.prod(sizes, dtype=np.float64))
    if total > max_components:
        raise ValueError(
            f"exact product would enumerate {total} label tuples (max_components={max_components}); "
            "use method='multiscale' or 'gibbs-sequential'")
    prod = exact_product(mixtures, max_components=max_components)
    flat = systematic_indices(prod.weights, n, rng)
    return np.stack(np.unravel_index(flat, sizes), axis=1)


# ---- Gibbs ------------------------------------------------------------------------------
def _init_labels(infos, n, rng) -> np.ndarray:
    return np.stack([systematic_indices(np.exp(f.log_w), n, rng) for f in infos], axis=1)


def _sequential_conditional(infos, labels, j) -> np.ndarray:
    """``log p(l_j = l | L_-j)`` up to a constant, ``(n, M_j)``."""
    f = infos[j]
    n, d = labels.shape[0], f.d
    if len(infos) == 1:
        return np.broadcast_to(f.log_w, (n, f.n))
    mu_o, cov_o = _label_product(infos, labels, skip=j)
    if f.shared and cov_o.ndim == 2:
        s = f.cov + cov_o
        l = np.linalg.cholesky(s)
        w = np.linalg.inv(l)
        zm, zo = f.mu @ w.T, mu_o @ w.T
        quad = np.maximum((zm**2).sum(1)[None, :] + (zo**2).sum(1)[:, None] - 2.0 * zo @ zm.T, 0.0)
        return f.log_w[None, :] - 0.5 * quad
    out = np.empty((n, f.n))
    cov_f = np.broadcast_to(f.cov, (f.n, d, d)) if f.shared else f.cov
    cov_o = np.broadcast_to(cov_o, (n, d, d)) if cov_o.ndim == 2 else cov_o
    rows = max(1, 200_000 // max(f.n, 1))
    for s0 in range(0, n, rows):
        sl = slice(s0, s0 + rows)
        s = cov_f[None] + cov_o[sl, None]
        l = np.linalg.cholesky(s)
        diff = f.mu[None] - mu_o[sl, None]
        z = np.linalg.solve(l, diff[..., None])[..., 0]
        out[sl] = f.log_w[None] - 0.5 * (z**2).sum(-1) - np.sum(np.log(np.diagonal(l, axis1=-2, axis2=-1)), -1)
    return out


def _gibbs_sequential(infos, labels, sweeps, rng) -> np.ndarray:
    for _ in range(sweeps):
        for j in range(len(infos)):
            labels[:, j] = _categorical(_sequential_conditional(infos, labels, j), rng)
    return labels


def _gibbs_parallel(infos, labels, sweeps, rng) -> np.ndarray:
    for _ in range(sweeps):
        mean, cov = _label_product(infos, labels)
        x = _draw(mean, cov, rng)
        for j, f in enumerate(infos):
            labels[:, j] = _categorical(f.loglik_at(x), rng)
    return labels


# ---- multiscale (KD-tree) ---------------------------------------------------------------
class _Level:
    """One level of a KD-tree over a mixture: nodes summarised by moment-matched Gaussians."""

    def __init__(self, log_w, mu, cov, parent, first_leaf, leaf_count):
        self.log_w, self.mu, self.cov = log_w, mu, cov
        self.parent = parent          # (n_nodes,) parent node index at the previous level
        self.first_leaf = first_leaf  # (n_nodes,) start of the node's range in tree order
        self.leaf_count = leaf_count  # (n_nodes,) number of components under the node
        self.info = _Info(GaussianMixture(mu, cov, log_weights=log_w))


class MixtureTree:
    """Balanced KD-tree over the components of a ``GaussianMixture``.

    Components are reordered so every node covers a contiguous range; each level splits
    every range of size > 1 at its weighted median along the widest coordinate of the
    component means. ``levels[0]`` is the root, ``levels[-1]`` the original components
    (in tree order, ``order`` maps back to the mixture's indices).
    """

    def __init__(self, mixture: GaussianMixture):
        n = mixture.n_components
        mu = mixture.means
        order = np.arange(n)
        ranges = [(0, n)]
        bounds_per_level = [list(ranges)]
        while any(b - a > 1 for a, b in ranges):
            new = []
            for a, b in ranges:
                if b - a <= 1:
                    new.append((a, b))
                    continue
                idx = order[a:b]
                spread = mu[idx].max(0) - mu[idx].min(0)
                axis = int(np.argmax(spread))
                srt = idx[np.argsort(mu[idx, axis], kind="stable")]
                order[a:b] = srt
                mid = a + (b - a) // 2
                new.extend([(a, mid), (mid, b)])
            ranges = new
            bounds_per_level.append(list(ranges))
        self.order = order
        w = mixture.weights[order]
        m = mu[order]
        cov = mixture.covariances[order]
        self.levels: list[_Level] = []
        prev = None
        for bounds in bounds_per_level:
            starts = np.array([a for a, _ in bounds])
            stops = np.array([b for _, b in bounds])
            W = np.add.reduceat(w, starts)
            mean = np.add.reduceat(w[:, None] * m, starts, axis=0) / W[:, None]
            second = np.add.reduceat(w[:, None, None] * (cov + m[:, :, None] * m[:, None, :]), starts, axis=0)
            c = second / W[:, None, None] - mean[:, :, None] * mean[:, None, :]
            c = 0.5 * (c + np.swapaxes(c, -1, -2))
            if prev is None:
                parent = np.zeros(len(bounds), dtype=int)
            else:
                parent = np.searchsorted(prev[1], starts, side="right") - 1
            with np.errstate(divide="ignore"):
                lw = np.log(W)
            self.levels.append(_Level(lw, mean, c, parent, starts, stops - starts))
            prev = (None, starts)
        # the leaf level keeps the mixture's own (possibly shared) covariance
        leaf = self.levels[-1]
        leaf.info = _Info(GaussianMixture(m, mixture.shared_covariance if mixture.shared else cov,
                                          log_weights=np.log(np.maximum(w, 1e-300))))


def _descend(tree: MixtureTree, level: int, labels: np.ndarray, x: np.ndarray, rng) -> np.ndarray:
    """Move each chain's node at ``level - 1`` to one of its children at ``level``, given x."""
    lev = tree.levels[level]
    # children of node p are the nodes whose parent is p: contiguous because ranges are ordered
    first_child = np.searchsorted(lev.parent, labels, side="left")
    n_child = np.searchsorted(lev.parent, labels, side="right") - first_child
    cand = np.stack([first_child, np.minimum(first_child + 1, len(lev.parent) - 1)], axis=1)
    ll = np.empty(cand.shape)
    for c in range(2):
        idx = cand[:, c]
        diff = x - lev.mu[idx]
        chol = np.linalg.cholesky(lev.cov[idx])
        z = np.linalg.solve(chol, diff[..., None])[..., 0]
        ll[:, c] = lev.log_w[idx] - 0.5 * (z**2).sum(1) - np.sum(np.log(np.diagonal(chol, axis1=-2, axis2=-1)), -1)
    ll[n_child < 2, 1] = -np.inf
    pick = _categorical(ll, rng)
    return cand[np.arange(len(cand)), pick]


def _multiscale(mixtures, infos, n, rng, sweeps, full_level_nodes) -> np.ndarray:
    trees = [MixtureTree(m) for m in mixtures]
    depth = max(len(t.levels) for t in trees)
    k = len(mixtures)
    labels = np.zeros((n, k), dtype=int)
    for level in range(1, depth):
        lv_infos = []
        for j, t in enumerate(trees):
            lv = t.levels[min(level - 1, len(t.levels) - 1)]
            lv_infos.append(lv.info)
        mean, cov = _label_product(lv_infos, labels)
        x = _draw(mean, cov, rng)
        for j, t in enumerate(trees):
            if level < len(t.levels):
                labels[:, j] = _descend(t, level, labels[:, j], x, rng)
        lv_infos = [t.levels[min(level, len(t.levels) - 1)].info for t in trees]
        if all(len(t.levels[min(level, len(t.levels) - 1)].log_w) <= full_level_nodes for t in trees):
            labels = _gibbs_parallel(lv_infos, labels, 1, rng)
    leaf_infos = [t.levels[-1].info for t in trees]
    labels = _gibbs_sequential(leaf_infos, labels, sweeps, rng)
    # map tree order back to the mixtures' component indices
    return np.stack([t.order[labels[:, j]] for j, t in enumerate(trees)], axis=1)


# ---- importance -------------------------------------------------------------------------
def _quad(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``x_i' a x_i`` for ``x: (N, d)``, ``a: (d, d)``: ``(N,)``."""
    return np.einsum("ni,ni->n", x @ a, x)


def _rest_gaussian(infos: Sequence[_Info]) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(d,)`` and covariance ``(d, d)`` of the product of the inputs' moment-matched Gaussians."""
    prec = np.zeros((infos[0].d, infos[0].d))
    eta = np.zeros(infos[0].d)
    for f in infos:
        w = np.exp(f.log_w - logsumexp(f.log_w))
        mean = w @ f.mu
        xc = f.mu - mean
        cov = f.cov + (xc * w[:, None]).T @ xc
        p = np.linalg.inv(0.5 * (cov + cov.T))
        prec += p
        eta += p @ mean
    cov = np.linalg.inv(prec)
    return cov @ eta, 0.5 * (cov + cov.T)


# Row blocks of about 2^18 multiply-adds: OpenBLAS runs such products on one thread (thin
# products threaded over two busy cores measured ~6x slower here), and the block's exp and
# cumsum then work in cache.
_BLOCK_FLOPS = 1 << 18


def _row_block(n_cols: int, inner: int) -> int:
    return max(1, _BLOCK_FLOPS // max(1, n_cols * inner))


def _conditional_cdf(f: _Info, mu_prev: np.ndarray, cov_prev: np.ndarray):
    """Label j's conditionals ``w_l N(mu_l; mu_prev_i, S + cov_prev)``, one row per proposal i.

    ``mu_prev: (N, d)``, shared ``cov_prev: (d, d)``. Returns ``cdf: (N, M)``, the
    cumulative sum over the flattened rows, so each row's cumulative conditional plus the
    totals of the rows before it (one ``searchsorted`` then draws in many rows, see
    ``_draw_from_cdf``), and ``log_z: (N,)``, each row's log normalizer (up to one shared
    constant). Row i is shifted by the bound ``max log w + |z_i|^2 / 2`` of its entries
    (no pass for the maximum); where every row underflows, by its exact maximum.
    """
    chol = np.linalg.cholesky(f.cov + cov_prev)
    w = np.linalg.inv(chol)
    zm, zo = f.mu @ w.T, mu_prev @ w.T
    n_rows = len(zo)
    half_sq = 0.5 * (zo**2).sum(1)
    right_t = np.ascontiguousarray(np.hstack([zm, (f.log_w - 0.5 * (zm**2).sum(1))[:, None], np.ones((f.n, 1))]).T)
    cdf = np.empty((n_rows, f.n))
    step = _row_block(f.n, right_t.shape[0])

    def fill(shift: np.ndarray) -> np.ndarray:
        left = np.hstack([zo, np.ones((n_rows, 1)), -shift[:, None]])
        ends = np.empty(n_rows)
        total = 0.0
        for a in range(0, n_rows, step):
            b = min(a + step, n_rows)
            flat = cdf[a:b].reshape(-1)
            np.matmul(left[a:b], right_t, out=cdf[a:b])
            np.exp(flat, out=flat)
            np.cumsum(flat, out=flat)
            flat += total
            ends[a:b] = cdf[a:b, -1]
            total = float(flat[-1])
        return np.diff(ends, prepend=0.0)

    shift = half_sq + float(f.log_w.max())
    totals = fill(shift)
    if not totals.max() > 1e-200:
        shift = np.concatenate([(np.hstack([zo[a:a + step], np.ones((len(zo[a:a + step]), 1)),
                                            np.zeros((len(zo[a:a + step]), 1))]) @ right_t).max(1)
                                for a in range(0, n_rows, step)])
        totals = fill(shift)
    with np.errstate(divide="ignore"):
        return cdf, np.log(totals) + shift - half_sq


def _draw_from_cdf(cdf: np.ndarray, rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One column index per entry of ``rows`` from the flattened cumulative rows of ``_conditional_cdf``."""
    width = cdf.shape[1]
    flat_cdf = cdf.reshape(-1)
    start = np.where(rows > 0, flat_cdf[np.maximum(rows * width - 1, 0)], 0.0)
    stop = cdf[rows, -1]
    flat = np.searchsorted(flat_cdf, start + rng.random(len(rows)) * (stop - start), side="right")
    return np.clip(flat - rows * width, 0, width - 1)


def _systematic_sorted(cdf: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` sorted systematic draws from the unnormalized cumulative weights ``cdf: (N,)``."""
    u = (rng.random() + np.arange(n)) * (cdf[-1] / n)
    return np.minimum(np.searchsorted(cdf, u, side="right"), len(cdf) - 1)


def _pair_cdfs(prop: "_PairProposal") -> tuple[np.ndarray, np.ndarray | None]:
    """Flattened cumulative pair weights ``(M0 * M1,)``: of the pair product alone, and of the
    pair product times the Gaussian summary (None where that underflows everywhere).

    The pair part is shifted by an upper bound of its entries (no pass for the maximum),
    or by its exact maximum where the bound is so loose that the sum underflows.
    """
    n0, n1 = len(prop.left_p), len(prop.right_p)
    rp_t = np.ascontiguousarray(prop.right_p.T)
    rg_t = np.ascontiguousarray(prop.right_g.T)
    out_p = np.empty((n0, n1))
    out_g = np.empty((n0, n1))
    step = _row_block(n1, prop.left_p.shape[1] + prop.left_g.shape[1])

    def fill(shift: float) -> tuple[float, float]:
        tot_p = tot_g = 0.0
        for a in range(0, n0, step):
            bp, bg = out_p[a:a + step], out_g[a:a + step]
            np.matmul(prop.left_p[a:a + step], rp_t, out=bp)
            bp -= shift
            np.exp(bp, out=bp)
            np.matmul(prop.left_g[a:a + step], rg_t, out=bg)
            np.exp(bg, out=bg)
            bg *= bp
            for blk, tot in ((bp, tot_p), (bg, tot_g)):
                flat = blk.reshape(-1)
                np.cumsum(flat, out=flat)
                flat += tot
            tot_p, tot_g = float(bp[-1, -1]), float(bg[-1, -1])
        return tot_p, tot_g

    prop.shift = prop.bound
    tot_p, tot_g = fill(prop.shift)
    if not tot_p > 1e-250:
        prop.shift = max(float((prop.left_p[a:a + step] @ rp_t).max()) for a in range(0, n0, step))
        tot_p, tot_g = fill(prop.shift)
        if not tot_p > 0:
            raise FloatingPointError("pair weights of the product underflowed")
    return out_p.reshape(-1), (out_g.reshape(-1) if tot_g > 1e-280 else None)


class _PairProposal:
    """Pair weights of (f0, f1) and a Gaussian summary of the rest, as row-times-column factors.

    ``log P(l0, l1) = left_p[l0] . right_p[l1] = log w0 + log w1 + log N(mu0; mu1, S0 + S1)``
    (+ const) -- at most ``bound``; ``log G(l0, l1) = left_g[l0] . right_g[l1] =
    log N(mu_01; m, inflation C + S_01)`` (+ const, at most 0), ``mu_01 = a0[l0] + a1[l1]``
    the pair component's mean, (m, C) the product of the rest's moment-matched Gaussians.
    """

    def __init__(self, f0: _Info, f1: _Info, rest: Sequence[_Info], inflation: float):
        self.prec01 = f0.prec + f1.prec
        c01 = np.linalg.inv(self.prec01)
        c01 = 0.5 * (c01 + c01.T)
        k_pair = np.linalg.inv(f0.cov + f1.cov)
        self.a0, self.a1 = f0.eta @ c01, f1.eta @ c01
        m, c = _rest_gaussian(rest)
        t_inv = np.linalg.inv(inflation * c + c01)
        ones0, ones1 = np.ones((f0.n, 1)), np.ones((f1.n, 1))
        self.left_p = np.hstack([f0.mu @ k_pair, (f0.log_w - 0.5 * _quad(f0.mu, k_pair))[:, None], ones0])
        self.right_p = np.hstack([f1.mu, ones1, (f1.log_w - 0.5 * _quad(f1.mu, k_pair))[:, None]])
        self.left_g = np.hstack([-(self.a0 @ t_inv), -0.5 * _quad(self.a0 - m, t_inv)[:, None], ones0])
        self.right_g = np.hstack([self.a1, ones1, (self.a1 @ (t_inv @ m) - 0.5 * _quad(self.a1, t_inv))[:, None]])
        self.bound = float(f0.log_w.max() + f1.log_w.max())
        self.shift = self.bound

    def reorder(self, p0: np.ndarray, p1: np.ndarray) -> None:
        """Index the pair's components in the orders ``p0``, ``p1`` from now on."""
        self.left_p, self.left_g, self.a0 = self.left_p[p0], self.left_g[p0], self.a0[p0]
        self.right_p, self.right_g, self.a1 = self.right_p[p1], self.right_g[p1], self.a1[p1]

    def log_pair(self, l0: np.ndarray, l1: np.ndarray) -> np.ndarray:
        return np.einsum("ni,ni->n", self.left_p[l0], self.right_p[l1]) - self.shift

    def log_summary(self, l0: np.ndarray, l1: np.ndarray) -> np.ndarray:
        return np.einsum("ni,ni->n", self.left_g[l0], self.right_g[l1])


def _morton_order(x: np.ndarray) -> np.ndarray:
    """Permutation sorting the rows of ``x: (N, d)`` along a Z-order (Morton) curve.

    Each coordinate (the first 31 at most) is quantized to ``62 // d`` bits over its range
    and the bits are interleaved, so rows close in the order are close in space.
    """
    x = x[:, :31]
    d = x.shape[1]
    bits = max(1, 62 // d)
    lo, hi = x.min(0), x.max(0)
    q = ((x - lo) / np.where(hi > lo, hi - lo, 1.0) * ((1 << bits) - 1)).astype(np.int64)
    code = np.zeros(len(x), dtype=np.int64)
    for b in range(bits - 1, -1, -1):
        for j in range(d):
            code = (code << 1) | ((q[:, j] >> b) & 1)
    return np.argsort(code, kind="stable")


_DEFENSIVE_GRID = (0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 0.95)


def _pilot_defensive(prop: "_PairProposal", cdf_p, cdf_g, infos: Sequence[_Info], p0, p1, n_pilot: int,
                     rng: np.random.Generator) -> float:
    """The pair-only share ``a`` of the proposal with the largest estimated effective sample size.

    A pilot of ``n_pilot`` pairs, half from each part, gives the exact target weights of
    three inputs (pair weight times the third label's normalizer); for each ``a`` in
    ``_DEFENSIVE_GRID`` the ESS of ``a P / Z_P + (1 - a) P G / Z_G`` is estimated by
    importance sampling from the half-half mixture.
    """
    f0, f1, f2 = infos
    half = max(1, n_pilot // 2)
    flat = np.concatenate([_systematic_sorted(cdf_p, half, rng), _systematic_sorted(cdf_g, half, rng)])
    r0, r1 = np.divmod(flat, f1.n)
    log_pair = prop.log_pair(r0, r1)
    log_qp = log_pair - np.log(cdf_p[-1])
    log_qg = log_pair + prop.log_summary(r0, r1) - np.log(cdf_g[-1])
    cov01 = np.linalg.inv(prop.prec01)
    cov01 = 0.5 * (cov01 + cov01.T)
    _, log_z = _conditional_cdf(f2, (f0.eta[p0[r0]] + f1.eta[p1[r1]]) @ cov01, cov01)
    log_t = log_pair + log_z
    if not np.any(np.isfinite(log_t)):
        return 0.5
    log_half = np.logaddexp(log_qp, log_qg) - np.log(2.0)
    first = logsumexp(log_t - log_half)
    best, best_ess = 0.25, -np.inf
    for a in _DEFENSIVE_GRID:
        log_qa = np.logaddexp(np.log(a) + log_qp, np.log1p(-a) + log_qg)
        log_ess = 2.0 * first - logsumexp(2.0 * log_t - log_qa - log_half)
        if log_ess > best_ess:
            best, best_ess = a, log_ess
    return best


def _importance_pairs(infos: Sequence[_Info], n: int, rng: np.random.Generator, oversample: int,
                      defensive: float | None = None, inflation: float = 1.5) -> np.ndarray:
    """Label tuples ``(n, k)`` for k >= 3 shared-covariance inputs by importance sampling.

    Proposal for the labels ``(l_0, l_1)`` of the first two inputs, drawn exactly from all
    ``M_0 M_1`` pair weights: the defensive mixture ``(1 - a) P G / Z_G + a P / Z_P`` of
    the pair product P times a Gaussian summary of the rest, ``G(mu_01) = N(mu_01; m,
    c C + S_01)`` (m, C: the product of the other inputs' moment-matched Gaussians, c =
    ``inflation``), and the pair product alone (share ``a = defensive``: where the
    summary misses a mode the product keeps -- a multimodal rest -- the pair part still
    proposes it, and the weights stay bounded). ``defensive=None``: for three inputs the
    share of largest estimated effective sample size on a pilot (``_pilot_defensive``),
    else 0.25. Every further label is drawn from its exact
    conditional given the labels before it, x integrated out (Rao-Blackwellized). The
    weight of a proposal is ``P prod_j Z_j / q``, ``Z_j`` the normalizer of label j's
    conditional, so the resampled tuples target the exact product. Proposals are drawn
    and resampled systematically along Z-order curves of the component and pair means
    (stratified in space; the draws are not independent, like systematic resampling). Cost
    O(M_0 M_1 + N sum_j M_j) for N = ``oversample * n`` proposals.
    """
    f0, f1 = infos[0], infos[1]
    prop = _PairProposal(f0, f1, infos[2:], inflation)
    # components in space-filling order: systematic draws over the flattened pair index
    # are then stratified in space as well as over labels
    p0, p1 = _morton_order(f0.mu), _morton_order(f1.mu)
    prop.reorder(p0, p1)
    cdf_p, cdf_g = _pair_cdfs(prop)
    n_prop = oversample * n
    if cdf_g is None:
        defensive = 1.0
    elif defensive is None:
        defensive = 0.25 if len(infos) != 3 else _pilot_defensive(
            prop, cdf_p, cdf_g, infos, p0, p1, min(256, max(32, n_prop // 8)), rng)
    n_def = int(np.ceil(defensive * n_prop))
    flat = _systematic_sorted(cdf_p, n_def, rng)
    if n_def < n_prop:
        flat = np.sort(np.concatenate([flat, _systematic_sorted(cdf_g, n_prop - n_def, rng)]))
    r0, r1 = np.divmod(flat, f1.n)  # in the reordered indexing
    log_p = prop.log_pair(r0, r1)
    log_q = np.log(defensive) + log_p - np.log(cdf_p[-1])
    if defensive < 1.0:
        log_q = np.logaddexp(log_q, np.log1p(-defensive) + log_p + prop.log_summary(r0, r1) - np.log(cdf_g[-1]))
    log_w = log_p - log_q
    pair_means = prop.a0[r0] + prop.a1[r1]
    l0, l1 = p0[r0], p1[r1]
    labels = [l0, l1]
    eta, prec = f0.eta[l0] + f1.eta[l1], prop.prec01
    for j in range(2, len(infos)):
        f = infos[j]
        cov_prev = np.linalg.inv(prec)
        cov_prev = 0.5 * (cov_prev + cov_prev.T)
        cdf, log_z = _conditional_cdf(f, eta @ cov_prev, cov_prev)
        log_w += log_z
        if j == len(infos) - 1:
            break
        lj = _draw_from_cdf(cdf, np.arange(n_prop), rng)
        labels.append(lj)
        eta, prec = eta + f.eta[lj], prec + f.prec
    if not np.any(np.isfinite(log_w)) or np.any(np.isnan(log_w)) or np.any(log_w == np.inf):
        raise FloatingPointError("importance weights of the product underflowed")
    # resample along a space-filling curve of the pair means: the rounding of systematic
    # resampling then cancels between neighbours in space, not between random labels
    order = _morton_order(pair_means)
    idx = order[_systematic_sorted(np.cumsum(np.exp(log_w[order] - log_w.max())), n, rng)]
    out = np.stack([lab[idx] for lab in labels] + [_draw_from_cdf(cdf, idx, rng)], axis=1)
    return out[rng.permutation(n)]


def _importance(mixtures, n, rng, oversample) -> ProductResult:
    k = len(mixtures)
    n_prop = oversample * n
    counts = np.bincount(rng.integers(0, k, size=n_prop), minlength=k)
    x = np.concatenate([m.sample(int(c), rng) for m, c in zip(mixtures, counts) if c > 0])
    logp = np.stack([m.logpdf(x) for m in mixtures])  # (k, n_prop)
    log_q = logsumexp(logp, axis=0) - np.log(k)
    log_w = logp.sum(0) - log_q
    w = np.exp(log_w - logsumexp(log_w))
    kde = GaussianMixture.kde(x, weights=w)
    idx = systematic_indices(w, n, rng)
    comp = GaussianMixture(kde.means[idx], kde.shared_covariance)
    return ProductResult(_draw(comp.means, kde.shared_covariance, rng), comp, None, "importance")


# ---- entry point ------------------------------------------------------------------------
EXACT_LIMIT = 30_000_000


def auto_method(mixtures: Sequence[GaussianMixture], exact_limit: int = EXACT_LIMIT,
                max_components: int = 2_000_000) -> str:
    """The method ``product(..., method="auto")`` uses for ``mixtures`` (k inputs, sizes M_j).

    - ``"exact"`` for one or two inputs (all ``M_0 M_1`` pair weights; up to
      ``max(max_components, 4e6)`` pairs), and for three shared-covariance inputs with
      ``M_0 M_1 M_2 <= exact_limit`` label tuples (the O(M^3) matrix-product sampler;
      ``EXACT_LIMIT`` = 3e7, about M = 310 each, where it takes ~20 ms here);
    - ``"importance"`` for three or more shared-covariance inputs beyond that (the
      pair-product proposal: O(M^2 + n M) instead of O(M^3); at M = 1000 in 4-D 0.88x
      the exact sampler's MMD^2 in 1/6 to 1/7 of its time, ``benchmarks/nbp_products.py``);
    - ``"multiscale"`` otherwise (per-component covariances, too many tuples).
    """
    mixtures = _check_mixtures(mixtures)
    k = len(mixtures)
    tuples = float(np.prod([m.n_components for m in mixtures], dtype=np.float64))
    shared = all(m.shared for m in mixtures)
    if k <= 2 and tuples <= max(max_components, 4_000_000):
        return "exact"
    if k == 3 and shared and tuples <= exact_limit:
        return "exact"
    if k >= 3 and shared:
        return "importance"
    return "multiscale"


def product(mixtures: Sequence[GaussianMixture], n_samples: int, rng, method: str = DEFAULT_PRODUCT_METHOD, *,
            sweeps: int | None = None, oversample: int | None = None, full_level_nodes: int = 64,
            exact_limit: int = EXACT_LIMIT, max_components: int = 2_000_000) -> ProductResult:
    """Draw ``n_samples`` from the (normalized) product of ``mixtures``.

    Parameters
    ----------
    mixtures : sequence of k GaussianMixture, all of dimension d.
    n_samples : number of draws n.
    rng : numpy Generator or int seed.
    method : one of ``PRODUCT_METHODS`` (see the module docstring). ``"auto"`` is
        ``auto_method(mixtures, exact_limit, max_components)``: ``"exact"`` for one or
        two inputs, or three shared-covariance inputs with at most ``exact_limit`` label
        tuples (the O(M^3) matrix-product sampler); ``"importance"`` for three or more
        shared-covariance inputs beyond that; else ``"multiscale"``.
    sweeps : Gibbs sweeps (default 20 for the Gibbs samplers, 2 leaf sweeps for
        multiscale).
    oversample : proposals per output draw for ``"importance"`` (default 2 with the
        pair proposal of shared-covariance inputs, 4 with the mixture proposal).
    full_level_nodes : multiscale runs Gibbs over all nodes of a level while it has at
        most this many nodes, and only descends to children below that.
    max_components : enumeration limit of ``"exact"`` in the general case.

    Returns
    -------
    ProductResult with ``samples: (n, d)``, ``mixture`` (n components), ``labels: (n, k)``
    (None for the mixture-proposal importance sampler).
    """
    mixtures = _check_mixtures(mixtures)
    n = _check_count(n_samples, "n_samples")
    rng = _as_generator(rng)
    if method not in PRODUCT_METHODS:
        raise ValueError(f"method must be one of {PRODUCT_METHODS}, got {method!r}")
    k = len(mixtures)
    if method == "auto":
        method = auto_method(mixtures, exact_limit=exact_limit, max_components=max_components)
        if method == "exact" and k <= 2:
            max_components = max(max_components, 4_000_000)
    infos = [_Info(m) for m in mixtures]
    if method == "importance":
        if k >= 3 and all(f.shared for f in infos):
            try:
                labels = _importance_pairs(infos, n, rng, _check_count(oversample or 2, "oversample"))
                return _result(infos, labels, rng, "importance")
            except FloatingPointError:
                pass
        return _importance(mixtures, n, rng, _check_count(oversample or 4, "oversample"))
    if method == "exact":
        try:
            labels = _exact_labels(mixtures, infos, n, rng, max_components)
        except FloatingPointError:
            labels = _gibbs_sequential(infos, _init_labels(infos, n, rng), 10, rng)
    elif method == "gibbs-sequential":
        labels = _gibbs_sequential(infos, _init_labels(infos, n, rng), _check_count(sweeps or 20, "sweeps"), rng)
    elif method == "gibbs-parallel":
        labels = _gibbs_parallel(infos, _init_labels(infos, n, rng), _check_count(sweeps or 20, "sweeps"), rng)
    else:
        labels = _multiscale(mixtures, infos, n, rng, _check_count(sweeps or 2, "sweeps"), int(full_level_nodes))
    return _result(infos, labels, rng, method)
