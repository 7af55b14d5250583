"""Gaussian algebra of Bayes-tree NBP: information-form messages, clique conditionals and
joint mixtures over clique variables.

Coordinates are the tangent offsets ``delta`` of every key at its linearization point
(for a vector key ``x = x0 + delta``). A linear-Gaussian factor contributes
``-0.5 ||A delta - b||^2`` (``A``, ``b`` whitened from ``factor.linearize``), i.e.
information ``A'A`` and ``A'b``.

- Upward, a Gaussian clique with information ``(L, eta)`` over ``[frontals F;
  separator S]`` factors into the conditional ``p(F | S) = N(K s + c, L_FF^-1)``,
  ``K = -L_FF^-1 L_FS``, ``c = L_FF^-1 eta_F``, and the message to its parent, the
  Schur complement ``(L_SS + L_SF K, eta_S - L_SF c)``.
- Downward, the separator's joint belief ``sum_i w_i N(m_i, P_i)`` (one component on a
  Gaussian tree, many under a particle clique) gives the clique's joint belief
  ``sum_i w_i N([K m_i + c; m_i], [[K P_i K' + L_FF^-1, K P_i], [P_i K', P_i]])``: exact.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from gpfactors.factors.base import key_name


class ImproperPosteriorError(ValueError):
    """A Gaussian clique whose frontal keys no prior, evidence or chain of factors fixes."""


class Layout:
    """Where each key's block lies in a stacked vector: ``keys`` in order, ``dims`` per key."""

    def __init__(self, keys: Sequence[int], dims: Mapping[int, int]):
        self.keys = tuple(int(k) for k in keys)
        self.dims = {k: int(dims[k]) for k in self.keys}
        self.offsets = {}
        pos = 0
        for k in self.keys:
            self.offsets[k] = pos
            pos += self.dims[k]
        self.size = pos

    def slice(self, key: int) -> slice:
        o = self.offsets[key]
        return slice(o, o + self.dims[key])

    def index(self, keys: Sequence[int]) -> np.ndarray:
        """Positions ``(sum of dims,)`` of ``keys``' blocks, in the order given."""
        if not keys:
            return np.zeros(0, dtype=int)
        return np.concatenate([np.arange(self.offsets[k], self.offsets[k] + self.dims[k]) for k in keys])


@dataclass
class GaussianMessage:
    """An information-form message ``exp(-0.5 s' L s + eta' s)`` over ``layout`` (may be rank-deficient)."""

    layout: Layout
    info: np.ndarray  # (D, D)
    eta: np.ndarray  # (D,)

    def log_potential(self, z: np.ndarray) -> np.ndarray:
        """``-0.5 s' L s + eta' s`` at ``z: (M, D)``: ``(M,)``."""
        return -0.5 * np.einsum("md,de,me->m", z, self.info, z) + z @ self.eta


@dataclass
class GaussianConditional:
    """``p(F | S) = N(gain s + offset, cov)`` of a Gaussian clique (``gain`` is ``(dF, dS)``)."""

    gain: np.ndarray
    offset: np.ndarray
    cov: np.ndarray


class JointMixture:
    """A Gaussian mixture over the stacked variables of ``layout``: the joint belief of a clique.

    means : (N, D); covs : (D, D) shared or (N, D, D); log_weights : (N,) normalized.
    """

    def __init__(self, layout: Layout, means: np.ndarray, covs: np.ndarray, log_weights: np.ndarray | None = None,
                 particles: np.ndarray | None = None):
        self.layout = layout
        self.particles = particles  # (n, D) equally weighted draws the mixture is a KDE of, if it is one
        self.means = np.asarray(means, dtype=np.float64)
        self.covs = np.asarray(covs, dtype=np.float64)
        n = self.means.shape[0]
        lw = np.full(n, -np.log(n)) if log_weights is None else np.asarray(log_weights, dtype=np.float64)
        self.log_weights = lw - np.logaddexp.reduce(lw)

    @property
    def shared(self) -> bool:
        return self.covs.ndim == 2

    def marginal(self, keys: Sequence[int]) -> JointMixture:
        """The mixture's marginal over ``keys`` (each a key of the layout)."""
        idx = self.layout.index(keys)
        covs = self.covs[np.ix_(idx, idx)] if self.shared else self.covs[:, idx][:, :, idx]
        return JointMixture(Layout(keys, self.layout.dims), self.means[:, idx], covs, self.log_weights,
                            None if self.particles is None else self.particles[:, idx])

    def sample(self, n: int, rng) -> np.ndarray:
        """``n`` draws ``(n, D)``: the particles themselves when the mixture is their KDE and
        holds ``n`` of them, else draws from the mixture."""
        if self.particles is not None and self.particles.shape[0] == n:
            return rng.permutation(self.particles)
        from gpfactors.inference.mixture import GaussianMixture

        return GaussianMixture(self.means, self.covs, log_weights=self.log_weights).sample(n, rng)

    def logpdf(self, z: np.ndarray) -> np.ndarray:
        """Log density at ``z: (M, D)``: ``(M,)`` (chunked over points)."""
        from gpfactors.inference.mixture import GaussianMixture

        return GaussianMixture(self.means, self.covs, log_weights=self.log_weights).logpdf(z)


def add_factor_information(layout: Layout, info: np.ndarray, eta: np.ndarray, blocks: Mapping[int, np.ndarray],
                           b: np.ndarray) -> None:
    """Add ``-0.5 ||sum_k A_k delta_k - b||^2`` (``blocks[k] = A_k: (m, d_k)``) to ``(info, eta)`` in place."""
    keys = list(blocks)
    idx = layout.index(keys)
    A = np.hstack([blocks[k] for k in keys])
    info[np.ix_(idx, idx)] += A.T @ A
    eta[idx] += A.T @ b


def add_message_information(layout: Layout, info: np.ndarray, eta: np.ndarray, msg: GaussianMessage) -> None:
    """Add a Gaussian message over some of ``layout``'s keys to ``(info, eta)`` in place."""
    idx = layout.index(msg.layout.keys)
    info[np.ix_(idx, idx)] += msg.info
    eta[idx] += msg.eta


def eliminate(layout: Layout, frontals: Sequence[int], separator: Sequence[int], info: np.ndarray,
              eta: np.ndarray) -> tuple[GaussianConditional, GaussianMessage | None]:
    """Split a Gaussian clique into ``p(F | S)`` and its message over S (None at a root).

    ``ImproperPosteriorError`` (a ValueError) naming the frontal keys when ``L_FF`` is not
    positive definite: the
    posterior of those keys is improper (no prior, evidence or chain of factors fixes
    every direction of them).
    """
    fi, si = layout.index(frontals), layout.index(separator)
    L_ff = info[np.ix_(fi, fi)]
    try:
        chol = cho_factor(0.5 * (L_ff + L_ff.T), lower=True)
        if not np.all(np.diag(chol[0]) > 1e-12 * max(1.0, float(np.abs(np.diag(L_ff)).max()))):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        names = ", ".join(key_name(k) for k in frontals)
        raise ImproperPosteriorError(f"the posterior of {names} is improper: no prior, evidence or chain of factors fixes "
                         "every direction of it (add a prior factor)") from None
    cov = cho_solve(chol, np.eye(len(fi)))
    cov = 0.5 * (cov + cov.T)
    offset = cho_solve(chol, eta[fi])
    if len(si) == 0:
        return GaussianConditional(np.zeros((len(fi), 0)), offset, cov), None
    L_fs = info[np.ix_(fi, si)]
    gain = -cho_solve(chol, L_fs)
    L_ss = info[np.ix_(si, si)]
    msg_info = L_ss + L_fs.T @ gain
    msg_info = 0.5 * (msg_info + msg_info.T)
    msg_eta = eta[si] - L_fs.T @ offset
    return GaussianConditional(gain, offset, cov), GaussianMessage(Layout(separator, layout.dims), msg_info, msg_eta)


def extend_down(layout: Layout, cond: GaussianConditional, separator_belief: JointMixture | None) -> JointMixture:
    """The clique's joint belief over ``layout`` (frontals then separator) from ``p(F | S)`` and
    the separator's belief (None at a root)."""
    if separator_belief is None:
        return JointMixture(layout, cond.offset[None, :], cond.cov)
    K = cond.gain
    m_s = separator_belief.means
    m_f = m_s @ K.T + cond.offset
    means = np.hstack([m_f, m_s])
    P = separator_belief.covs
    if separator_belief.shared:
        KP = K @ P
        covs = np.block([[KP @ K.T + cond.cov, KP], [KP.T, P]])
    else:
        KP = np.einsum("fs,nst->nft", K, P)
        top_left = np.einsum("nft,gt->nfg", KP, K) + cond.cov
        covs = np.concatenate([np.concatenate([top_left, KP], axis=2),
                               np.concatenate([np.swapaxes(KP, 1, 2), P], axis=2)], axis=1)
    covs = 0.5 * (covs + np.swapaxes(covs, -1, -2))
    return JointMixture(layout, means, covs, separator_belief.log_weights)
