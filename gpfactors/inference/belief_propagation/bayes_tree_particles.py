"""Particle cliques of Bayes-tree NBP: importance sampling over a clique's variables.

A clique with a factor that is not linear-Gaussian (or a child whose message is a
particle message) is sampled jointly over its stacked tangent coordinates ``z = [F; S]``.
Its upward target is ``pi(z) = prod_factors f(z) prod_children m_c(s_c)``.

Upward (``ParticleClique.upward``): population Monte Carlo. The first proposal ``q0``
mixes two Gaussians, the *linear part* (linear factors, Gaussian messages, the moments of
particle messages, a weak ridge where nothing constrains a direction) widened 1.5x, and
the Laplace approximation of the whole target (damped Gauss-Newton from the linear
part's mean) widened 2x; each later round proposes from ``0.8 KDE(resampled draws) + 0.2
q0``. Draws are weighted by ``pi(z) rho(s) / q(z)``, where ``rho`` is ``q0``'s
(broad) separator marginal, so the weighted separator draws estimate ``m(s) rho(s)``:
the message to the parent is ``KDE_S(s) / rho(s)`` (``ParticleMessage``), proper or not.

Downward (``ParticleClique.downward``): the clique's joint belief is
``pi(z) p(s) / m(s)`` with ``p`` the separator's belief from the parent. The last
upward draws are re-weighted by ``p(s) / KDE_S(s)``, resampled to ``n_particles`` and
moved by random-walk Metropolis steps on that target, then kept as a variance-preserving
KDE (``JointMixture`` with one shared kernel).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from gpfactors.errors import NumericalError
from gpfactors.factors.base import key_name
from gpfactors.inference.belief_propagation.bayes_tree_gaussian import GaussianMessage, JointMixture, Layout
from gpfactors.inference.kernel_density import (bandwidth_factor, effective_sample_size, floor_covariance,
                                                 systematic_indices, weighted_moments)
from gpfactors.inference.mixture import GaussianMixture

#: draws per population Monte-Carlo round, as a multiple of ``n_particles``
OVERSAMPLE = 4
#: population Monte-Carlo rounds of the upward pass
ROUNDS = 3
#: random-walk Metropolis sweeps of the downward pass
MOVES = 5
#: share of the first proposal kept in every later proposal (defensive mixture)
DEFENSIVE = 0.2
#: the clique KDEs' bandwidth is chosen by leave-one-out likelihood (which keeps separate
#: modes apart) on at most this many of the draws, scaled to their number by Silverman's n^(-1/(d+4))
LOO_DRAWS = 250


@dataclass
class ParticleMessage:
    """A message ``m(s) = KDE(s) / rho(s)`` over ``layout`` (``kde``, ``reference`` GaussianMixtures)."""

    layout: Layout
    kde: GaussianMixture
    reference: GaussianMixture

    def log_potential(self, z: np.ndarray) -> np.ndarray:
        return self.kde.logpdf(z) - self.reference.logpdf(z)

    def moments(self) -> tuple[np.ndarray, np.ndarray]:
        return self.kde.mean(), self.kde.covariance()


class CliqueTarget:
    """``log pi(z)`` of a clique over ``layout``, and its Gauss-Newton terms at one point.

    linear : list of ``(blocks {key: A (m, d)}, b (m,))``, each ``-0.5 ||A z - b||^2``.
    nonlinear : terms with ``keys``, ``log_density({key: (M, d)}) -> (M,)`` and
        ``residual_jacobian({key: (d,)}) -> (r (m,), {key: J (m, d)})`` (tangent offsets).
    messages : ``GaussianMessage`` / ``ParticleMessage`` over subsets of the layout.
    """

    def __init__(self, layout: Layout, linear, nonlinear, messages):
        self.layout, self.linear, self.nonlinear, self.messages = layout, list(linear), list(nonlinear), list(messages)

    def _split(self, z, keys):
        return {k: z[:, self.layout.slice(k)] for k in keys}

    def log_density(self, z: np.ndarray) -> np.ndarray:
        out = np.zeros(z.shape[0])
        for blocks, b in self.linear:
            r = sum(z[:, self.layout.slice(k)] @ A.T for k, A in blocks.items()) - b
            out -= 0.5 * np.einsum("mi,mi->m", r, r)
        for term in self.nonlinear:
            out += term.log_density(self._split(z, term.keys))
        for msg in self.messages:
            out += msg.log_potential(z[:, self.layout.index(msg.layout.keys)])
        return out

    def linear_part(self) -> tuple[np.ndarray, np.ndarray]:
        """Information ``(L (D, D), eta (D,))`` of the linear factors and messages (particle
        messages by their moments)."""
        D = self.layout.size
        info, eta = np.zeros((D, D)), np.zeros(D)
        for blocks, b in self.linear:
            idx = self.layout.index(list(blocks))
            A = np.hstack(list(blocks.values()))
            info[np.ix_(idx, idx)] += A.T @ A
            eta[idx] += A.T @ b
        for msg in self.messages:
            idx = self.layout.index(msg.layout.keys)
            if isinstance(msg, GaussianMessage):
                info[np.ix_(idx, idx)] += msg.info
                eta[idx] += msg.eta
            else:
                mean, cov = msg.moments()
                prec = np.linalg.inv(cov)
                info[np.ix_(idx, idx)] += prec
                eta[idx] += prec @ mean
        return info, eta

    def nonlinear_terms(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Newton ``(J'J (D, D), J'r (D,))`` of the nonlinear terms at ``z: (D,)``."""
        D = self.layout.size
        H, g = np.zeros((D, D)), np.zeros(D)
        for term in self.nonlinear:
            r, jac = term.residual_jacobian({k: z[self.layout.slice(k)] for k in term.keys})
            idx = self.layout.index(list(jac))
            J = np.hstack([jac[k] for k in jac])
            H[np.ix_(idx, idx)] += J.T @ J
            g[idx] += J.T @ r
        return H, g


class ParticleClique:
    """The particles of one clique: ``upward`` then ``downward`` (see the module docstring)."""

    def __init__(self, target: CliqueTarget, frontals: Sequence[int], separator: Sequence[int], n: int,
                 ridge: np.ndarray, max_newton: int):
        self.target = target
        self.layout = target.layout
        self.frontals, self.separator = tuple(frontals), tuple(separator)
        self.n = n
        self.ridge = ridge  # (D, D) weak precision added where the linear part leaves a direction free
        self.max_newton = max_newton
        self.sep_index = self.layout.index(self.separator)
        self.ess_up = self.ess_down = float("nan")
        self.acceptance = float("nan")

    @property
    def name(self) -> str:
        return ", ".join(key_name(k) for k in self.frontals)

    # ---- the first proposal ------------------------------------------------------------
    def _first_proposal(self) -> GaussianMixture:
        info, eta = self.target.linear_part()
        vals = np.linalg.eigvalsh(info) if info.size else np.zeros(0)
        ridge_scale = np.linalg.eigvalsh(self.ridge)
        if vals.size and vals.min() < ridge_scale.min():
            info = info + self.ridge
        cov_lin = _inverse(info, self.name)
        mean_lin = cov_lin @ eta
        parts, weights = [GaussianMixture.gaussian(mean_lin, 1.5**2 * cov_lin)], [1.0]
        lap = self._laplace(mean_lin, info, eta)
        if lap is not None:
            parts.append(GaussianMixture.gaussian(lap[0], 2.0**2 * lap[1]))
            weights.append(1.0)
        return GaussianMixture.combine(parts, np.asarray(weights) / sum(weights))

    def _laplace(self, z, info, eta):
        """Damped Gauss-Newton on ``-log pi`` (linear part plus nonlinear residuals) from ``z``."""
        if not self.target.nonlinear:
            return None
        f = -self.target.log_density(z[None])[0]
        lam = 1e-3
        try:
            for _ in range(max(8, self.max_newton)):
                Hn, gn = self.target.nonlinear_terms(z)
                H = info + Hn
                g = info @ z - eta + gn
                step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), -g)
                z_new = z + step
                f_new = -self.target.log_density(z_new[None])[0]
                if np.isfinite(f_new) and f_new <= f:
                    z, f, lam = z_new, f_new, lam * 0.3
                    if np.linalg.norm(step) < 1e-9 * (1.0 + np.linalg.norm(z)):
                        break
                else:
                    lam *= 10.0
            Hn, _ = self.target.nonlinear_terms(z)
            return z, _inverse(info + Hn, self.name)
        except (np.linalg.LinAlgError, ValueError, RuntimeError, FloatingPointError):
            return None

    # ---- upward -----------------------------------------------------------------------
    def upward(self, rng) -> ParticleMessage | None:
        q0 = self._first_proposal()
        self.reference = None
        if len(self.sep_index):
            idx = self.sep_index
            self.reference = GaussianMixture.gaussian(q0.mean()[idx], q0.covariance()[np.ix_(idx, idx)])
        q = q0
        m = OVERSAMPLE * self.n
        for r in range(ROUNDS):
            z = q.sample(m, rng)
            log_w = self.target.log_density(z) - q.logpdf(z)
            if self.reference is not None:
                log_w = log_w + self.reference.logpdf(z[:, self.sep_index])
            w = _normalized(log_w, self.name)
            if r + 1 < ROUNDS:
                keep = z[systematic_indices(w, self.n, rng)]
                q = GaussianMixture.combine([GaussianMixture.kde(keep), q0], [1.0 - DEFENSIVE, DEFENSIVE])
        self.z, self.log_w = z, np.log(np.maximum(w, 1e-300))
        self.ess_up = effective_sample_size(w)
        if self.reference is None:
            self.kde_sep = None
            return None
        s = z[systematic_indices(w, self.n, rng)][:, self.sep_index]
        self.kde_sep = kde(s)
        return ParticleMessage(Layout(self.separator, self.layout.dims), self.kde_sep, self.reference)

    # ---- downward ---------------------------------------------------------------------
    def _down_log_target(self, z, separator_belief: JointMixture | None):
        out = self.target.log_density(z)
        if separator_belief is not None:
            s = z[:, self.sep_index]
            out = out + separator_belief.logpdf(s) + self.reference.logpdf(s) - self.kde_sep.logpdf(s)
        return out

    def downward(self, separator_belief: JointMixture | None, rng) -> JointMixture:
        log_w = self.log_w
        if separator_belief is not None:
            s = self.z[:, self.sep_index]
            log_w = log_w + separator_belief.logpdf(s) - self.kde_sep.logpdf(s)
        w = _normalized(log_w, self.name)
        self.ess_down = effective_sample_size(w)
        z = self.z[systematic_indices(w, self.n, rng)]
        kernel = kde(z).shared_covariance
        D = z.shape[1]
        # random-walk steps on the scale of the local spread (the KDE kernel), not the global one
        step = np.linalg.cholesky(kernel * (2.38**2 / D) + 1e-12 * np.eye(D) * (1.0 + np.trace(kernel)))
        logt = self._down_log_target(z, separator_belief)
        accepted = 0
        for _ in range(MOVES):
            prop = z + rng.standard_normal(z.shape) @ step.T
            logp = self._down_log_target(prop, separator_belief)
            ok = np.log(rng.random(z.shape[0])) < logp - logt
            ok &= np.isfinite(logp)
            z = np.where(ok[:, None], prop, z)
            logt = np.where(ok, logp, logt)
            accepted += int(ok.sum())
        self.acceptance = accepted / (MOVES * z.shape[0])
        joint = kde(z)
        return JointMixture(self.layout, joint.means, joint.shared_covariance, joint.log_weights, particles=z)


def kde(z: np.ndarray) -> GaussianMixture:
    """Variance-preserving KDE of equally weighted (shuffled) draws ``z: (n, d)``, leave-one-out bandwidth."""
    n, d = z.shape
    m = min(n, LOO_DRAWS)
    cov = floor_covariance(weighted_moments(z)[1], 1e-12)
    h = bandwidth_factor(z[:m], rule="loo", cov=cov) * (m / n) ** (1.0 / (d + 4.0))
    return GaussianMixture.kde(z, bandwidth=h)


def _normalized(log_w: np.ndarray, name: str) -> np.ndarray:
    log_w = np.where(np.isfinite(log_w), log_w, -np.inf)
    if not np.any(np.isfinite(log_w)):
        raise NumericalError(f"clique of {name}: every importance weight is zero")
    return np.exp(log_w - logsumexp(log_w))


def _inverse(info: np.ndarray, name: str) -> np.ndarray:
    try:
        L = np.linalg.cholesky(0.5 * (info + info.T))
    except np.linalg.LinAlgError:
        raise NumericalError(f"clique of {name}: the proposal's precision is not positive definite") from None
    Li = np.linalg.inv(L)
    return Li.T @ Li
