"""Messages of nonparametric belief propagation through arbitrary gtsam factors.

Every factor of the graph is seen through a ``FactorView``: a batched residual
``r: (S, m)`` (whitened, ``error = 0.5 ||r||^2``) with Jacobians for its free keys, and,
where it is a conditional density of a key, ``sample``. Our ``BatchedFactor`` s give
that directly; any other gtsam factor goes through ``linearize`` (one particle at a
time), except that a factor found *linear* at setup (Jacobians constant, error equal
to the squared whitened residual -- gtsam's ``PriorFactorVector``, ``BetweenFactorVector``
with Gaussian noise) is evaluated vectorized from its cached ``A`` and ``b``.

Factor-to-variable messages (``factor_message``), given S draws of the factor's other
free keys from their variable-to-factor messages:

(a) ``"sample"``: where the factor is a conditional density of the target, draw the
    target from it and form a kernel density estimate (a GP forward model samples its
    predictive distribution);
(b) ``"laplace"``: otherwise, for each draw u_s, the factor's linearization in the
    target (Gauss-Newton to the conditional mode ``x*_s``, Hessian ``H_s = J^T J``)
    gives the proposal ``N(x*_s, H_s^-1)``; the message is the mixture of these
    Gaussians, each weighted by its Laplace evidence ``exp(-error(x*_s)) |H_s|^-1/2``
    times the importance ratio ``exp(-error(y_s)) / exp(-error_lin(y_s))`` at a draw
    ``y_s`` from the proposal -- ``exp(-error) / proposal`` up to the proposal's
    normalizer, Rao-Blackwellized over y. For linear-Gaussian factors this is exact.

``mode="auto"`` (the default of ``nbp``): linear factors with one other free key get
the exact message (``linear_message``: the source mixture pushed through the factor,
no Monte-Carlo error); other linear factors (b), which is exact per draw; nonlinear
factors that are conditional densities of the target (a), one batched ``sample`` call;
the rest (b). Where the residual is affine in the target (a GP dynamics factor towards
its output) (b) needs a single Newton step and gives each draw's conditional Gaussian
-- the GP's predictive mean and variance -- exactly (``mode="laplace"``).

Unary factors and observed variables are evidence (``apply_evidence``): each component
of a product of incoming messages is updated by the Laplace approximation of
``component x evidence`` (exact Kalman update for linear evidence), with an
importance-sampling correction for nonlinear evidence.

Weights use each factor's *density* (``FactorView.log_density``): ``-error`` for most
factors, plus the Gaussian normaliser ``-0.5 log det(2 pi V(z))`` for the GP factors
(``log_density``, ``residual_and_log_normalizer``), which are conditional densities whose
gtsam error leaves that input-dependent term out. So the linearization messages (b) and
nonlinear evidence agree with the ``sample`` messages (a), which draw from the normalised
predictive. Gauss-Newton itself still minimises ``error`` (a proposal; the weights
correct it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import gtsam
import numpy as np

from gpfactors.factors.base import BatchedFactor, key_name
from gpfactors.inference.mixture import GaussianMixture, bandwidth_factor, logsumexp

_LOG_2PI = np.log(2.0 * np.pi)
MESSAGE_MODES = ("auto", "sample", "laplace")  # "auto" adds exact linear messages


class FactorView:
    """Batched access to one graph factor, observed (evidence) keys clamped.

    Parameters
    ----------
    factor : gtsam.NonlinearFactor
    index : int
        Position of the factor in the graph (for messages).
    dims : mapping key -> int
        Dimension of every key of the factor.
    evidence : mapping key -> (dim,) array
        Observed keys and their values.
    point : mapping key -> (dim,) array
        A value for every key of the factor (the initial estimate), used for the
        linearity probe and the generic path.
    """

    def __init__(self, factor, index: int, dims: Mapping[int, int], evidence: Mapping[int, np.ndarray],
                 point: Mapping[int, np.ndarray]):
        self.factor = factor
        self.index = int(index)
        self.keys: list[int] = [int(k) for k in factor.keys()]
        self.dims = {k: int(dims[k]) for k in self.keys}
        self.free: list[int] = [k for k in self.keys if k not in evidence]
        self.evidence = {k: np.asarray(evidence[k], dtype=np.float64) for k in self.keys if k in evidence}
        self.batched = isinstance(factor, BatchedFactor)
        # a conditional density with an input-dependent normaliser (the GP factors)
        self.has_density = self.batched and hasattr(factor, "residual_and_log_normalizer")
        if self.batched:
            self.sample_targets = tuple(k for k in factor.sample_targets if k in self.free)
        else:
            self.sample_targets = ()
        names = ", ".join(key_name(k) for k in self.keys)
        self.name = f"factor {index} ({type(factor).__name__} on {names})"
        self._values = gtsam.Values()
        for k in self.keys:
            self._values.insert(k, np.asarray(point[k], dtype=np.float64))
        self._linear_cache = None
        self._point = {k: np.asarray(point[k], dtype=np.float64) for k in self.keys}
        self.linear = self._probe_linear(point)
        self._linear_in: dict[int, bool] = {}

    def affine(self) -> tuple[dict[int, np.ndarray], np.ndarray]:
        """For a linear factor: ``r = sum_k A_k x_k + c`` over its free keys (evidence folded
        into ``c``); returns ``({key: A_k (m, dim)}, c (m,))``."""
        if not self.linear:
            raise ValueError(f"{self.name} is not linear")
        if getattr(self, "_affine", None) is None:
            x0 = {k: self._point[k][None, :] for k in self.free}
            r0, jac = self.residual(x0, jacobians=True)
            blocks = {k: np.array(jac[k][0]) for k in self.free}
            c = r0[0] - sum(blocks[k] @ x0[k][0] for k in self.free)
            self._affine = (blocks, c)
        return self._affine

    def linear_in(self, key: int) -> bool:
        """True when the residual is affine in ``key`` with the other keys held fixed
        (a GP dynamics factor in its target, for instance); probed once per key."""
        if self.linear:
            return True
        if key not in self._linear_in:
            probe = np.random.default_rng(104729)
            base = {k: self._point[k][None, :] for k in self.free}
            x0 = base[key]
            x1 = x0 + probe.standard_normal(x0.shape) * (1.0 + np.abs(x0))
            try:
                r0, j0 = self.residual(base, jacobians=True)
                r1, j1 = self.residual({**base, key: x1}, jacobians=True)
            except (ValueError, RuntimeError, FloatingPointError):
                self._linear_in[key] = False
                return False
            pred = r0 + np.einsum("smd,sd->sm", j0[key], x1 - x0)
            self._linear_in[key] = bool(np.allclose(j0[key], j1[key], rtol=1e-9, atol=1e-12)
                                        and np.allclose(pred, r1, rtol=1e-9, atol=1e-9))
        return self._linear_in[key]

    # ---- evaluation -------------------------------------------------------------------
    def _full_batch(self, batch: Mapping[int, np.ndarray]) -> dict[int, np.ndarray]:
        s = next(iter(batch.values())).shape[0] if batch else 1
        out = {k: batch[k] for k in self.free if k in batch}
        for k, v in self.evidence.items():
            out[k] = np.broadcast_to(v, (s, v.shape[0]))
        return out

    def residual(self, batch: Mapping[int, np.ndarray], jacobians: bool = False, proposal: bool = False):
        """Whitened residual ``r: (S, m)`` and, if asked, ``{free key: (S, m, dim)}``.

        ``batch`` maps every free key to ``(S, dim)``. ``proposal=True`` (with
        ``jacobians``) lets a factor that has ``proposal_residual`` (a GP factor) return
        cheaper approximate Jacobians, for importance-corrected proposals only.
        """
        full = self._full_batch(batch)
        if self.batched:
            if jacobians and proposal and hasattr(self.factor, "proposal_residual"):
                r, jac = self.factor.proposal_residual(full)
            else:
                r, jac = self.factor.residual(full, jacobians=jacobians)
            if not jacobians:
                return np.asarray(r), None
            blocks = dict(zip(self.factor.key_list, jac))
            return np.asarray(r), {k: np.asarray(blocks[k]) for k in self.free}
        if self._linear_cache is not None:
            blocks, offset = self._linear_cache
            r = offset + sum(full[k] @ blocks[k].T for k in self.keys)
            if not jacobians:
                return r, None
            s = r.shape[0]
            return r, {k: np.broadcast_to(blocks[k], (s, *blocks[k].shape)) for k in self.free}
        return self._generic(full, jacobians)

    def _generic(self, full, jacobians):
        s = next(iter(full.values())).shape[0]
        rs, js = [], {k: [] for k in self.free}
        vals = self._values
        for i in range(s):
            for k in self.free:
                vals.update(k, full[k][i])
            A, b = self.factor.linearize(vals).jacobian()
            rs.append(-b)
            if jacobians:
                col = 0
                for k in self.keys:
                    d = self.dims[k]
                    if k in js:
                        js[k].append(A[:, col:col + d])
                    col += d
        r = np.array(rs)
        if not jacobians:
            return r, None
        return r, {k: np.array(v) for k, v in js.items()}

    def log_potential(self, batch: Mapping[int, np.ndarray]) -> np.ndarray:
        """``-error`` per particle: ``(S,)``."""
        if not self.batched and self._linear_cache is None:
            full = self._full_batch(batch)
            s = next(iter(full.values())).shape[0]
            out = np.empty(s)
            for i in range(s):
                for k in self.free:
                    self._values.update(k, full[k][i])
                out[i] = -self.factor.error(self._values)
            return out
        r, _ = self.residual(batch)
        return -0.5 * np.einsum("sm,sm->s", r, r)

    def energy_and_normalizer(self, batch: Mapping[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
        """``error: (S,)`` and, for a factor with a density (``has_density``), its log
        normaliser ``(S,)`` (else None), from one evaluation."""
        if self.has_density:
            r, norm = self.factor.residual_and_log_normalizer(self._full_batch(batch))
            return 0.5 * np.einsum("sm,sm->s", r, r), norm
        return -self.log_potential(batch), None

    def log_density(self, batch: Mapping[int, np.ndarray]) -> np.ndarray:
        """What NBP weights with: ``log_potential`` plus the factor's log normaliser where it
        is a conditional density with one (GP factors), ``(S,)``."""
        e, norm = self.energy_and_normalizer(batch)
        return -e if norm is None else norm - e

    def sample(self, target: int, batch: Mapping[int, np.ndarray], rng: np.random.Generator) -> np.ndarray:
        """Draw the target given the other keys (factor must list it in sample_targets)."""
        full = self._full_batch(batch)
        full.pop(target, None)
        return np.asarray(self.factor.sample(target, full, rng), dtype=np.float64)

    # ---- setup --------------------------------------------------------------------------
    def _probe_linear(self, point) -> bool:
        """True when the factor is exactly linear-Gaussian in its free keys."""
        if not self.free:
            return True
        probe = np.random.default_rng(7919)
        x0 = {k: np.asarray(point[k], dtype=np.float64)[None, :] for k in self.free}
        x1 = {k: v + probe.standard_normal(v.shape) * (1.0 + np.abs(v)) for k, v in x0.items()}
        if self.batched:
            r0, j0 = self.residual(x0, jacobians=True)
            r1, j1 = self.residual(x1, jacobians=True)
            if not (np.all(np.isfinite(r0)) and np.all(np.isfinite(r1))):
                return False
            same_j = all(np.allclose(j0[k], j1[k], rtol=1e-9, atol=1e-12) for k in self.free)
            pred = r0 + sum(np.einsum("smd,sd->sm", j0[k], x1[k] - x0[k]) for k in self.free)
            return bool(same_j and np.allclose(pred, r1, rtol=1e-9, atol=1e-9))
        try:
            r0, j0 = self._generic(self._full_batch(x0), True)
            r1, j1 = self._generic(self._full_batch(x1), True)
        except RuntimeError:
            return False
        same_j = all(np.allclose(j0[k], j1[k], rtol=1e-9, atol=1e-12) for k in self.free)
        pred = r0 + sum(np.einsum("smd,sd->sm", j0[k], x1[k] - x0[k]) for k in self.free)
        for k in self.free:
            self._values.update(k, x1[k][0])
        err1 = self.factor.error(self._values)
        linear = bool(same_j and np.allclose(pred, r1, rtol=1e-9, atol=1e-9)
                      and np.isclose(err1, 0.5 * float(r1[0] @ r1[0]), rtol=1e-9, atol=1e-12))
        if linear:
            # r(x) = sum_k A_k x_k + offset over all keys (evidence included)
            full0 = self._full_batch(x0)
            A, b = self._whitened_jacobian(full0)
            blocks, col = {}, 0
            for k in self.keys:
                d = self.dims[k]
                blocks[k] = A[:, col:col + d]
                col += d
            offset = -b - sum(blocks[k] @ full0[k][0] for k in self.keys)
            self._linear_cache = (blocks, offset)
        return linear

    def _whitened_jacobian(self, full):
        for k in self.free:
            self._values.update(k, full[k][0])
        A, b = self.factor.linearize(self._values).jacobian()
        return A, b


# ---- Gauss-Newton / Laplace in one variable ----------------------------------------------
def _energy(views, target, x, others) -> np.ndarray:
    e = np.zeros(x.shape[0])
    for v in views:
        batch = {k: others[k] for k in v.free if k != target}
        batch[target] = x
        e -= v.log_potential(batch)
    return e


def _energy_and_normalizer(views, target, x, others) -> tuple[np.ndarray, np.ndarray]:
    """Summed ``error`` and summed log normalisers (0 for factors without one): ``(S,)`` each."""
    e, norm = np.zeros(x.shape[0]), np.zeros(x.shape[0])
    for v in views:
        batch = {k: others[k] for k in v.free if k != target}
        batch[target] = x
        ev, nv = v.energy_and_normalizer(batch)
        e += ev
        if nv is not None:
            norm += nv
    return e, norm


def _gn_terms(views, target, x, others, proposal=False):
    s, d = x.shape
    H = np.zeros((s, d, d))
    g = np.zeros((s, d))
    e = np.zeros(s)
    for v in views:
        batch = {k: others[k] for k in v.free if k != target}
        batch[target] = x
        r, jac = v.residual(batch, jacobians=True, proposal=proposal)
        JT = np.swapaxes(jac[target], 1, 2)  # (S, d, m)
        H += JT @ jac[target]
        g += (JT @ r[:, :, None])[:, :, 0]
        e += 0.5 * np.einsum("sm,sm->s", r, r)
    return e, g, H


def laplace(views: Sequence[FactorView], target: int, others: Mapping[int, np.ndarray], start: np.ndarray,
            prior_mean: np.ndarray | None = None, prior_prec: np.ndarray | None = None,
            ridge: np.ndarray | None = None, max_iter: int = 8, tol: float = 1e-7, *,
            proposal: bool = False, max_step: float | None = None, step_metric: np.ndarray | None = None,
            start_terms: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None):
    """Per-particle Gauss-Newton on ``E(x) = sum_views error(x, u_s) [+ prior]``.

    ``start: (S, d)``; ``others`` maps the views' other free keys to ``(S, dim)``.
    ``prior_mean: (S, d)`` with ``prior_prec: (d, d)`` or ``(S, d, d)`` adds
    ``0.5 (x - m)^T P (x - m)``. ``ridge: (d, d)`` is a weak precision around ``start``
    that keeps directions the factors leave free at their starting value.
    ``proposal=True`` uses the factors' cheaper proposal Jacobians where they have them
    (``FactorView.residual``): for importance-corrected proposals only.
    ``max_step`` bounds every nonlinear Gauss-Newton step (a step-clipped trust region):
    a step longer than ``max_step`` in the metric ``step_metric: (d, d)`` (default the
    identity), ``sqrt(dx' M dx)``, is scaled down to that length before the line search.
    The exact one-step solve of a quadratic objective is never clipped.
    ``start_terms = (E, g, H)``: the factors' energy ``(S,)``, gradient ``(S, d)`` and
    Gauss-Newton Hessian ``(S, d, d)`` at ``start`` when the caller has them already.

    Returns ``x*: (S, d)``, ``E(x*): (S,)`` (factor energy only), the Gauss-Newton
    Hessian ``H: (S, d, d)`` of the whole objective at ``x*``, and the prior term at x*.
    """
    x = np.array(start, dtype=np.float64)
    s, d = x.shape
    linear = all(v.linear_in(target) for v in views)
    anchor = x.copy()
    if max_step is not None and not (np.isfinite(max_step) and max_step > 0):
        raise ValueError(f"max_step must be positive (or None), got {max_step}")
    metric = np.eye(d) if step_metric is None else np.asarray(step_metric, dtype=np.float64)

    def objective(xx, e):
        tot = e.copy()
        if prior_prec is not None:
            dx = xx - prior_mean
            tot += 0.5 * (np.einsum("si,ij,sj->s", dx, prior_prec, dx) if prior_prec.ndim == 2
                          else np.einsum("si,sij,sj->s", dx, prior_prec, dx))
        if ridge is not None:
            da = xx - anchor
            tot += 0.5 * np.einsum("si,ij,sj->s", da, ridge, da)
        return tot

    def full_terms(xx, terms=None):
        e, g, H = _gn_terms(views, target, xx, others, proposal) if terms is None else terms
        factor_terms[:] = [e, g, H]
        if prior_prec is not None:
            dx = xx - prior_mean
            if prior_prec.ndim == 2:
                g = g + dx @ prior_prec
                H = H + prior_prec
            else:
                g = g + np.einsum("sij,sj->si", prior_prec, dx)
                H = H + prior_prec
        if ridge is not None:
            g = g + (xx - anchor) @ ridge
            H = H + ridge
        return e, g, H

    factor_terms: list = []
    e, g, H = full_terms(x, start_terms)
    if linear:
        # quadratic objective: one Newton step is exact; E(x*) = E(x) + g_E' dx + dx' H_E dx / 2
        step = -np.linalg.solve(H, g[..., None])[..., 0]
        e_fac, g_fac, H_fac = factor_terms
        e_star = e_fac + np.einsum("si,si->s", g_fac, step) + 0.5 * np.einsum("si,sij,sj->s", step, H_fac, step)
        x = x + step
        return x, np.maximum(e_star, 0.0), H, objective(x, np.zeros(s))
    # Gauss-Newton, each particle until its own next step is small: the energy at a trial
    # point comes with its next linearization; only particles whose objective went up are
    # backtracked (energies only, then one linearization at the accepted points)
    def sub_terms(idx, xx, energy_only=False):
        sub = {k: v[idx] for k, v in others.items()}
        if energy_only:
            ee, gg, HH = _energy(views, target, xx, sub), None, None
        else:
            ee, gg, HH = _gn_terms(views, target, xx, sub, proposal)
        tot = ee.copy()
        if prior_prec is not None:
            pp = prior_prec if prior_prec.ndim == 2 else prior_prec[idx]
            dx = xx - prior_mean[idx]
            if pp.ndim == 2:
                tot += 0.5 * np.einsum("si,ij,sj->s", dx, pp, dx)
                if gg is not None:
                    gg, HH = gg + dx @ pp, HH + pp
            else:
                tot += 0.5 * np.einsum("si,sij,sj->s", dx, pp, dx)
                if gg is not None:
                    gg, HH = gg + np.einsum("sij,sj->si", pp, dx), HH + pp
        if ridge is not None:
            da = xx - anchor[idx]
            tot += 0.5 * np.einsum("si,ij,sj->s", da, ridge, da)
            if gg is not None:
                gg, HH = gg + da @ ridge, HH + ridge
        return ee, gg, HH, tot

    e, g, H = np.array(e), np.array(g), np.array(H)
    f = objective(x, e)
    newton = -np.linalg.solve(H, g[..., None])[..., 0]
    active = np.arange(s)
    for it in range(max_iter):
        step = newton[active]
        if max_step is not None:
            length = np.sqrt(np.maximum(np.einsum("si,ij,sj->s", step, metric, step), 0.0))
            step = step * np.minimum(1.0, max_step / np.maximum(length, 1e-300))[:, None]
        x0, f0 = x[active], f[active]
        x_new = x0 + step
        e_new, g_new, H_new, f_new = sub_terms(active, x_new)
        bad = ~(f_new <= f0 + 1e-12 * np.abs(f0))
        if np.any(bad):
            rows = np.flatnonzero(bad)
            idx = active[rows]
            tb = np.ones(len(rows))
            xb, fb = x_new[rows], f_new[rows]
            for _ in range(3):
                worse = ~(fb <= f0[rows] + 1e-12 * np.abs(f0[rows]))
                if not np.any(worse):
                    break
                tb[worse] *= 0.25
                xb = np.where(worse[:, None], x0[rows] + tb[:, None] * step[rows], xb)
                fb = sub_terms(idx, xb, energy_only=True)[3]
            eb, gb, Hb, fb = sub_terms(idx, xb)
            x_new[rows], e_new[rows], g_new[rows], H_new[rows], f_new[rows] = xb, eb, gb, Hb, fb
        ok = f_new <= f0 + 1e-12 * np.abs(f0)
        acc = active[ok]
        x[acc], e[acc], g[acc], H[acc], f[acc] = x_new[ok], e_new[ok], g_new[ok], H_new[ok], f_new[ok]
        # a particle is done when its *next* Gauss-Newton step (known from the linearization
        # just computed) is below 0.1 of its local posterior sd (below the Monte-Carlo
        # resolution of a message), or when its step was rejected
        newton[acc] = -np.linalg.solve(H[acc], g[acc][..., None])[..., 0]
        sd = np.sqrt(np.maximum(np.diagonal(np.linalg.inv(H[acc]), axis1=-2, axis2=-1), 0.0))
        rel = np.max(np.abs(newton[acc]) / np.maximum(sd, 1e-300), axis=1)
        active = acc[rel >= 0.1]
        if active.size == 0:
            break
    prior_term = objective(x, np.zeros(s))
    return x, e, H, prior_term


def _logdet(H: np.ndarray) -> np.ndarray:
    sign, ld = np.linalg.slogdet(H)
    if np.any(sign <= 0):
        raise FloatingPointError("Hessian not positive definite")
    return ld


def _as_mixture(x, cov, log_w) -> GaussianMixture:
    """Mixture of ``N(x_s, cov_s)``; one shared covariance where all agree."""
    if cov.shape[0] > 1 and np.allclose(cov, cov[0], rtol=1e-10, atol=1e-14):
        return GaussianMixture(x, cov[0], log_weights=log_w)
    if cov.shape[0] == 1:
        return GaussianMixture(x, cov[0], log_weights=log_w)
    return GaussianMixture(x, cov, log_weights=log_w)


def _gaussian_logpdf(x, mean, cov) -> np.ndarray:
    """``log N(x_s; mean_s, cov_s)`` with ``cov: (d, d)`` or ``(S, d, d)``: ``(S,)``."""
    d = x.shape[1]
    L = np.linalg.cholesky(cov)
    diff = x - mean
    if cov.ndim == 2:
        z = np.linalg.solve(L, diff.T).T
        hl = np.sum(np.log(np.diag(L)))
    else:
        z = np.linalg.solve(L, diff[..., None])[..., 0]
        hl = np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), -1)
    return -0.5 * (z**2).sum(1) - hl - 0.5 * d * _LOG_2PI


def _draw(mean, cov, rng) -> np.ndarray:
    eps = rng.standard_normal(mean.shape)
    L = np.linalg.cholesky(cov)
    return mean + (eps @ L.T if cov.ndim == 2 else np.einsum("sij,sj->si", L, eps))


def _ridge_where_needed(H: np.ndarray, ref_prec: np.ndarray, null_precision: float) -> np.ndarray:
    """``H + null_precision * ref_prec`` for particles whose H leaves a direction (almost) free."""
    Lr = np.linalg.cholesky(ref_prec)
    Li = np.linalg.inv(Lr)
    rel = Li @ H @ Li.T
    try:  # the common case, every particle well constrained: one batched Cholesky
        np.linalg.cholesky(rel - null_precision * np.eye(H.shape[-1]))
        return H
    except np.linalg.LinAlgError:
        pass
    lam = np.linalg.eigvalsh(rel)[:, 0]
    weak = lam < null_precision
    if np.any(weak):
        H = H.copy()
        H[weak] = H[weak] + null_precision * ref_prec
    return H


# ---- factor-to-variable messages --------------------------------------------------------
class KernelIntegratedView:
    """A factor view with one other key ``w`` integrated out over a Gaussian kernel.

    For a residual affine in ``w`` (a GP dynamics factor in its output), with ``w`` at a
    component mean ``w_s`` of its message and the message's shared kernel ``K``,
    ``int exp(-||r||^2 / 2) N(w; w_s, K) dw = |C|^-1/2 exp(-r' C^-1 r / 2)``,
    ``C = I + J_w K J_w'``: the residual is re-whitened by ``C`` (``r_c = L_C^-1 r``,
    Jacobians likewise, ``C`` held fixed in the Jacobians: a proposal), and
    ``half_logdet_c`` gives the ``0.5 log|C|`` the message weights add. Drawing ``w`` as
    kernel centres instead of points removes the kernel's share of the weight noise.
    """

    def __init__(self, view: FactorView, w: int, kernel: np.ndarray):
        self.view, self.w, self.kernel = view, w, np.asarray(kernel, dtype=np.float64)
        self.free = view.free
        self.name = view.name
        self.linear = view.linear

    def linear_in(self, key: int) -> bool:
        return self.view.linear  # C depends on the other keys (and the target) otherwise

    def _whiten(self, batch, target: int | None):
        r, jac = self.view.residual(batch, jacobians=True, proposal=True)
        Jw = jac[self.w]
        C = Jw @ self.kernel @ np.swapaxes(Jw, 1, 2)
        C[:, np.arange(C.shape[1]), np.arange(C.shape[1])] += 1.0
        L = np.linalg.cholesky(C)
        rc = np.linalg.solve(L, r[:, :, None])[:, :, 0]
        half_logdet = np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), -1)
        Jc = None if target is None else np.linalg.solve(L, jac[target])
        return rc, Jc, half_logdet

    def residual(self, batch, jacobians: bool = False, proposal: bool = False):
        """Re-whitened residual ``(S, m)`` and, if asked, ``{target: (S, m, d)}`` only."""
        rc, Jc, _ = self._whiten(batch, self._target if jacobians else None)
        return rc, ({self._target: Jc} if jacobians else None)

    def for_target(self, target: int) -> "KernelIntegratedView":
        self._target = target
        return self

    def log_potential(self, batch) -> np.ndarray:
        rc, _, _ = self._whiten(batch, None)
        return -0.5 * np.einsum("sm,sm->s", rc, rc)

    def energy_with_logdet(self, batch) -> np.ndarray:
        """``0.5 ||r_c||^2 + 0.5 log|C|`` (minus the factor's log normaliser where it has
        one) per particle: the integrated factor's ``-log``."""
        rc, _, half_logdet = self._whiten(batch, None)
        out = 0.5 * np.einsum("sm,sm->s", rc, rc) + half_logdet
        if self.view.has_density:
            out -= self.view.energy_and_normalizer(batch)[1]
        return out


def factor_message(view: FactorView, target: int, others: Mapping[int, np.ndarray], start: np.ndarray,
                   rng: np.random.Generator, *, mode: str = "auto", ref_prec: np.ndarray,
                   null_precision: float = 1e-2, bandwidth="silverman", max_iter: int = 8,
                   max_step: float | None = 3.0, kernels: Mapping[int, np.ndarray] | None = None) -> GaussianMixture:
    """Monte-Carlo message from ``view`` to ``target`` given draws of its other free keys.

    ``others`` maps each other free key to ``(S, dim)`` draws from its variable-to-
    factor message; ``start: (S, d)`` are starting points for the target (draws from
    its current belief). ``ref_prec: (d, d)`` is the target's reference precision
    (its current belief's), scaling the weak ridge ``null_precision * ref_prec`` that
    makes directions the factor leaves free proper. Returns a mixture of S components.

    The Gauss-Newton proposals of (b) use the factor's cheap proposal Jacobians (a GP
    factor leaves out the variance derivative: the weights correct any proposal), and
    each nonlinear step is bounded to ``max_step`` standard deviations of ``ref_prec``
    (``None``: unbounded), so a draw whose linearization is nearly flat in some
    direction cannot jump far outside where the target's other information lies.

    ``kernels = {w: K (dim_w, dim_w)}`` (one key, optional, for (b) only): ``others[w]``
    are component means of w's message, whose shared kernel covariance is ``K``, and the
    residual is affine in w; the factor is then integrated over each kernel analytically
    (``KernelIntegratedView``) instead of at a point draw.
    """
    s = start.shape[0]
    if target in view.sample_targets and (mode == "sample" or (mode == "auto" and not view.linear)):
        draws = view.sample(target, others, rng)
        if not np.all(np.isfinite(draws)):
            raise FloatingPointError(f"{view.name} produced non-finite samples of {key_name(target)}")
        return GaussianMixture.kde(draws, bandwidth=bandwidth)
    integrated = None
    if kernels:
        (w, K), = kernels.items()
        integrated = KernelIntegratedView(view, w, K).for_target(target)
        view = integrated
    ridge = 1e-9 * ref_prec
    if not view.linear_in(target):
        # where another key has the target's dimension (dynamics: x_t vs x_{t+1}), its paired
        # draw is usually a far better Gauss-Newton start than an unpaired draw of the target:
        # start from the best such draw (one stacked linearization, reused as Gauss-Newton's
        # first), and try the unpaired draw only where that start is still more than
        # max_step (default 3) sd of the target from its Gauss-Newton target
        alts = [others[k] for k in others if others[k].shape == start.shape]
        if alts:
            c = len(alts)
            cand = np.concatenate(alts)
            stacked = {k: np.tile(v, (c, 1)) for k, v in others.items()} if c > 1 else others
            e_c, g_c, H_c = _gn_terms([view], target, cand, stacked, True)
            best = np.argmin(np.where(np.isfinite(e_c), e_c, np.inf).reshape(c, s), axis=0)
            pick = best * s + np.arange(s)
            x0, e0, g0, H0 = cand[pick], e_c[pick], g_c[pick], H_c[pick]
            with np.errstate(invalid="ignore", over="ignore"):
                step = -np.linalg.solve(H0 + ridge, g0[..., None])[..., 0]
                reach = np.sqrt(np.einsum("si,ij,sj->s", step, ref_prec, step))
                far = ~(reach <= (3.0 if max_step is None else max_step)) | ~np.isfinite(e0)
            if np.any(far):
                idx = np.flatnonzero(far)
                e_u, g_u, H_u = _gn_terms([view], target, start[idx], {k: v[idx] for k, v in others.items()}, True)
                better = np.isfinite(e_u) & ~(e_u >= e0[idx])
                rows = idx[better]
                x0[rows], e0[rows], g0[rows], H0[rows] = start[rows], e_u[better], g_u[better], H_u[better]
            start, start_terms = x0, (e0, g0, H0)
        else:
            start_terms = None
    else:
        start_terms = None
    x, e, H, _ = laplace([view], target, others, start, ridge=ridge, max_iter=max_iter, proposal=True,
                         max_step=max_step, step_metric=ref_prec, start_terms=start_terms)
    H = _ridge_where_needed(H, ref_prec, null_precision)
    cov = np.linalg.inv(H)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    log_w = -e - 0.5 * _logdet(H)
    if not view.linear_in(target):
        y = _draw(x, cov, rng)
        norm = 0.0
        if integrated is None:
            e_y, norm = _energy_and_normalizer([view], target, y, others)
        else:
            e_y = integrated.energy_with_logdet({**{k: others[k] for k in view.free if k != target}, target: y})
        dy = y - x
        e_lin = e + 0.5 * np.einsum("si,sij,sj->s", dy, H, dy)
        log_w = log_w + np.clip(e_lin - e_y, -50.0, 50.0) + norm
    elif getattr(view, "has_density", False):
        # affine in the target (a GP factor towards its output): the normaliser depends on
        # the other keys only, one value per draw
        log_w = log_w + _energy_and_normalizer([view], target, x, others)[1]
    if not np.any(np.isfinite(log_w)):
        raise FloatingPointError(f"{view.name}: all message weights to {key_name(target)} are zero")
    log_w = np.where(np.isfinite(log_w), log_w, -np.inf)
    return _as_mixture(x, cov, log_w)


def linear_message(view: FactorView, target: int, source: int, mixture: GaussianMixture, *,
                   ref_prec: np.ndarray, null_precision: float = 1e-2) -> GaussianMixture:
    """Exact message of a linear factor with one other free key ``source``.

    With ``r = A_v v + A_u u + c`` and ``u ~ sum_j w_j N(mu_j, S_j)`` (the source's
    variable-to-factor mixture), ``int exp(-||r||^2 / 2) N(u; mu_j, S_j) du`` is, per
    component, a Gaussian in v with precision ``A_v' T_j^-1 A_v``, ``T_j = I + A_u S_j A_u'``:
    the message has one component per source component and no Monte-Carlo error.
    Directions of v the factor leaves free get the weak ridge ``null_precision * ref_prec``.
    """
    blocks, c = view.affine()
    Av, Au = blocks[target], blocks[source]
    m = c.shape[0]
    mu = mixture.means
    covs = mixture.shared_covariance if mixture.shared else mixture.covariances
    T = np.eye(m) + (Au @ covs @ Au.T if mixture.shared else np.einsum("ij,njk,lk->nil", Au, covs, Au))
    Tinv = np.linalg.inv(T)
    off = mu @ Au.T + c  # (N, m): residual offset of each component
    if mixture.shared:
        P = Av.T @ Tinv @ Av
        P = _ridge_where_needed(P[None], ref_prec, null_precision)[0]
        cov = np.linalg.inv(P)
        cov = 0.5 * (cov + cov.T)
        mean = -(off @ Tinv.T @ Av) @ cov.T
        e = mean @ Av.T + off
        quad = np.einsum("ni,ij,nj->n", e, Tinv, e)
        log_w = mixture.log_weights - 0.5 * quad - 0.5 * np.linalg.slogdet(T)[1] + 0.5 * np.linalg.slogdet(cov)[1]
        return GaussianMixture(mean, cov, log_weights=log_w)
    P = np.einsum("ji,njk,kl->nil", Av, Tinv, Av)
    P = _ridge_where_needed(P, ref_prec, null_precision)
    cov = np.linalg.inv(P)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    g = np.einsum("ji,njk,nk->ni", Av, Tinv, off)
    mean = -np.einsum("nij,nj->ni", cov, g)
    e = mean @ Av.T + off
    quad = np.einsum("ni,nij,nj->n", e, Tinv, e)
    log_w = mixture.log_weights - 0.5 * quad - 0.5 * np.linalg.slogdet(T)[1] + 0.5 * np.linalg.slogdet(cov)[1]
    return _as_mixture(mean, cov, log_w)


# ---- evidence (unary factors) -------------------------------------------------------------
def apply_evidence(mixture: GaussianMixture, views: Sequence[FactorView], target: int, rng: np.random.Generator,
                   *, divide: tuple[np.ndarray, np.ndarray] | None = None, defensive: float = 0.2,
                   max_iter: int = 8) -> GaussianMixture:
    """``mixture(x) * prod_views exp(-error(x))`` as a mixture with the same number of components.

    Each component ``N(mu_j, S_j)`` is updated by the Laplace approximation of
    ``N(x; mu_j, S_j) exp(-E(x))`` (exact for linear evidence: a Kalman update), its
    weight multiplied by the evidence ``int N(x; mu_j, S_j) exp(-E(x)) dx``. With
    nonlinear evidence, each component draws ``y_j`` from the defensive proposal
    ``(1 - defensive) N(x*_j, H_j^-1) + defensive N(mu_j, S_j)`` and is weighted by the
    exact importance ratio, the kernel ``N(y_j, h^2 H_j^-1)`` keeping local shape.
    ``divide = (mean (d,), cov (d, d))`` divides the result by that Gaussian (used when
    the mixture was only a proposal).
    """
    if not views:
        return mixture
    if mixture.shared and divide is None and all(v.linear and v.free == [target] for v in views):
        return _kalman_shared(mixture, views, target)
    mu = mixture.means
    n, d = mu.shape
    cov0 = mixture.covariances
    prec0 = np.linalg.inv(mixture.shared_covariance) if mixture.shared else np.linalg.inv(cov0)
    x, e, H, prior_term = laplace(views, target, {}, mu, prior_mean=mu, prior_prec=prec0, max_iter=max_iter)
    # log int N(x; mu, S) exp(-E) dx  ~  -E(x*) + log N(x*; mu, S) + d/2 log 2pi - 1/2 log|H|
    logdet_s = 2.0 * (np.sum(np.log(np.diag(np.linalg.cholesky(mixture.shared_covariance)))) if mixture.shared
                      else np.sum(np.log(np.diagonal(np.linalg.cholesky(cov0), axis1=-2, axis2=-1)), -1))
    log_z = -e - prior_term - 0.5 * logdet_s - 0.5 * _logdet(H)
    cov = np.linalg.inv(H)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    linear = all(v.linear_in(target) for v in views)
    if linear and divide is None:
        return _as_mixture(x, cov, mixture.log_weights + log_z)
    # importance-corrected kernels for nonlinear evidence
    from_kernel = rng.random(n) < defensive
    y = np.where(from_kernel[:, None], _draw(mu, cov0, rng), _draw(x, cov, rng))
    log_q = np.logaddexp(np.log1p(-defensive) + _gaussian_logpdf(y, x, cov),
                         np.log(defensive) + _gaussian_logpdf(y, mu, cov0 if not mixture.shared else mixture.shared_covariance))
    e_y, norm_y = _energy_and_normalizer(views, target, y, {})
    log_t = _gaussian_logpdf(y, mu, mixture.shared_covariance if mixture.shared else cov0) - e_y + norm_y
    log_w = mixture.log_weights + log_t - log_q
    if divide is not None:
        log_w = log_w - _gaussian_logpdf(y, np.broadcast_to(divide[0], y.shape), divide[1])
    if not np.any(np.isfinite(log_w)):
        raise FloatingPointError(f"evidence on {key_name(target)}: all importance weights are zero")
    log_w = np.where(np.isfinite(log_w), log_w, -np.inf)
    w = np.exp(log_w - logsumexp(log_w))
    h = bandwidth_factor(y, w, "silverman")
    return _as_mixture(y, (h * h) * cov, log_w)


def _kalman_shared(mixture: GaussianMixture, views: Sequence[FactorView], target: int) -> GaussianMixture:
    """``apply_evidence`` for linear unary evidence on a shared-kernel mixture: one Kalman
    gain for every component (shared posterior covariance), closed-form weights."""
    blocks = [v.affine() for v in views]
    A = np.vstack([b[0][target] for b in blocks])  # (m, d)
    c = np.concatenate([b[1] for b in blocks])  # (m,)
    S = mixture.shared_covariance
    P0 = np.linalg.inv(S)
    P = P0 + A.T @ A
    cov = np.linalg.inv(P)
    cov = 0.5 * (cov + cov.T)
    mu = mixture.means
    x = mu - (mu @ A.T + c) @ (A @ cov)  # x* = mu - cov A' (A mu + c)
    r = x @ A.T + c
    dx = x - mu
    log_z = (-0.5 * np.einsum("sm,sm->s", r, r) - 0.5 * np.einsum("si,ij,sj->s", dx, P0, dx)
             - 0.5 * np.linalg.slogdet(S)[1] - 0.5 * _logdet(P[None])[0])
    return GaussianMixture(x, cov, log_weights=mixture.log_weights + log_z)


def evidence_belief(views: Sequence[FactorView], target: int, start: np.ndarray, n: int, rng: np.random.Generator,
                    *, ref_prec: np.ndarray, null_precision: float = 1e-2, broaden: float = 3.0,
                    max_iter: int = 8) -> GaussianMixture:
    """The density ``prod_views exp(-error(x))`` of a variable that only has evidence.

    Linear evidence alone gives one exact Gaussian (Laplace at ``start: (d,)``).
    Nonlinear evidence is applied by importance sampling on ``n`` kernels spread over
    the Gaussian of the linear evidence, or, if there is none, over the Laplace
    approximation of all evidence broadened ``broaden`` times (then divided out).
    """
    lin = [v for v in views if v.linear_in(target)]
    nonlin = [v for v in views if not v.linear_in(target)]
    base = lin if lin else views
    x, e, H, _ = laplace(base, target, {}, start[None, :], ridge=1e-9 * ref_prec, max_iter=max_iter)
    H = _ridge_where_needed(H, ref_prec, null_precision)
    cov = np.linalg.inv(H[0])
    cov = 0.5 * (cov + cov.T)
    if not nonlin:
        return GaussianMixture.gaussian(x[0], cov)
    divide = None
    if not lin:
        cov = broaden**2 * cov
        divide = (x[0], cov)
    kernels = GaussianMixture.kde(_draw(np.broadcast_to(x[0], (n, x.shape[1])), cov, rng))
    return apply_evidence(kernels, nonlin if lin else views, target, rng, divide=divide, max_iter=max_iter)
