r"""GP experts stacked into padded arrays: predictions of many experts with a few numpy calls.

A mixture of GP experts (:mod:`gpfactors.models.mixture_predictor`) evaluates, at every
query, each expert whose gate is not negligible. Calling each expert's own predictor
costs a dozen small numpy calls per expert, which dominates a prediction step of
experts of ``N_max`` ~ 100-300 points. :class:`ExpertStack` holds every expert's
precomputed quantities — ``alpha_j = K_j^{-1} Y_j``, the inverse Cholesky factor
``L_j^{-1}`` (``K_j = L_j L_j^T``), the kernel's scaled inputs — in arrays of shape
``(J, M, ...)`` padded to ``M = max_j N_j``. No factorization happens at prediction time.

Every quantity a query needs before the solves is linear in the features
``f(z) = [u, u*u, 1]`` (``u = z - center``, a fixed centre): the RBF exponents
``log s2 - |(z - x_m)/ell|^2 / 2`` of every expert's points, the linear kernel parts
``z . (w x_m) + b`` and the prior variances ``k_j(z, z)``. So one product
``f(Z) @ columns`` (``columns: (2q+1, C)``, :attr:`ExpertStack.columns`; a mixture
appends its gate exponents) gives them for all experts at once; then one ``exp``, and
per queried expert one product with ``alpha_j`` (the mean) and one with ``L_j^{-T}``
(the variance ``k(z,z) + sigma_j^2 - ||L_j^{-1} k_j(z)||^2``) — or one stacked product
each when every expert is queried.

Padding is exact: padded rows of ``alpha_j`` and ``L_j^{-T}`` are zero and padded
kernel entries are ``exp(-1e300) = 0``. Expanding the squares around ``center``
instead of each expert's own mean changes the exponents by round-off only, so results
agree with :class:`gpfactors.models.gp.ExactGPPredictor` to ~1e-13 (tested at 1e-9).

Supported kernels: one RBF-ARD (:class:`~gpfactors.models.kernels.NumpyRBF`) plus any
number of linear parts (:class:`~gpfactors.models.kernels.NumpyLinear`), or linear
parts alone — the kernels of the cloth models. :func:`stackable` says whether a list of
experts qualifies; other experts keep the per-expert path.
"""

from __future__ import annotations

import math

import numpy as np

from gpfactors.models.kernels import NumpyLinear, NumpyRBF, NumpySum

__all__ = ["ExpertStack", "stackable"]

#: exponent of a padded kernel entry (exp of it is exactly 0, and never inf * 0)
_PAD_EXPONENT = -1e300
_ONE = np.ones(1)


def _kernel_parts(kernel):
    """``(rbf or None, [linear parts])`` of a numpy kernel, or None if not of the supported form."""
    parts = kernel.parts if isinstance(kernel, NumpySum) else [kernel]
    rbfs = [p for p in parts if type(p) is NumpyRBF]
    lins = [p for p in parts if type(p) is NumpyLinear]
    if len(rbfs) + len(lins) != len(parts) or len(rbfs) > 1:
        return None
    return (rbfs[0] if rbfs else None), lins


def stackable(experts) -> bool:
    """Whether ``experts`` (a list of :class:`~gpfactors.models.gp.ExactGPPredictor`) can be
    stacked: every kernel of the supported form, all with an RBF part or all without, same
    input and output dimensions."""
    kinds = set()
    for e in experts:
        if not all(hasattr(e, a) for a in ("kernel", "X", "alpha", "L_inv", "noise_var", "inv_w2", "mean_offset")):
            return False
        parts = _kernel_parts(e.kernel)
        if parts is None:
            return False
        kinds.add(parts[0] is not None)
    return len(kinds) == 1 and len({(e.input_dim, e.output_dim) for e in experts}) == 1


class ExpertStack:
    """``J`` exact GP experts as padded stacked arrays (see the module docstring).

    Parameters
    ----------
    experts : list of ExactGPPredictor
        ``J`` experts with :func:`stackable` kernels, inputs ``(N_j, q)``, outputs ``D``.
    center : (q,) array or None
        The expansion point of the features (default: the mean of all experts' inputs).

    Attributes
    ----------
    n_experts, input_dim, output_dim, max_points : int
        ``J``, ``q``, ``D`` and ``M = max_j N_j``.
    sizes : (J,) int array
        ``N_j``.
    center : (q,)
    columns : (2q+1, C) array
        Feature columns: ``features(Z) @ columns`` = ``[RBF exponents (J*M) | linear kernel
        parts (J*M, only with linear parts) | k_j(z, z) (J)]``.
    """

    def __init__(self, experts, center=None):
        experts = list(experts)
        if not experts or not stackable(experts):
            raise ValueError("experts: expected a non-empty list of ExactGPPredictor with RBF(+linear) kernels "
                             "(see gpfactors.models.expert_stack.stackable)")
        J = len(experts)
        q, D = int(experts[0].input_dim), int(experts[0].output_dim)
        sizes = np.array([e.X.shape[0] for e in experts], dtype=np.int64)
        M = int(sizes.max())
        self.n_experts, self.input_dim, self.output_dim, self.max_points = J, q, D, M
        self.sizes = sizes
        if center is None:
            center = np.concatenate([np.asarray(e.X, dtype=np.float64) for e in experts]).mean(0)
        self.center = np.asarray(center, dtype=np.float64).reshape(q).copy()
        s0 = self.center
        self.has_rbf = _kernel_parts(experts[0].kernel)[0] is not None
        lin_w = np.zeros((J, q))
        lin_b = np.zeros(J)
        for j, e in enumerate(experts):
            for lin in _kernel_parts(e.kernel)[1]:
                lin_w[j] += lin.w
                lin_b[j] += lin.b
        self.has_linear = bool(np.any(lin_w) or np.any(lin_b))
        rbf_cols = np.zeros((2 * q + 1, J, M))
        rbf_cols[2 * q] = _PAD_EXPONENT
        lin_cols = np.zeros((2 * q + 1, J, M))
        diag_cols = np.zeros((2 * q + 1, J))
        self.alpha = np.zeros((J, M, D))
        self.LinvT = np.zeros((J, M, M))  # L_j^{-T}: k (S, M) @ LinvT = (L^{-1} k^T)^T
        self.noise_var = np.zeros(J)
        self.inv_w2 = np.zeros((J, D))
        self.offset = np.zeros((J, D))
        for j, e in enumerate(experts):
            n = int(sizes[j])
            X = np.asarray(e.X, dtype=np.float64)
            rbf = _kernel_parts(e.kernel)[0]
            if rbf is not None:
                # zs = (u - d) r, Xs = (x - s_j) r; exponent = zs.Xs - |zs|^2/2 + log s2 - |Xs|^2/2
                #    = u.(r Xs + d r^2) + (u*u).(-r^2/2) + [log s2 - |Xs|^2/2 - d.(r Xs) - |d r|^2/2]
                r = rbf.inv_ell
                sj = X.mean(0)
                d = sj - s0
                Xs = (X - sj) * r
                rbf_cols[:q, j, :n] = (Xs * r + d * r * r).T
                rbf_cols[q:2 * q, j, :n] = (-0.5 * r * r)[:, None]
                rbf_cols[2 * q, j, :n] = (math.log(rbf.variance) - 0.5 * (Xs * Xs).sum(1) - (Xs * r) @ d
                                          - 0.5 * float(((d * r) ** 2).sum()))
                diag_cols[2 * q, j] += rbf.variance
            # linear: z.(w x) + b = u.(w x) + [s0.(w x) + b];  k(z,z) = (u*u).w + u.(2 s0 w) + s0.(s0 w) + b
            Xw = X * lin_w[j]
            lin_cols[:q, j, :n] = Xw.T
            lin_cols[2 * q, j, :n] = Xw @ s0 + lin_b[j]
            diag_cols[:q, j] += 2.0 * s0 * lin_w[j]
            diag_cols[q:2 * q, j] += lin_w[j]
            diag_cols[2 * q, j] += float(s0 @ (s0 * lin_w[j])) + lin_b[j]
            self.alpha[j, :n] = e.alpha
            self.LinvT[j, :n, :n] = np.asarray(e.L_inv).T
            self.noise_var[j] = float(e.noise_var)
            self.inv_w2[j] = e.inv_w2
            self.offset[j] = e.mean_offset
        JM = J * M
        parts = ([rbf_cols.reshape(2 * q + 1, JM)] if self.has_rbf else []) + \
                ([lin_cols.reshape(2 * q + 1, JM)] if self.has_linear else []) + [diag_cols]
        self.columns = np.ascontiguousarray(np.hstack(parts))
        self.n_columns = self.columns.shape[1]
        self._any_offset = bool(np.any(self.offset))
        self._alpha_flat = self.alpha.reshape(J * M, D)

    def features_one(self, z: np.ndarray) -> np.ndarray:
        """:meth:`features` of one point ``z: (q,)`` -> ``(2q+1,)``."""
        u = z - self.center
        return np.concatenate((u, u * u, _ONE))

    def features(self, Z: np.ndarray) -> np.ndarray:
        """``[u, u*u, 1]`` with ``u = Z - center``: ``Z: (S, q)`` -> ``(S, 2q+1)``."""
        S, q = Z.shape
        F = np.empty((S, 2 * q + 1))
        u = F[:, :q]
        np.subtract(Z, self.center, out=u)
        np.multiply(u, u, out=F[:, q:2 * q])
        F[:, 2 * q] = 1.0
        return F

    def kernel_rows(self, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """From ``E = features(Z) @ columns`` (``(S, n_columns)``, may be a column slice of a
        bigger product; overwritten) -> ``K: (S, J, M)`` kernel rows ``k_j(z_s, x_m)`` (0 at
        padded m) and ``kzz: (S, J)`` prior variances ``k_j(z_s, z_s)``."""
        S = E.shape[0]
        J, M = self.n_experts, self.max_points
        JM = J * M
        if self.has_rbf:
            K = E[:, :JM]
            np.exp(K, out=K)
            if self.has_linear:
                K += E[:, JM:2 * JM]
        else:
            K = E[:, :JM]
        return K.reshape(S, J, M), E[:, self.n_columns - J:]

    def mixture(self, K: np.ndarray, kzz: np.ndarray, P: np.ndarray, with_var: bool = True
                ) -> tuple[np.ndarray, np.ndarray | None]:
        """Eq. 20 from kernel rows ``K: (S, J, M)``, prior variances ``kzz: (S, J)`` and gates
        ``P: (S, J)`` -> ``mean, var: (S, D)`` (``var`` None with ``with_var=False``).

        Experts with a zero gate in every row are not evaluated; an expert evaluated for a
        row where its gate is 0 adds exactly 0. The latent variances are clamped at 0
        against round-off, as in ExactGPPredictor.
        """
        S, J = P.shape
        act = np.flatnonzero(P.max(0) > 0)
        every = act.size == J
        PK = K * P[:, :, None] if every else None
        if every:
            mean = PK.reshape(S, -1) @ self.alpha.reshape(J * self.max_points, self.output_dim)
        else:
            mean = np.zeros((S, self.output_dim))
            for j in act:
                mean += (K[:, j, :] * P[:, j:j + 1]) @ self.alpha[j]
        if self._any_offset:
            mean += P @ self.offset
        if not with_var:
            return mean, None
        if every:
            Kt = K.transpose(1, 0, 2) if S > 1 else K.reshape(J, 1, self.max_points)
            V = np.matmul(Kt, self.LinvT)  # (J, S, M)
            lat = kzz - np.einsum("jsm,jsm->sj", V, V)
        else:
            lat = np.zeros((S, J))
            for j in act:
                V = K[:, j, :] @ self.LinvT[j]
                lat[:, j] = kzz[:, j] - np.einsum("sm,sm->s", V, V)
        np.maximum(lat, 0.0, out=lat)
        lat += self.noise_var
        lat *= P
        lat *= P
        var = lat @ self.inv_w2
        return mean, var

    def mixture_one(self, E: np.ndarray, p: np.ndarray, with_var: bool = True
                    ) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`mixture` for one query (the rollout and single-factor path, fewer numpy
        calls): ``E: (n_columns,)`` = ``features_one(z) @ columns`` (overwritten), gates
        ``p: (J,)`` -> ``mean, var: (D,)``. Only the experts with ``p > 0`` are evaluated."""
        J, M = self.n_experts, self.max_points
        JM = J * M
        kzz = E[E.size - J:]
        act = np.flatnonzero(p)
        if act.size == J:
            k = E[:JM]
            if self.has_rbf:
                np.exp(k, out=k)
                if self.has_linear:
                    k += E[JM:2 * JM]
            pk = k * np.repeat(p, M)
            mean = pk @ self._alpha_flat
            if with_var:
                V = np.matmul(k.reshape(J, 1, M), self.LinvT)
                lat = kzz - np.einsum("jsm,jsm->j", V, V)
        else:
            alpha, LinvT = self.alpha, self.LinvT
            lat = np.zeros(J) if with_var else None
            mean = np.zeros(self.output_dim)
            for j in act:
                lo = j * M
                kj = E[lo:lo + M]
                if self.has_rbf:
                    np.exp(kj, out=kj)
                    if self.has_linear:
                        kj += E[JM + lo:JM + lo + M]
                mean += p[j] * (kj @ alpha[j])
                if with_var:
                    V = kj @ LinvT[j]
                    lat[j] = kzz[j] - V @ V
        if self._any_offset:
            mean += p @ self.offset
        if not with_var:
            return mean, None
        np.maximum(lat, 0.0, out=lat)
        lat += self.noise_var
        lat *= p * p
        return mean, lat @ self.inv_w2

    def means_vars(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every expert's predictive mean and (new-output) variance at ``Z: (S, q)`` ->
        ``means, vars: (J, S, D)`` (the per-expert view; for tests and diagnostics)."""
        K, kzz = self.kernel_rows(self.features(Z) @ self.columns)
        J, S = self.n_experts, Z.shape[0]
        means = np.empty((J, S, self.output_dim))
        var = np.empty_like(means)
        for j in range(J):
            means[j] = K[:, j, :] @ self.alpha[j] + self.offset[j]
            V = K[:, j, :] @ self.LinvT[j]
            lat = np.maximum(kzz[:, j] - np.einsum("sm,sm->s", V, V), 0.0) + self.noise_var[j]
            var[j] = lat[:, None] * self.inv_w2[j]
        return means, var
