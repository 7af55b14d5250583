"""Batched access to any gtsam factor, the way NBP's messages evaluate it.

Every factor of the graph is seen through a ``FactorView``: a batched residual
``r: (S, m)`` (whitened, ``error = 0.5 ||r||^2``) with Jacobians for its free keys, and,
where it is a conditional density of a key, ``sample``. A ``BatchedFactor`` gives that
directly through its declared hooks (``residual``, ``proposal_residual``,
``residual_and_log_normalizer``, ``sample``); any other gtsam factor goes through
``linearize`` (one particle at a time), except that a factor found *linear* at setup
(Jacobians constant, error equal to the squared whitened residual -- gtsam's
``PriorFactorVector``, ``BetweenFactorVector`` with Gaussian noise) is evaluated
vectorized from its cached ``A`` and ``b``.

Weights use each factor's *density* (``FactorView.log_density``): ``-error`` for most
factors, plus the key-dependent log normaliser for a factor that declares one
(``has_log_normalizer``: the GP factors, ``-0.5 log det(2 pi V(z))``), a conditional
density whose gtsam error leaves that term out.

A Pose key (``charts``) is evaluated at ``retract(base, xi)`` for its chart coordinates
``xi``; its Jacobian block from ``linearize`` (tangent space at that value) is carried
to the chart by ``ValueSpace.chart_jacobian``.

``KernelIntegratedView`` wraps a view with one other key integrated over the Gaussian
kernel of its message.
"""

from __future__ import annotations

from collections.abc import Mapping

import gtsam
import numpy as np

from gpfactors.factors.base import BatchedFactor, key_name
from gpfactors.inference.kernel_density import row_logsumexp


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
    charts : mapping key -> (ValueSpace, base), optional
        The Pose keys: their arrays are chart coordinates ``xi`` of
        ``space.retract(base, xi)``.
    """

    def __init__(self, factor, index: int, dims: Mapping[int, int], evidence: Mapping[int, np.ndarray],
                 point: Mapping[int, np.ndarray], charts: Mapping | None = None):
        self.factor = factor
        self.index = int(index)
        self.keys: list[int] = [int(k) for k in factor.keys()]
        self.dims = {k: int(dims[k]) for k in self.keys}
        self.free: list[int] = [k for k in self.keys if k not in evidence]
        self.evidence = {k: np.asarray(evidence[k], dtype=np.float64) for k in self.keys if k in evidence}
        self.batched = isinstance(factor, BatchedFactor)
        # a conditional density with an input-dependent normaliser (the GP factors)
        self.has_density = self.batched and bool(factor.has_log_normalizer)
        self.charts = {k: charts[k] for k in self.keys if k in charts} if charts else {}
        self._ring = None
        if self.batched:
            self.sample_targets = tuple(k for k in factor.sample_targets if k in self.free)
        else:
            self._ring = _range_ring(factor, self.keys, self.dims, self.charts)
            targets = () if self._ring is None else self._ring[3]
            self.sample_targets = tuple(k for k in targets if k in self.free)
        names = ", ".join(key_name(k) for k in self.keys)
        self.name = f"factor {index} ({type(factor).__name__} on {names})"
        if self.charts and self.batched:
            raise ValueError(f"{self.name}: a BatchedFactor over a Pose key is not supported (its batched "
                             "residual takes vectors)")
        self._values = gtsam.Values()
        for k in self.keys:
            if k in self.charts:
                space, base = self.charts[k]
                space.insert(self._values, k, space.retract(base, point[k]))
            else:
                self._values.insert(k, np.asarray(point[k], dtype=np.float64))
        self._linear_cache = None
        self._affine = None
        self._point = {k: np.asarray(point[k], dtype=np.float64) for k in self.keys}
        self.linear = self._probe_linear(point)
        self._linear_in: dict[int, bool] = {}

    def affine(self) -> tuple[dict[int, np.ndarray], np.ndarray]:
        """For a linear factor: ``r = sum_k A_k x_k + c`` over its free keys (evidence folded
        into ``c``); returns ``({key: A_k (m, dim)}, c (m,))``."""
        if not self.linear:
            raise ValueError(f"{self.name} is not linear")
        if self._affine is None:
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
        ``jacobians``) asks the factor's ``proposal_residual`` hook, which may return
        cheaper approximate Jacobians (a GP factor does), for importance-corrected
        proposals only.
        """
        full = self._full_batch(batch)
        if self.batched:
            if jacobians and proposal:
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

    def _set(self, k: int, x: np.ndarray) -> None:
        """Put key k's coordinates ``x: (dim,)`` into the working values."""
        if k in self.charts:
            space, base = self.charts[k]
            self._values.update(k, space.retract(base, x))
        else:
            self._values.update(k, x)

    def _generic(self, full, jacobians):
        s = next(iter(full.values())).shape[0]
        rs, js = [], {k: [] for k in self.free}
        vals = self._values
        for i in range(s):
            for k in self.free:
                self._set(k, full[k][i])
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
        out = {k: np.array(v) for k, v in js.items()}
        for k in out:
            if k in self.charts:
                out[k] = out[k] @ self.charts[k][0].chart_jacobian(self.charts[k][1], full[k])
        return r, out

    def log_potential(self, batch: Mapping[int, np.ndarray]) -> np.ndarray:
        """``-error`` per particle: ``(S,)``."""
        if not self.batched and self._linear_cache is None:
            full = self._full_batch(batch)
            s = next(iter(full.values())).shape[0]
            out = np.empty(s)
            for i in range(s):
                for k in self.free:
                    self._set(k, full[k][i])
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
        """Draw the target given the other keys (factor must list it in sample_targets).

        A gtsam range factor with isotropic Gaussian noise samples a point key on the
        ring (sphere) around the other key's position: radius ``rho`` from
        ``rho^(d-1) N(rho; measured, sigma^2)`` (drawn from the Gaussian and resampled by
        ``rho^(d-1)``), direction uniform: the normalised factor in the point.
        """
        full = self._full_batch(batch)
        full.pop(target, None)
        if self._ring is not None:
            return self._ring_sample(target, full, rng)
        return np.asarray(self.factor.sample(target, full, rng), dtype=np.float64)

    @property
    def ring(self) -> bool:
        """True for a gtsam range factor whose point keys ``sample`` draws on a ring (sphere)."""
        return self._ring is not None

    def _ring_centres(self, target: int, draws: np.ndarray) -> np.ndarray:
        """The positions ``(S, d)`` of the other key's ``draws: (S, dim)`` (a Pose key's
        translation at its chart coordinates), the centres of the target's rings."""
        d = self._ring[2]
        (centre_key,) = [k for k in self.keys if k != target]
        if centre_key in self.charts:
            space, base = self.charts[centre_key]
            return np.array([np.asarray(p.translation(), dtype=np.float64)[:d] for p in space.retract_many(base, draws)])
        return np.asarray(draws, dtype=np.float64)

    def ring_log_message(self, target: int, x: np.ndarray, source: np.ndarray, chunk: int = 2_000_000) -> np.ndarray:
        """Monte-Carlo log message of a ring factor at target points: ``(N,)``.

        ``x: (N, d)`` points of ``target`` (a point key in ``sample_targets``), ``source:
        (M, dim)`` draws of the other key from its message to the factor; returns
        ``log (1/M) sum_s exp(-error(x_i, u_s))``, the factor's message to the target
        up to a constant (the density ``sample`` draws from, averaged over the draws).
        """
        if self._ring is None or target not in self.sample_targets:
            raise ValueError(f"{self.name}: ring_log_message needs a range factor's point key, got {key_name(target)}")
        measured, sigma, d, _ = self._ring
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != d:
            raise ValueError(f"x must have shape (N, {d}), got {x.shape}")
        c = self._ring_centres(target, source)
        m = c.shape[0]
        cc = np.einsum("md,md->m", c, c)
        out = np.empty(x.shape[0])
        rows = max(1, chunk // max(m, 1))
        for i in range(0, x.shape[0], rows):
            xi = x[i:i + rows]
            d2 = np.einsum("nd,nd->n", xi, xi)[:, None] + cc[None, :] - 2.0 * xi @ c.T
            z = (np.sqrt(np.maximum(d2, 0.0)) - measured) / sigma
            out[i:i + rows] = row_logsumexp(-0.5 * z * z)
        return out - np.log(m)

    def _ring_sample(self, target, full, rng) -> np.ndarray:
        measured, sigma, d, _ = self._ring
        (centre_key,) = [k for k in self.keys if k != target]
        x = self._ring_centres(target, full[centre_key])
        s = x.shape[0]
        rho = np.abs(measured + sigma * rng.standard_normal(2 * s))
        w = rho ** (d - 1)
        pick = rng.choice(2 * s, size=s, p=w / w.sum())
        u = rng.standard_normal((s, d))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        return x + rho[pick, None] * u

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
            self._set(k, x1[k][0])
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
            self._set(k, full[k][0])
        A, b = self.factor.linearize(self._values).jacobian()
        return A, b


_RANGE_TYPES = tuple(getattr(gtsam, n) for n in ("RangeFactor2", "RangeFactor3", "RangeFactor2D", "RangeFactor3D")
                     if hasattr(gtsam, n))


def _range_ring(factor, keys, dims, charts) -> tuple[float, float, int, tuple[int, ...]] | None:
    """``(measured, sigma, d, point keys)`` for a gtsam point-to-point or pose-to-point range
    factor with an isotropic Gaussian noise model over d-vector points (d = 2, 3); else None."""
    if not isinstance(factor, _RANGE_TYPES) or len(keys) != 2 or keys[1] in charts:
        return None
    noise = factor.noiseModel()
    if not isinstance(noise, (gtsam.noiseModel.Isotropic, gtsam.noiseModel.Unit)):
        return None
    d = int(dims[keys[1]])
    if d not in (2, 3):
        return None
    points = tuple(k for k in keys if k not in charts)
    if keys[0] not in charts and int(dims[keys[0]]) != d:
        return None
    return float(factor.measured()), float(noise.sigmas()[0]), d, points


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

    #: the wrapped factor's normaliser enters through ``energy_with_logdet`` (where the
    #: view is linear, the normaliser is constant and left out)
    has_density = False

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
