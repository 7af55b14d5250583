r"""Fast numpy predictor of an exact multi-output GP (the cloth paper's Eqs. 12-15).

With training inputs ``X: (N, q)``, centred outputs ``Y - m: (N, D)``, ``K = k(X, X) +
sigma^2 I = L L^T``, ``alpha = K^{-1} (Y - m)`` and output scales ``w: (D,)``, the
prediction at ``z`` (``k_* = k(X, z)``) is the mean ``m + k_*^T alpha`` and, per output d,
the new-output variance ``(k(z, z) + sigma^2 - ||L^{-1} k_*||^2) / w_d^2``.

The kernel is read through its description (:mod:`gpfactors.models.gp.kernel_parts`):
described parts are prepared for fast evaluation (:mod:`gpfactors.models.gp.prepared`),
and one RBF part plus linear parts fold into a single-point mean of two matrix-vector
products. A kernel without a description is evaluated through its own methods and
predicts the same numbers.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg as sla

from gpfactors.models.gp.kernel_parts import check_description, split_rbf_linear
from gpfactors.models.gp.linalg import safe_cholesky
from gpfactors.models.gp.prepared import GenericPreparedKernel, PreparedSum, prepare_part

__all__ = ["ExactGPPredictor", "check_inputs", "mean_and_jacobian"]


def _check_XY_numpy(X: np.ndarray, Y: np.ndarray, input_dim: int) -> None:
    """Training data ``X: (N, input_dim)``, ``Y: (N, D)``: shapes and finiteness, else
    ValueError naming the argument (the regression model's checks, in numpy)."""
    if X.ndim != 2:
        raise ValueError(f"X: expected shape (N, q), got {X.shape}")
    if Y.ndim != 2:
        raise ValueError(f"Y: expected shape (N, D) (use Y.reshape(-1, 1) for one output), got {Y.shape}")
    if X.shape[0] != Y.shape[0]:
        raise ValueError(f"Y: expected as many rows as X ({X.shape[0]}), got {Y.shape[0]}")
    if X.shape[0] == 0 or Y.shape[1] == 0:
        raise ValueError(f"X, Y: expected at least one row and column, got {X.shape} and {Y.shape}")
    if X.shape[1] != input_dim:
        raise ValueError(f"X: expected {input_dim} columns (the kernel's input_dim), got {X.shape[1]}")
    if not np.isfinite(X).all():
        raise ValueError("X: contains NaN or inf")
    if not np.isfinite(Y).all():
        raise ValueError("Y: contains NaN or inf")


#: below this many particles a plain GEMM beats scipy's trmm wrapper (call overhead)
_TRMM_MIN_ROWS = 16


def _trmm_lower(L_f: np.ndarray, BT: np.ndarray, trans: bool) -> np.ndarray:
    """``op(L) @ BT`` for lower-triangular Fortran-ordered ``L_f (N,N)`` and ``BT (N,S)``
    (the transpose view of a C-ordered (S,N) array), in place when ``S == 1`` or
    ``S >= _TRMM_MIN_ROWS``. One particle (a factor's or a rollout's single query) takes
    BLAS ``dtrmv``, which reads only the triangle (half the memory traffic of the dense
    product; see BENCHMARKS.md, section cloth_scaling)."""
    S = BT.shape[1]
    if S == 1 and BT.strides[0] == 8:
        return sla.blas.dtrmv(L_f, BT[:, 0], lower=1, trans=int(trans), overwrite_x=1)[:, None]
    if S < _TRMM_MIN_ROWS:
        return (L_f.T if trans else L_f) @ BT
    return sla.blas.dtrmm(1.0, L_f, BT, side=0, lower=1, trans_a=int(trans), overwrite_b=1)


class ExactGPPredictor:
    """Fast numpy predictor of a trained multi-output GP; implements
    :class:`gpfactors.factors.protocols.GPPredictor`.

    Build with :meth:`GPRegression.predictor` or :meth:`from_data`. Precomputes
    ``alpha = K^{-1} (Y - m)`` and ``L^{-1}`` (``K = L L^T``) once; the variance's quadratic
    form is ``||L^{-1} k_*||^2``, one triangular matrix product (BLAS ``trmm``) for all
    particles.

    The kernel is any numpy kernel (:mod:`gpfactors.models.gp.numpy_kernels`); one that
    describes itself (``kernel.describe()``) is prepared part by part for the fast paths,
    any other is evaluated through its own methods (Jacobians need its ``cross_grad`` and
    ``diag_grad``).

    Attributes
    ----------
    kernel : numpy kernel
    input_dim, output_dim : int
        q and D.
    X : (N, q), alpha : (N, D), L_inv : (N, N) lower triangular; ``K_inv`` (N, N) on demand.
    noise_var : float, output_scales : (D,), mean_offset : (D,)
    jitter : float
        Absolute jitter the Cholesky of ``K`` needed (0.0 normally).

    Methods (``Z: (S, q)``): :meth:`mean`, :meth:`mean_var`, :meth:`mean_jacobian`,
    :meth:`mean_var_jacobian`, :meth:`mean_var_mean_jacobian` (no variance derivative),
    and :meth:`mean_one` for one point ``z: (q,)``.
    Inputs are checked (shape, finiteness) except in :meth:`mean_one` and :meth:`mean_batch`.
    """

    def __init__(self, kernel, X: np.ndarray, alpha: np.ndarray, L_inv: np.ndarray,
                 noise_var: float, output_scales: np.ndarray, mean: np.ndarray, jitter: float = 0.0):
        self.kernel = kernel
        self.X = np.ascontiguousarray(X, dtype=np.float64)
        self.alpha = np.ascontiguousarray(alpha, dtype=np.float64)
        self.L_inv = np.asfortranarray(L_inv, dtype=np.float64)
        self.noise_var = float(noise_var)
        self.output_scales = np.asarray(output_scales, dtype=np.float64).copy()
        self.inv_w2 = 1.0 / self.output_scales ** 2
        self.mean_offset = np.asarray(mean, dtype=np.float64).copy()
        self.jitter = float(jitter)
        self.input_dim = int(self.X.shape[1])
        self.output_dim = int(self.alpha.shape[1])
        N = self.X.shape[0]
        if self.alpha.shape[0] != N or self.L_inv.shape != (N, N):
            raise ValueError(f"alpha, L_inv: expected ({N}, D) and ({N}, {N}), "
                             f"got {self.alpha.shape} and {self.L_inv.shape}")
        self._prepared, pieces = self._prepare()
        self.mean_one = self._build_mean_one(pieces)

    def _prepare(self):
        """The prepared kernel and, for a described kernel, its ``[(part, prepared part)]``
        (None otherwise). A described kernel is prepared from its description, part by
        part; any other through its own ``prepare`` (or generically)."""
        describe = getattr(self.kernel, "describe", None)
        description = describe() if describe is not None else None
        if description is None:
            prepare = getattr(self.kernel, "prepare", None)
            if prepare is None:
                return GenericPreparedKernel(self.kernel, self.X, self.alpha), None
            return prepare(self.X, self.alpha), None
        description = check_description(description, self.input_dim)
        pieces = [prepare_part(part, self.X, self.alpha) for part in description]
        prepared = pieces[0] if len(pieces) == 1 else PreparedSum(pieces)
        return prepared, list(zip(description, pieces))

    def __getstate__(self) -> dict:  # picklable: drop the derived closures, rebuild on load
        state = self.__dict__.copy()
        state.pop("_prepared", None)
        state.pop("mean_one", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._prepared, pieces = self._prepare()
        self.mean_one = self._build_mean_one(pieces)

    @property
    def K_inv(self) -> np.ndarray:
        """``K^{-1} = L^{-T} L^{-1}``, (N, N) (computed on each access)."""
        return self.L_inv.T @ self.L_inv

    @classmethod
    def from_data(cls, kernel, X: np.ndarray, Y: np.ndarray, noise_var: float,
                  output_scales, mean=None, name: str = "GP") -> "ExactGPPredictor":
        """Predictor from a numpy kernel and training data.

        ``X: (N, q)``, ``Y: (N, D)`` (raw; ``mean: (D,)`` is subtracted, default 0),
        ``noise_var > 0``, ``output_scales: (D,)`` positive; ``name`` appears in errors.
        """
        X = np.asarray(X, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64)
        _check_XY_numpy(X, Y, kernel.input_dim)
        N, D = Y.shape
        w = np.asarray(output_scales, dtype=np.float64).reshape(-1)
        if w.shape != (D,) or not (np.isfinite(w).all() and (w > 0).all()):
            raise ValueError(f"output_scales: expected ({D},) positive finite values, got {w}")
        if not (math.isfinite(noise_var) and noise_var > 0):
            raise ValueError(f"noise_var: expected a positive finite number, got {noise_var}")
        m = np.zeros(D) if mean is None else np.asarray(mean, dtype=np.float64).reshape(-1)
        if m.shape != (D,):
            raise ValueError(f"mean: expected shape ({D},), got {m.shape}")
        K = kernel(X, X)
        K[np.diag_indices(N)] += noise_var
        L, jitter = safe_cholesky(K, name=name)
        alpha = sla.cho_solve((L, True), Y - m, check_finite=False)
        L_inv = sla.solve_triangular(L, np.eye(N), lower=True, check_finite=False)
        return cls(kernel, X, alpha, L_inv, noise_var, w, m, jitter=jitter)

    # -- the lean single-point path ------------------------------------------------------
    def _build_mean_one(self, pieces):
        """A closure ``z (q,) -> mean (D,)`` with every constant folded in, from the
        ``[(part, prepared part)]`` of a described kernel (None otherwise).

        Fast path for one RBF part plus any linear parts: one GEMV ``zs @ [Xs^T | A']`` gives
        the RBF exponents and the linear mean at once, then one ``exp`` and one GEMV with
        ``alpha^T``. Other kernels: the prepared kernel's own ``mean_one``.
        """
        prep = self._prepared
        offset = self.mean_offset
        split = None if pieces is None else split_rbf_linear([part for part, _ in pieces])
        if split is None:
            def mean_one(z):
                return prep.mean_one(z) + offset
            return mean_one
        rbfs = [piece for part, piece in pieces if part is split[0]]
        lins = [piece for part, piece in pieces if part is not split[0]]
        A = sum((p.A for p in lins), np.zeros((self.input_dim, self.output_dim)))
        a0 = sum((p.a0 for p in lins), np.zeros(self.output_dim)) + offset
        if not rbfs:
            def mean_one(z):
                out = z @ A
                out += a0
                return out
            return mean_one
        r = rbfs[0]
        N = self.X.shape[0]
        shift, inv_ell, alphaT = r.shift, r.inv_ell, r.alphaT
        # z @ A = zs @ (ell * A) + shift @ A  with  zs = (z - shift) / ell
        G = np.ascontiguousarray(np.hstack([r.XsT, A / inv_ell[:, None]]))  # (q, N + D)
        c = np.concatenate([r.c, a0 + shift @ A])  # (N + D,)
        exp = np.exp

        def mean_one(z):
            zs = z - shift
            zs *= inv_ell
            u = zs @ G
            u += c
            e = u[:N]
            e -= 0.5 * (zs @ zs)
            exp(e, out=e)
            out = alphaT @ e
            out += u[N:]
            return out

        mean_one.__doc__ = ExactGPPredictor.mean_one.__doc__
        return mean_one

    def mean_one(self, z: np.ndarray) -> np.ndarray:  # replaced per instance in __init__
        """Predictive mean at one point, ``z: (q,)`` float64 -> ``(D,)``.

        The lean path for rollouts: NO input checks (pass a finite float64 (q,) array).
        """
        raise NotImplementedError  # pragma: no cover

    # -- input checks --------------------------------------------------------------------
    def _check_Z(self, Z) -> np.ndarray:
        return check_inputs(Z, self.input_dim)

    # -- predictions ---------------------------------------------------------------------
    def mean(self, Z) -> np.ndarray:
        """Predictive mean, ``Z: (S, q)`` -> ``(S, D)``."""
        Z = self._check_Z(Z)
        out = self._prepared.mean(Z)
        out += self.mean_offset
        return out

    def mean_batch(self, Z: np.ndarray) -> np.ndarray:
        """:meth:`mean` without the input checks, ``Z: (S, q)`` finite float64 -> ``(S, D)``
        (the batched rollouts' path, whose states are checked once per step)."""
        out = self._prepared.mean(Z)
        out += self.mean_offset
        return out

    def _variance(self, lat: np.ndarray) -> np.ndarray:
        clamped = lat < 0.0
        np.maximum(lat, 0.0, out=lat)
        lat += self.noise_var
        return lat[:, None] * self.inv_w2, clamped

    def mean_var(self, Z) -> tuple[np.ndarray, np.ndarray]:
        """``Z: (S, q)`` -> ``mean: (S, D)``, ``var: (S, D)``.

        ``var[s, d] = (k(z,z) + noise - k_*^T K^{-1} k_*) / w_d^2`` (new-output variance; the
        latent part ``k(z,z) - k_*^T K^{-1} k_*`` is clamped at 0 against round-off).
        """
        Z = self._check_Z(Z)
        K, _ = self._prepared.cross(Z, keep_cache=False)
        mean = K @ self.alpha
        mean += self.mean_offset
        VT = _trmm_lower(self.L_inv, K.T, trans=False)  # overwrites K: V = K L^-T
        V = VT.T
        lat = self._prepared.diag(Z) - np.einsum("ij,ij->i", V, V)
        var, _ = self._variance(lat)
        return mean, var

    def mean_jacobian(self, Z) -> tuple[np.ndarray, np.ndarray]:
        """``Z: (S, q)`` -> ``mean: (S, D)``, ``dmean: (S, D, q)`` (analytic)."""
        Z = self._check_Z(Z)
        K, cache = self._prepared.cross(Z)
        mean = K @ self.alpha
        mean += self.mean_offset
        return mean, self._prepared.mean_grad(Z, cache)

    def mean_var_mean_jacobian(self, Z) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``Z: (S, q)`` -> ``mean, var: (S, D)``, ``dmean: (S, D, q)``: no variance derivative.

        One kernel cross-matrix serves the mean, its Jacobian and the variance (one
        triangular product, no copy), cheaper than :meth:`mean_var_jacobian`. For
        Gauss-Newton *proposals* (importance-corrected messages), where ``d var / dz``
        may be left out.
        """
        Z = self._check_Z(Z)
        prep = self._prepared
        K, cache = prep.cross(Z)
        mean = K @ self.alpha
        mean += self.mean_offset
        dmean = prep.mean_grad(Z, cache)  # before the triangular product overwrites K
        VT = _trmm_lower(self.L_inv, K.T, trans=False)
        V = VT.T
        lat = prep.diag(Z) - np.einsum("ij,ij->i", V, V)
        var, _ = self._variance(lat)
        return mean, var, dmean

    def mean_var_jacobian(self, Z) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``Z: (S, q)`` -> ``mean, var: (S, D)``, ``dmean, dvar: (S, D, q)`` (analytic).

        ``dvar = (dk(z,z)/dz - 2 (K^{-1} k_*)^T dk_*/dz) / w_d^2``; 0 where the latent
        variance was clamped at 0.
        """
        Z = self._check_Z(Z)
        prep = self._prepared
        K, cache = prep.cross(Z)
        mean = K @ self.alpha
        mean += self.mean_offset
        dmean = prep.mean_grad(Z, cache)
        W = K.copy() if prep.aliases_cache else K
        VT = _trmm_lower(self.L_inv, W.T, trans=False)  # V = K L^-T (in W's memory)
        V = VT.T
        lat = prep.diag(Z) - np.einsum("ij,ij->i", V, V)
        BT = _trmm_lower(self.L_inv, VT, trans=True)  # B = V L^-1 = K K^-1 (same memory)
        dlat = prep.diag_grad(Z) - 2.0 * prep.rowwise_grad(Z, cache, BT.T)
        var, clamped = self._variance(lat)
        dlat[clamped] = 0.0
        dvar = dlat[:, None, :] * self.inv_w2[None, :, None]
        return mean, var, dmean, dvar


def check_inputs(Z, input_dim: int) -> np.ndarray:
    """Predictor inputs ``Z: (S, input_dim)`` as float64; ValueError naming ``Z`` on a wrong
    shape or NaN/inf entries."""
    Z = np.asarray(Z, dtype=np.float64)
    if Z.ndim != 2 or Z.shape[1] != input_dim:
        raise ValueError(f"Z: expected shape (S, {input_dim}), got {Z.shape}")
    if not np.isfinite(Z).all():
        raise ValueError("Z: contains NaN or inf")
    return Z


def mean_and_jacobian(predictor, Z) -> tuple[np.ndarray, np.ndarray]:
    """Any predictor's mean ``(S, D)`` and its input Jacobian ``(S, D, q)`` at ``Z: (S, q)``:
    its ``mean_jacobian`` where it has one (no variance work; optional, like
    ``mean_var_mean_jacobian``), else the mean parts of ``mean_var_jacobian``."""
    own = getattr(predictor, "mean_jacobian", None)
    if own is not None:
        return own(Z)
    m, _, dm, _ = predictor.mean_var_jacobian(Z)
    return m, dm
