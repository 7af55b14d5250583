r"""Kernels bound to fixed training inputs ``X: (N, q)`` and weights ``alpha: (N, D)``: what
the exact GP predictor evaluates at query points ``Z: (S, q)``.

:class:`PreparedKernel` is the interface. :func:`prepare_part` builds the fast
preparation of a described part (:mod:`gpfactors.models.gp.kernel_parts`): the RBF part
precomputes its scaled, centred inputs so that one product gives every exponent; the
linear part folds ``k(Z, X) @ alpha`` into ``Z @ A + a0``. :class:`GenericPreparedKernel`
serves any numpy kernel from its own ``__call__`` / ``diag`` / ``cross_grad`` /
``diag_grad``; :class:`PreparedSum` adds prepared parts.

:func:`exp_inplace` is the exponential of the RBF kernel matrices (and of the mixture
experts' and gates' exponents): torch's vectorised ``exp`` for arrays of at least
``EXP_TORCH_MIN_SIZE`` entries, about 4x faster than numpy's float64 ``exp`` on CPUs
without AVX-512 (BENCHMARKS.md, section factor_throughput), and numpy's below that or
where torch is not importable; both are accurate to about one unit in the last place.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg.blas as _blas

from gpfactors.models.gp.kernel_parts import LinearPart, RBFPart

__all__ = ["PreparedKernel", "GenericPreparedKernel", "PreparedSum", "prepare_part", "prepare_description",
           "exp_inplace", "EXP_TORCH_MIN_SIZE"]

#: arrays with at least this many entries take torch's ``exp`` in :func:`exp_inplace`
EXP_TORCH_MIN_SIZE = 2048

_TORCH: list = []


def _torch():
    """The torch module, imported on first use (None where it is not installed)."""
    if not _TORCH:
        try:
            import torch
        except ImportError:  # pragma: no cover - torch is a dependency of the package
            torch = None
        _TORCH.append(torch)
    return _TORCH[0]


def exp_inplace(a: np.ndarray) -> np.ndarray:
    """``a = exp(a)`` in place for a writeable float64 array ``a`` (any shape); returns ``a``.

    Large arrays (views included) take torch's vectorised ``exp`` (on ``a``'s own memory,
    with torch's intra-op threads), the others numpy's."""
    if a.size >= EXP_TORCH_MIN_SIZE and a.dtype == np.float64 and a.flags.writeable and min(a.strides) >= 0:
        torch = _torch()
        if torch is not None:
            torch.from_numpy(a).exp_()
            return a
    np.exp(a, out=a)
    return a


class PreparedKernel:
    """A kernel bound to training inputs ``X (N,q)`` and weights ``alpha (N,D)``.

    Methods (``Z: (S,q)``; ``z: (q,)``):

    - ``cross(Z, keep_cache=True) -> (K (S,N), cache)``: ``K[s,n] = k(Z[s], X[n])`` and what
      the gradients need; ``K`` may alias ``cache`` when ``aliases_cache`` is True (copy it
      before overwriting). With ``keep_cache=False`` the cache is None and ``K`` is free;
    - ``diag(Z) -> (S,)``, ``diag_grad(Z) -> (S,q)``: ``k(z,z)`` and its gradient;
    - ``mean(Z) -> (S,D)``: ``k(Z, X) @ alpha`` (possibly cheaper than via ``cross``);
    - ``mean_one(z) -> (D,)``: the same for one point, minimal overhead;
    - ``mean_grad(Z, cache) -> (S,D,q)``: d/dZ of ``k(Z,X) @ alpha``;
    - ``rowwise_grad(Z, cache, B (S,N)) -> (S,q)``: ``sum_n B[s,n] dk(Z[s],X[n])/dZ[s]``;
    - ``add_cross_into(Z, K) -> K``: ``K += k(Z, X)``.
    """

    #: whether the ``K`` returned by ``cross(Z)`` is the cache itself
    aliases_cache: bool = False
    #: whether ``cross`` keeps no cache, so that a sum adds this part last, into the others' K
    cacheless: bool = False

    def add_cross_into(self, Z: np.ndarray, K: np.ndarray) -> np.ndarray:
        """``K += k(Z, X)`` for ``K: (S, N)``; returns ``K`` (subclasses may avoid the temporary)."""
        K += self.cross(Z, keep_cache=False)[0]
        return K


class GenericPreparedKernel(PreparedKernel):
    """Any numpy kernel (``kernel(X1, X2) -> (N, M)``, ``kernel.diag(X) -> (N,)``, and for
    Jacobians ``kernel.cross_grad(Z, X) -> (S, N, q)``, ``kernel.diag_grad(Z) -> (S, q)``)
    bound to ``X``, ``alpha``: dense products, no precomputation. The cache of ``cross``
    holds the input gradient once a Jacobian has needed it."""

    def __init__(self, kernel, X: np.ndarray, alpha: np.ndarray):
        self.kernel = kernel
        self.X = X
        self.alpha = alpha

    def cross(self, Z: np.ndarray, keep_cache: bool = True):
        K = np.array(self.kernel(Z, self.X), dtype=np.float64, order="C")  # an own copy: callers overwrite it
        return K, ({"Z": Z} if keep_cache else None)

    def _grad(self, Z: np.ndarray, cache) -> np.ndarray:
        if cache is not None and "G" in cache:
            return cache["G"]
        G = np.asarray(self.kernel.cross_grad(Z, self.X), dtype=np.float64)
        if G.shape != (Z.shape[0], self.X.shape[0], Z.shape[1]):
            raise ValueError(f"kernel.cross_grad: expected shape {(Z.shape[0], self.X.shape[0], Z.shape[1])}, "
                             f"got {G.shape}")
        if cache is not None:
            cache["G"] = G
        return G

    def diag(self, Z: np.ndarray) -> np.ndarray:
        return np.asarray(self.kernel.diag(Z), dtype=np.float64)

    def diag_grad(self, Z: np.ndarray) -> np.ndarray:
        return np.asarray(self.kernel.diag_grad(Z), dtype=np.float64)

    def mean(self, Z: np.ndarray) -> np.ndarray:
        return np.asarray(self.kernel(Z, self.X)) @ self.alpha

    def mean_one(self, z: np.ndarray) -> np.ndarray:
        return self.mean(z[None])[0]

    def mean_grad(self, Z: np.ndarray, cache) -> np.ndarray:
        return np.einsum("snq,nd->sdq", self._grad(Z, cache), self.alpha)

    def rowwise_grad(self, Z: np.ndarray, cache, B: np.ndarray) -> np.ndarray:
        return np.einsum("sn,snq->sq", B, self._grad(Z, cache))


class _PreparedRBF(PreparedKernel):
    """An :class:`RBFPart` bound to ``X``, ``alpha``: the exponent
    ``zs.Xs - |zs|^2/2 - |Xs|^2/2 + log s2`` (``zs = (z - shift) / ell``, ``Xs`` likewise,
    ``shift`` the mean of ``X``) from one product ``[zs, 1, |zs|^2] @ XaugT``."""

    aliases_cache = True

    def __init__(self, part: RBFPart, X: np.ndarray, alpha: np.ndarray):
        self.variance = float(part.variance)
        self.X = X
        self.alpha = alpha
        N, q = X.shape
        D = alpha.shape[1]
        self.shift = X.mean(0)
        self.inv_ell = 1.0 / np.asarray(part.lengthscale, dtype=np.float64)
        self.inv_ell2 = self.inv_ell ** 2
        Xs = (X - self.shift) * self.inv_ell  # (N, q)
        self.XsT = np.ascontiguousarray(Xs.T)  # (q, N): Zs @ XsT is the cross term
        # exponent = Zs.Xs - 0.5|Zs|^2 - 0.5|Xs|^2 + log s2; fold constants into c (N,)
        self.c = math.log(self.variance) - 0.5 * (Xs * Xs).sum(1)
        # one GEMM for the whole exponent: [Zs, 1, |Zs|^2] @ [Xs^T; c; -1/2]  (q+2, N)
        self.XaugT = np.ascontiguousarray(np.vstack([self.XsT, self.c[None, :], np.full((1, N), -0.5)]))
        self._AX = None  # built on the first mean_grad (D*q columns: large for big D)
        self.alphaT = np.ascontiguousarray(alpha.T)  # (D, N): row-major GEMV for mean_one
        self.D = D
        self.q = q

    def _exponent(self, Z: np.ndarray) -> np.ndarray:
        S, q = Z.shape
        Za = np.empty((S, q + 2))
        Zs = Za[:, :q]
        np.subtract(Z, self.shift, out=Zs)
        Zs *= self.inv_ell
        Za[:, q] = 1.0
        Za[:, q + 1] = np.einsum("ij,ij->i", Zs, Zs)
        return Za @ self.XaugT

    def cross(self, Z: np.ndarray, keep_cache: bool = True):
        E = exp_inplace(self._exponent(Z))
        return E, (E if keep_cache else None)

    def diag(self, Z: np.ndarray) -> np.ndarray:
        return np.full(Z.shape[0], self.variance)

    def diag_grad(self, Z: np.ndarray) -> np.ndarray:
        return np.zeros_like(Z)

    def mean(self, Z: np.ndarray) -> np.ndarray:
        K, _ = self.cross(Z)
        return K @ self.alpha

    def mean_one(self, z: np.ndarray) -> np.ndarray:
        zs = (z - self.shift) * self.inv_ell
        e = zs @ self.XsT
        e += self.c - 0.5 * (zs @ zs)
        np.exp(e, out=e)
        return self.alphaT @ e

    @property
    def AX(self) -> np.ndarray:
        """``AX[n, d*q + j] = alpha[n, d] X[n, j]``, (N, D*q): sum_n k_sn alpha_nd X_nj = K @ AX."""
        if self._AX is None:
            N = self.X.shape[0]
            self._AX = (self.alpha[:, :, None] * self.X[:, None, :]).reshape(N, self.D * self.q)
        return self._AX

    def mean_grad(self, Z: np.ndarray, K: np.ndarray) -> np.ndarray:
        # dk(z, x_n)/dz_j = -k (z_j - x_nj) / ell_j^2
        S = Z.shape[0]
        KA = K @ self.alpha  # (S, D)
        KAX = (K @ self.AX).reshape(S, self.D, self.q)
        out = KA[:, :, None] * Z[:, None, :]
        out -= KAX
        out *= -self.inv_ell2
        return out

    def rowwise_grad(self, Z: np.ndarray, K: np.ndarray, B: np.ndarray) -> np.ndarray:
        G = B * K  # (S, N)
        out = G.sum(1)[:, None] * Z
        out -= G @ self.X
        out *= -self.inv_ell2
        return out


class _PreparedLinear(PreparedKernel):
    """A :class:`LinearPart` bound to ``X``, ``alpha``: ``k(Z, X) @ alpha = Z @ A + a0``
    with ``A = diag(w) X^T alpha (q, D)``, ``a0 = b sum_n alpha_n``."""

    cacheless = True

    def __init__(self, part: LinearPart, X: np.ndarray, alpha: np.ndarray):
        self.X = X
        self.alpha = alpha
        self.w = np.asarray(part.weights, dtype=np.float64)
        self.b = float(part.bias)
        self.XwT = np.ascontiguousarray((X * self.w).T)  # (q, N)
        self.Xw1_f = np.asfortranarray(np.hstack([X * self.w, np.full((X.shape[0], 1), self.b)]))  # (N, q+1)
        self.A = self.XwT @ alpha
        self.a0 = self.b * alpha.sum(0)

    def cross(self, Z: np.ndarray, keep_cache: bool = True):
        K = Z @ self.XwT
        K += self.b
        return K, None

    def add_cross_into(self, Z: np.ndarray, K: np.ndarray) -> np.ndarray:
        S, q = Z.shape
        if S < 16 or not K.flags.c_contiguous:
            K += Z @ self.XwT
            K += self.b
            return K
        # K^T (N, S), Fortran view of K, += [X w, b] @ [Z, 1]^T: one BLAS call, no temporary
        Z1 = np.empty((S, q + 1), order="F")
        Z1[:, :q] = Z
        Z1[:, q] = 1.0
        KT = _blas.dgemm(1.0, self.Xw1_f, Z1, beta=1.0, c=K.T, trans_b=1, overwrite_c=1)
        return KT.T

    def diag(self, Z: np.ndarray) -> np.ndarray:
        return (Z * Z) @ self.w + self.b

    def diag_grad(self, Z: np.ndarray) -> np.ndarray:
        return 2.0 * Z * self.w

    def mean(self, Z: np.ndarray) -> np.ndarray:
        out = Z @ self.A
        out += self.a0
        return out

    def mean_one(self, z: np.ndarray) -> np.ndarray:
        return z @ self.A + self.a0

    def mean_grad(self, Z: np.ndarray, cache) -> np.ndarray:
        return np.broadcast_to(self.A.T[None], (Z.shape[0],) + self.A.T.shape)

    def rowwise_grad(self, Z: np.ndarray, cache, B: np.ndarray) -> np.ndarray:
        return (B @ self.X) * self.w


class PreparedSum(PreparedKernel):
    """The sum of prepared kernels ``parts`` (a list); cacheless parts are added last,
    into the others' ``K``."""

    def __init__(self, parts):
        self.parts = list(parts)

    def cross(self, Z: np.ndarray, keep_cache: bool = True):
        order = sorted(range(len(self.parts)), key=lambda i: self.parts[i].cacheless)
        if not keep_cache:
            K, _ = self.parts[order[0]].cross(Z, keep_cache=False)
            for i in order[1:]:
                K = self.parts[i].add_cross_into(Z, K)
            return K, None
        caches = [None] * len(self.parts)
        K = None
        for i in order:
            p = self.parts[i]
            if K is not None and p.cacheless:
                K = p.add_cross_into(Z, K)
                continue
            Kp, caches[i] = p.cross(Z)
            if K is None:
                K = Kp.copy() if p.aliases_cache else Kp
            else:
                K += Kp
        return K, caches

    def diag(self, Z):
        out = self.parts[0].diag(Z)
        for p in self.parts[1:]:
            out = out + p.diag(Z)
        return out

    def diag_grad(self, Z):
        out = self.parts[0].diag_grad(Z)
        for p in self.parts[1:]:
            out = out + p.diag_grad(Z)
        return out

    def mean(self, Z):
        out = self.parts[0].mean(Z)
        for p in self.parts[1:]:
            out += p.mean(Z)
        return out

    def mean_one(self, z):
        out = self.parts[0].mean_one(z)
        for p in self.parts[1:]:
            out = out + p.mean_one(z)
        return out

    def mean_grad(self, Z, caches):
        out = None
        for p, c in zip(self.parts, caches):
            g = p.mean_grad(Z, c)
            out = np.array(g) if out is None else out.__iadd__(g)
        return out

    def rowwise_grad(self, Z, caches, B):
        out = None
        for p, c in zip(self.parts, caches):
            g = p.rowwise_grad(Z, c, B)
            out = g if out is None else out + g
        return out


def prepare_part(part, X: np.ndarray, alpha: np.ndarray) -> PreparedKernel:
    """The fast preparation of one described part (:class:`RBFPart` or :class:`LinearPart`)."""
    if isinstance(part, RBFPart):
        return _PreparedRBF(part, X, alpha)
    if isinstance(part, LinearPart):
        return _PreparedLinear(part, X, alpha)
    raise ValueError(f"part: expected an RBFPart or LinearPart, got {type(part).__name__}")


def prepare_description(description, X: np.ndarray, alpha: np.ndarray) -> PreparedKernel:
    """The sum of the described parts, prepared (a single part is not wrapped in a sum)."""
    pieces = [prepare_part(p, X, alpha) for p in description]
    return pieces[0] if len(pieces) == 1 else PreparedSum(pieces)
