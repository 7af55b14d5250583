"""Particle cliques of Bayes-tree NBP: importance sampling over a clique's variables.

A clique with a factor that is not linear-Gaussian (or a child whose message is a
particle message) is sampled jointly over its stacked tangent coordinates ``z = [F; S]``.
Its upward target is ``pi(z) = prod_factors f(z) prod_children m_c(s_c)``.

Upward (``ParticleClique.upward``): population Monte Carlo. ``q0`` mixes two Gaussians,
the *linear part* (linear factors, Gaussian messages, particle messages by their
information net of their reference, a weak ridge where nothing constrains a direction;
for a Pose key a tighter one, ``bayes_tree.ROTATION_SD`` / ``TRANSLATION_SD``) widened
1.5x, and the Laplace approximation of the whole target (damped Gauss-Newton) widened 2x.
Every round draws half from the Laplace component (widened ``LAPLACE_WIDEN``x, re-centred
at the best draw when that beats its mode) and half from a broad proposal that keeps the
modes the Laplace misses (``q0``, then ``0.8 KDE(resampled draws) + 0.2 q0``). Draws are
weighted by ``pi(z) rho(s) / q(z)``, ``rho`` being ``q0``'s separator marginal, so the
weighted separator draws estimate ``m(s) rho(s)``: the message is ``KDE_S(s) / rho(s)``
(``ParticleMessage``). A Pose key's rotation offset stays below pi (the chart's one cover).

A clique without particle messages whose weighted draws fit its Laplace approximation
(``_laplace_fits``: standardized mean and variances along the directions its terms inform)
is nearly Gaussian: it sends the Laplace's Gaussian message (Schur complement onto the
separator) and takes ``p(s)`` times the Laplace conditional as its joint belief.

Downward otherwise (``ParticleClique.downward``): the clique's joint belief is
``p(s) pi(F | s)``, ``p`` the separator's belief from the parent, drawn ``n_particles``
times. Each draw ``s_i`` starts its frontals at an upward draw chosen with probability
``w_j K(s_i - s_j)``, then Metropolis moves on ``pi(F, s_i)`` alternate independence
proposals from the Laplace conditional with random-walk steps; at a root every variable
moves. The draws are kept as a variance-preserving KDE (``JointMixture``).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from gpfactors.errors import NumericalError
from gpfactors.factors.base import key_name
from gpfactors.inference.belief_propagation.bayes_tree_gaussian import (
    GaussianConditional,
    GaussianMessage,
    JointMixture,
    Layout,
    extend_down,
)
from gpfactors.inference.kernel_density import (
    effective_sample_size,
    floor_covariance,
    systematic_indices,
    weighted_moments,
)
from gpfactors.inference.mixture import GaussianMixture

#: draws per population Monte-Carlo round, as a multiple of ``n_particles``
OVERSAMPLE = 4
#: population Monte-Carlo rounds of the upward pass
ROUNDS = 3
#: random-walk Metropolis sweeps of the downward pass
MOVES = 5
#: an upward effective sample size below this share of the draws warns (RuntimeWarning)
DEGENERATE = 0.01
#: share of the first proposal kept in every later proposal (defensive mixture)
DEFENSIVE = 0.2
#: share of every upward proposal drawn from the clique's Laplace approximation (the rest
#: from the broad proposal, which keeps the modes the Laplace component misses)
LAPLACE_SHARE = 0.5
#: the Laplace component's covariance is this factor squared times the inverse Hessian
LAPLACE_WIDEN = 1.2
#: a clique whose weighted upward draws fit its Laplace approximation (standardized mean
#: below FIT_MEAN, variances within FIT_VAR, along the directions with precision above
#: INFORMED x the ridge) sends the Laplace approximation's Gaussian message and takes
#: its Gaussian joint belief
INFORMED = 100.0
FIT_MEAN = 1.0
FIT_VAR = (0.5, 2.0)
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

    def information(self) -> tuple[np.ndarray, np.ndarray]:
        """Gaussian information ``(L (d, d), eta (d,))`` of the message: the KDE's moments
        less the reference's (``m = KDE / rho``), negative curvature clipped to zero."""
        p_kde, e_kde = _information(*self.moments())
        p_ref, e_ref = _information(self.reference.mean(), self.reference.covariance())
        info = 0.5 * ((p_kde - p_ref) + (p_kde - p_ref).T)
        vals, vecs = np.linalg.eigh(info)
        if vals.min() < 0.0:
            # keep the mean the KDE / rho ratio implies along the kept directions
            mean = np.linalg.lstsq(info, e_kde - e_ref, rcond=1e-12)[0]
            info = (vecs * np.maximum(vals, 0.0)) @ vecs.T
            return info, info @ mean
        return info, e_kde - e_ref


class CliqueTarget:
    """``log pi(z)`` of a clique over ``layout``, and its Gauss-Newton terms at one point.

    linear : list of ``(blocks {key: A (m, d)}, b (m,))``, each ``-0.5 ||A z - b||^2``.
    nonlinear : terms with ``keys``, ``log_density({key: (M, d)}) -> (M,)`` and
        ``residual_jacobian({key: (d,)}) -> (r (m,), {key: J (m, d)})`` (tangent offsets).
    messages : ``GaussianMessage`` / ``ParticleMessage`` over subsets of the layout.
    rotations : key -> indices of its rotation coordinates (Pose keys); ``pi`` is zero where
        one key's rotation offset has norm ``>= pi`` (outside the chart's one cover of the
        poses, where the factors' densities would repeat).
    """

    def __init__(self, layout: Layout, linear, nonlinear, messages, rotations=None):
        self.layout, self.linear, self.nonlinear, self.messages = layout, list(linear), list(nonlinear), list(messages)
        self.rotations = [self.layout.slice(k).start + np.asarray(idx, dtype=int)
                          for k, idx in (rotations or {}).items() if k in layout.keys and len(idx)]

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
        for idx in self.rotations:
            out[np.einsum("mi,mi->m", z[:, idx], z[:, idx]) >= np.pi**2] = -np.inf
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
                prec, e = msg.information()
                info[np.ix_(idx, idx)] += prec
                eta[idx] += e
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
        self.ess_up = float("nan")
        self.distinct = 0
        self.acceptance = float("nan")
        self.lap = None
        self.gaussian = False  # the weighted draws fit the Laplace approximation: Gaussian message and belief

    @property
    def name(self) -> str:
        return ", ".join(key_name(k) for k in self.frontals)

    # ---- the first proposal ------------------------------------------------------------
    def _first_proposal(self) -> tuple[GaussianMixture, tuple | None, tuple]:
        """``q0`` (see the module docstring), the Laplace approximation ``(mode, cov)`` or
        None, and the linear part's ``(info, eta)`` (ridged)."""
        info, eta = self.target.linear_part()
        info = 0.5 * (info + info.T)
        vals, vecs = np.linalg.eigh(info)
        floor = float(np.linalg.eigvalsh(self.ridge).min())
        if vals.min() < floor:  # directions nothing below constrains get the weak ridge
            info = (vecs * np.maximum(vals, 0.0)) @ vecs.T + self.ridge
        cov_lin = _inverse(info, self.name)
        mean_lin = cov_lin @ eta
        parts, weights = [GaussianMixture.gaussian(mean_lin, 1.5**2 * cov_lin)], [1.0]
        lap = self._laplace(mean_lin, info, eta)
        if lap is not None:
            parts.append(GaussianMixture.gaussian(lap[0], 2.0**2 * lap[1]))
            weights.append(1.0)
        return GaussianMixture.combine(parts, np.asarray(weights) / sum(weights)), lap, (info, eta)

    def _laplace(self, z, info, eta):
        """Damped Gauss-Newton on ``-log pi`` (linear part plus nonlinear residuals) from ``z``."""
        if not self.target.nonlinear:  # the linear part (messages by their information) is the whole quadratic
            cov = _inverse(info, self.name)
            return cov @ eta, cov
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
        q0, lap, (info, eta) = self._first_proposal()
        self.reference = None
        if len(self.sep_index):
            idx = self.sep_index
            self.reference = GaussianMixture.gaussian(q0.mean()[idx], q0.covariance()[np.ix_(idx, idx)])
        broad = q0
        m = OVERSAMPLE * self.n
        self.ess_rounds = []
        for r in range(ROUNDS):
            q = broad if lap is None else _Defensive(broad, _laplace_component(lap), 1.0 - LAPLACE_SHARE)
            z = q.sample(m, rng)
            log_t = self.target.log_density(z)
            log_w = log_t - q.logpdf(z)
            if self.reference is not None:
                log_w = log_w + self.reference.logpdf(z[:, self.sep_index])
            w = _normalized(log_w, self.name)
            self.ess_rounds.append(effective_sample_size(w))
            if r + 1 < ROUNDS:
                keep = z[systematic_indices(w, self.n, rng)]
                broad = _Defensive(GaussianMixture.kde(keep), q0)
                if lap is not None:  # re-centre the Laplace component at the best draw when it beats the mode
                    best = int(np.argmax(np.where(np.isfinite(log_t), log_t, -np.inf)))
                    if log_t[best] > self.target.log_density(lap[0][None])[0] + 1e-9:
                        lap = self._laplace(z[best], info, eta) or lap
        self.lap = lap
        self.z, self.log_w = z, np.log(np.maximum(w, 1e-300))
        self.ess_up = effective_sample_size(w)
        if self.ess_up < DEGENERATE * m:
            warnings.warn(f"clique of {self.name}: the upward importance weights are degenerate (effective sample "
                          f"size {self.ess_up:.1f} of {m} draws); for a nearly Gaussian clique (a pose graph with "
                          "small noise) NBPOptions(clique_mode='laplace') linearizes at the MAP", RuntimeWarning,
                          stacklevel=2)
        # a particle message's non-Gaussian shape can hide behind Gaussian moments: only a
        # clique whose messages are all Gaussian may fit its Laplace approximation
        self.gaussian = (lap is not None and not any(isinstance(m, ParticleMessage) for m in self.target.messages)
                         and self._laplace_fits(z, w, lap))
        if self.gaussian and self.reference is None:
            try:
                np.linalg.cholesky(self._true_hessian(lap[0])[0])
            except np.linalg.LinAlgError:  # an improper direction at a root: keep the particles
                self.gaussian = False
        if self.reference is None:
            self.kde_sep = None
            return None
        s = z[systematic_indices(w, self.n, rng)][:, self.sep_index]
        self.kde_sep = kde(s)
        if self.gaussian:
            return self._laplace_message(lap)
        return ParticleMessage(Layout(self.separator, self.layout.dims), self.kde_sep, self.reference)

    def _true_hessian(self, mode: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Newton ``(H (D, D), grad (D,))`` of ``-log pi`` at ``mode`` (no ridge)."""
        info, eta = self.target.linear_part()
        Hn, gn = self.target.nonlinear_terms(mode)
        return 0.5 * ((info + Hn) + (info + Hn).T), info @ mode - eta + gn

    def _laplace_fits(self, z: np.ndarray, w: np.ndarray, lap) -> bool:
        """Whether the weighted draws ``z, w`` look like the Laplace Gaussian along every
        direction the clique's own terms inform (precision above ``INFORMED`` x the ridge's):
        standardized mean below ``FIT_MEAN``, variances within ``FIT_VAR``."""
        H, _ = self._true_hessian(lap[0])
        vals, vecs = np.linalg.eigh(H)
        keep = vals > INFORMED * float(np.linalg.eigvalsh(self.ridge).min())
        if not keep.any():
            return False
        u = (z - lap[0]) @ (vecs[:, keep] * np.sqrt(vals[keep]))
        mean, cov = weighted_moments(u, w)
        var = np.linalg.eigvalsh(cov)
        return bool(np.abs(mean).max() < FIT_MEAN and FIT_VAR[0] < var.min() and var.max() < FIT_VAR[1])

    def _laplace_conditional(self) -> GaussianConditional:
        """``p(F | S)`` of the Laplace approximation (at a root, the joint Gaussian)."""
        mode = self.lap[0]
        H, grad = self._true_hessian(mode)
        eta = H @ mode - grad
        f, sidx = self.layout.index(self.frontals), self.sep_index
        cov = _inverse(H[np.ix_(f, f)], self.name)
        gain = -cov @ H[np.ix_(f, sidx)] if len(sidx) else np.zeros((len(f), 0))
        return GaussianConditional(gain, cov @ eta[f], cov)

    def _laplace_message(self, lap) -> GaussianMessage:
        """The Gaussian message of the clique's Laplace approximation: the Schur complement of
        ``-log pi``'s Gauss-Newton quadratic at the mode onto the separator."""
        mode = lap[0]
        H, grad = self._true_hessian(mode)
        eta = H @ mode - grad
        f, sidx = self.layout.index(self.frontals), self.sep_index
        H_ff = H[np.ix_(f, f)]
        H_ff = H_ff + 1e-12 * np.trace(H_ff) / max(len(f), 1) * np.eye(len(f))
        H_sf = H[np.ix_(sidx, f)]
        K = np.linalg.solve(H_ff, H_sf.T).T
        info = H[np.ix_(sidx, sidx)] - K @ H_sf.T
        return GaussianMessage(Layout(self.separator, self.layout.dims), 0.5 * (info + info.T), eta[sidx] - K @ eta[f])

    # ---- downward ---------------------------------------------------------------------
    def downward(self, separator_belief: JointMixture | None, rng) -> JointMixture:
        """The clique's joint belief: ``s ~ p(S)`` from the parent, then ``F | s`` by Metropolis
        on ``pi(F, s)`` started from upward draws near ``s`` (at a root: every variable moves)."""
        if self.gaussian:
            return extend_down(self.layout, self._laplace_conditional(), separator_belief)
        w = np.exp(self.log_w - logsumexp(self.log_w))
        if separator_belief is None:
            start = systematic_indices(w, self.n, rng)
            z = self.z[start].copy()
            moving = np.arange(self.layout.size)
        else:
            s = separator_belief.sample(self.n, rng)
            start = self._near(s, w, rng)
            z = self.z[start].copy()
            z[:, self.sep_index] = s
            moving = self.layout.index(self.frontals)
        self.distinct = int(np.unique(start).size)
        kernel = kde(self.z[systematic_indices(w, self.n, rng)][:, moving]).shared_covariance
        d = moving.size
        # random-walk steps on the scale of the local spread (the KDE kernel), not the global one
        step = np.linalg.cholesky(kernel * (2.38**2 / d) + 1e-12 * np.eye(d) * (1.0 + np.trace(kernel)))
        logt = self.target.log_density(z)
        indep = self._conditional_laplace(moving)
        accepted = 0
        for move in range(MOVES):
            prop = z.copy()
            log_ratio = np.zeros(z.shape[0])
            if indep is not None and move % 2 == 0:
                # independence Metropolis-Hastings from the Laplace conditional of the moving block
                prop[:, moving] = indep.sample(z, rng)
                log_ratio = indep.logpdf(z, z[:, moving]) - indep.logpdf(prop, prop[:, moving])
            else:
                prop[:, moving] += rng.standard_normal((z.shape[0], d)) @ step.T
            logp = self.target.log_density(prop)
            ok = (np.log(rng.random(z.shape[0])) < logp - logt + log_ratio) & np.isfinite(logp)
            z = np.where(ok[:, None], prop, z)
            logt = np.where(ok, logp, logt)
            accepted += int(ok.sum())
        self.acceptance = accepted / (MOVES * z.shape[0])
        joint = kde(z)
        return JointMixture(self.layout, joint.means, joint.shared_covariance, joint.log_weights, particles=z)

    def _conditional_laplace(self, moving: np.ndarray) -> "_Conditional | None":
        """The Laplace approximation's Gaussian of the ``moving`` coordinates given the rest
        (widened ``LAPLACE_WIDEN``x), or None without a Laplace approximation."""
        if self.lap is None:
            return None
        mode, cov = self.lap
        rest = np.setdiff1d(np.arange(self.layout.size), moving)
        c_mm = cov[np.ix_(moving, moving)]
        if rest.size:
            c_mr, c_rr = cov[np.ix_(moving, rest)], cov[np.ix_(rest, rest)]
            gain = np.linalg.solve(c_rr, c_mr.T).T
            c_mm = c_mm - gain @ c_mr.T
        else:
            gain = np.zeros((moving.size, 0))
        return _Conditional(mode, moving, rest, gain, LAPLACE_WIDEN**2 * 0.5 * (c_mm + c_mm.T))

    def _near(self, s: np.ndarray, w: np.ndarray, rng) -> np.ndarray:
        """For each separator draw ``s_i``, an upward draw j with probability ``w_j K(s_i - s_j)``
        (``K`` the separator KDE's kernel): ``(n,)`` indices."""
        Linv = np.linalg.inv(np.linalg.cholesky(self.kde_sep.shared_covariance))
        a = s @ Linv.T
        b = self.z[:, self.sep_index] @ Linv.T
        d2 = np.maximum((a**2).sum(1)[:, None] + (b**2).sum(1)[None, :] - 2.0 * a @ b.T, 0.0)
        with np.errstate(divide="ignore"):
            logits = np.log(w)[None, :] - 0.5 * d2
        gumbel = -np.log(-np.log(rng.random(logits.shape)))
        return np.argmax(logits + gumbel, axis=1)


class _Conditional:
    """A Gaussian of ``z[:, moving]`` given ``z[:, rest]``: mean ``mode_m + gain (z_r - mode_r)``, covariance ``cov``."""

    def __init__(self, mode, moving, rest, gain, cov):
        self.mode, self.moving, self.rest, self.gain = mode, moving, rest, gain
        self.chol = np.linalg.cholesky(cov + 1e-300 * np.eye(len(moving)))
        self.log_norm = -np.log(np.diag(self.chol)).sum() - 0.5 * len(moving) * np.log(2.0 * np.pi)

    def _mean(self, z):
        return self.mode[self.moving] + (z[:, self.rest] - self.mode[self.rest]) @ self.gain.T

    def sample(self, z, rng) -> np.ndarray:
        return self._mean(z) + rng.standard_normal((z.shape[0], len(self.moving))) @ self.chol.T

    def logpdf(self, z, x) -> np.ndarray:
        u = np.linalg.solve(self.chol, (x - self._mean(z)).T)
        return self.log_norm - 0.5 * (u**2).sum(0)


class _Defensive:
    """``(1 - share) main + share fallback`` (``share`` default ``DEFENSIVE``): two mixtures
    kept apart (each evaluated with its own shared or per-component kernels)."""

    def __init__(self, main, fallback, share: float = DEFENSIVE):
        self.main, self.fallback, self.share = main, fallback, float(share)

    def sample(self, m: int, rng) -> np.ndarray:
        k = int(rng.binomial(m, self.share))
        return rng.permutation(np.vstack([self.main.sample(m - k, rng), self.fallback.sample(max(k, 1), rng)[:k]]))

    def logpdf(self, z: np.ndarray) -> np.ndarray:
        return np.logaddexp(np.log1p(-self.share) + self.main.logpdf(z), np.log(self.share) + self.fallback.logpdf(z))


def _laplace_component(lap: tuple[np.ndarray, np.ndarray]) -> GaussianMixture:
    """The Laplace approximation ``(mode, cov)`` widened ``LAPLACE_WIDEN``x."""
    return GaussianMixture.gaussian(lap[0], LAPLACE_WIDEN**2 * lap[1])


def kde(z: np.ndarray) -> GaussianMixture:
    """Variance-preserving KDE of equally weighted (shuffled) draws ``z: (n, d)``, leave-one-out bandwidth."""
    n, d = z.shape
    # repeated rows (resampled draws, rejected moves) carry no new information and would
    # drive the leave-one-out bandwidth to zero: it is chosen on the distinct rows
    _, first = np.unique(z, axis=0, return_index=True)
    distinct = z[np.sort(first)]
    u = distinct.shape[0]
    cov = floor_covariance(weighted_moments(z)[1], 1e-12)
    if u < 2:
        return GaussianMixture.kde(z, bandwidth=1.0)
    m = min(u, LOO_DRAWS)
    h = _loo_factor(distinct[:m], cov) * (m / u) ** (1.0 / (d + 4.0))
    return GaussianMixture.kde(z, bandwidth=h)


def _loo_factor(x: np.ndarray, cov: np.ndarray) -> float:
    """The relative bandwidth h maximizing the leave-one-out log likelihood of equally
    weighted ``x: (m, d)`` (kernel ``h^2 cov``): a grid over log h in [log 0.02, log 2],
    then golden-section refinement."""
    d = x.shape[1]
    z = np.linalg.solve(np.linalg.cholesky(cov), x.T).T
    sq = (z**2).sum(1)
    dist = np.maximum(sq[:, None] + sq[None, :] - 2.0 * z @ z.T, 0.0)
    np.fill_diagonal(dist, np.inf)
    nearest = dist.min(1)

    def score(log_h: float) -> float:
        h2 = np.exp(2.0 * log_h)
        top = -0.5 * nearest / h2
        s = np.exp(-0.5 * dist / h2 - top[:, None]).sum(1)
        return float(np.mean(top + np.log(s)) - d * log_h)

    grid = np.linspace(np.log(0.02), np.log(2.0), 25)
    i = int(np.argmax([score(g) for g in grid]))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    phi = (np.sqrt(5.0) - 1.0) / 2.0
    for _ in range(20):
        a, b = hi - phi * (hi - lo), lo + phi * (hi - lo)
        if score(a) > score(b):
            hi = b
        else:
            lo = a
    return float(np.exp(0.5 * (lo + hi)))


def _normalized(log_w: np.ndarray, name: str) -> np.ndarray:
    log_w = np.where(np.isfinite(log_w), log_w, -np.inf)
    if not np.any(np.isfinite(log_w)):
        raise NumericalError(f"clique of {name}: every importance weight is zero")
    return np.exp(log_w - logsumexp(log_w))


def _information(mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(cov^-1, cov^-1 mean)``, tiny eigenvalues floored."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    vals = np.maximum(vals, 1e-12 * max(float(vals.max()), 1e-300))
    prec = (vecs / vals) @ vecs.T
    return prec, prec @ mean


def _inverse(info: np.ndarray, name: str) -> np.ndarray:
    try:
        L = np.linalg.cholesky(0.5 * (info + info.T))
    except np.linalg.LinAlgError:
        raise NumericalError(f"clique of {name}: the proposal's precision is not positive definite") from None
    Li = np.linalg.inv(L)
    return Li.T @ Li
