r"""GP experts stacked into shared arrays: predictions of a few selected experts with few numpy calls.

A mixture of GP experts (:mod:`gpfactors.models.cloth.mixture_predictor`) evaluates, at every
query, only the experts whose gate is not negligible. Calling each expert's own
predictor costs a dozen small numpy calls per expert, and for experts of a few hundred
points the fixed cost of each numpy call dominates a prediction step (see BENCHMARKS.md,
section cloth_scaling). :class:`ExpertStack` holds every expert's precomputed quantities in shared
arrays so that a selected expert costs about three calls. No factorization happens at
prediction time.

Every quantity a query needs before the solves is linear in the features
``f(z) = [u, 1, u*u]`` (``u = z - center``, a fixed centre): the RBF exponents
``log s2 - |(z - x_m)/ell|^2 / 2`` of an expert's points, the linear kernel parts
``z . (w x_m) + b`` and the prior variance ``k_j(z, z)``. Per selected expert ``j``:
ONE product ``f @ block_j`` gives them (plus a constant entry that is 1 after the
``exp``), one ``exp`` (and one add for the linear part), and ONE product
``[k_j, 1] @ W_j`` with the precomputed

.. math:: W_j = \begin{pmatrix} \alpha_j & L_j^{-T} \\ m_j & 0 \end{pmatrix}
          \quad (\alpha_j = K_j^{-1} (Y_j - m_j),\ K_j = L_j L_j^T)

gives the mean (offset included) and ``v_j = L_j^{-1} k_j`` at once; the variance is
``k_j(z,z) + sigma_j^2 - |v_j|^2`` (one ``vecdot`` for all selected experts). The gates
are computed first (by the mixture), so only selected experts' kernel rows and
exponentials are computed; with most experts selected one product over every expert's
columns replaces the per-expert ones, and with all selected one batched product over
the padded ``W`` (``(J, M+1, D+M)``, ``M = max_j N_j``; padded entries are exactly 0).
The mean-only path (rollouts) skips the linear kernel columns: their contribution to
the mean is linear in ``[u, 1]`` and precomputed as a ``(q+1, D)`` matrix per expert,
appended to ``[alpha_j; m_j]``, so that a selected expert's mean is ONE product
``f @ [kernel columns_j | u, 1 selectors]``, one ``exp`` of its kernel entries and ONE
product with ``[alpha_j; m_j; linear mean_j]`` (:meth:`ExpertStack.mean_one_selected`;
for a batch, :meth:`ExpertStack.predict_mean`, at the rows where the expert is
selected). Large arrays take torch's vectorised ``exp``
(:func:`gpfactors.models.gp.prepared.exp_inplace`).

The dense ``L_j^{-T}`` block is kept rather than a BLAS triangular product (``dtrmv``,
half the memory): experts of a few hundred points are cache-resident and the product
would cost one more call per expert (see BENCHMARKS.md, section cloth_scaling); CGPDM's
single N x N factor does use ``dtrmv`` for its single-query variance
(:func:`gpfactors.models.gp.predictor._trmm_lower`).

Expanding the squares around ``center`` instead of each expert's own mean changes the
exponents by round-off only, so results agree with
:class:`gpfactors.models.gp.predictor.ExactGPPredictor` to round-off (tested at 1e-9).

Supported kernels are read from each expert kernel's description
(:mod:`gpfactors.models.gp.kernel_parts`), never its class: one
:class:`~gpfactors.models.gp.kernel_parts.RBFPart` plus any number of
:class:`~gpfactors.models.gp.kernel_parts.LinearPart`, or linear parts alone — the kernels
of the cloth models, and any kernel that describes itself so. :func:`stackable` says
whether a list of experts qualifies; other experts (a kernel without a description)
keep the per-expert path, with the same predictions.
"""

from __future__ import annotations

import math

import numpy as np

from gpfactors.models.gp.kernel_parts import split_rbf_linear
from gpfactors.models.gp.prepared import exp_inplace

__all__ = ["ExpertStack", "stackable"]

#: exponent of a padded kernel entry (exp of it is exactly 0, and never inf * 0)
_PAD_EXPONENT = -1e300
_ONE = np.ones(1)


def _kernel_parts(kernel):
    """``(RBFPart or None, [LinearPart])`` from a numpy kernel's description, or None if it
    has none or is not one RBF part plus linear parts."""
    describe = getattr(kernel, "describe", None)
    return split_rbf_linear(describe() if describe is not None else None)


def stackable(experts) -> bool:
    """Whether ``experts`` (a list of :class:`~gpfactors.models.gp.predictor.ExactGPPredictor`) can be
    stacked: every kernel described as one RBF part plus linear parts (or linear parts
    alone), all with an RBF part or all without, same input and output dimensions."""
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
    """``J`` exact GP experts in shared arrays (see the module docstring).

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
        Feature columns of every expert: ``features(z) @ columns`` =
        ``[kernel part (J (M+1)) | linear part (J (M+1), only with an RBF and linear parts)
        | k_j(z, z) (J)]``. Expert ``j``'s run ``j (M+1) .. (j+1) (M+1)`` of the kernel part
        holds its ``N_j`` RBF exponents (or linear kernel values without an RBF part), one
        entry that is 1 after ``exp`` (the mean offset's), and padding (exponent
        ``-1e300``, 0 after ``exp``).
    """

    #: with at least this fraction of the experts selected, one product (and one exp) over
    #: every expert's columns replaces the per-expert ones (single-query path); the value
    #: is tuned on the cloth models (see BENCHMARKS.md, section cloth_scaling)
    all_experts_fraction = 0.75

    def __init__(self, experts, center=None):
        experts = list(experts)
        if not experts or not stackable(experts):
            raise ValueError("experts: expected a non-empty list of ExactGPPredictor whose kernels describe "
                             "themselves as one RBF part plus linear parts "
                             "(see gpfactors.models.cloth.expert_stack.stackable)")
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
                lin_w[j] += lin.weights
                lin_b[j] += lin.bias
        self.has_linear = bool(np.any(lin_w) or np.any(lin_b))
        split = self.has_rbf and self.has_linear  # exp of the RBF part, then + the linear part
        self._split = split
        M1 = M + 1
        R = J * M1
        self._R = R
        Fd = 2 * q + 1  # feature rows: u (q) | 1 | u*u (q)
        U, ONE, SQ = slice(0, q), q, slice(q + 1, Fd)
        width = (2 * R if split else R) + J
        columns = np.zeros((Fd, width))
        if self.has_rbf:
            columns[ONE, :R] = _PAD_EXPONENT
        # W_j = [[alpha_j | L_j^-T]; [m_j | 0]; 0-padding]: [k, 1, 0..] @ W_j = [mean_j | (L_j^-1 k)^T | 0..]
        self._W = np.zeros((J, M1, D + M))
        # the mean-only path skips the linear columns: sum_m k_lin(z, x_m) alpha_m = [u, 1] @ lin_mean[j]
        lin_mean = np.zeros((J, q + 1, D))
        self.noise_var = np.zeros(J)
        self.inv_w2 = np.zeros((J, D))
        self.offset = np.zeros((J, D))
        for j, e in enumerate(experts):
            n = int(sizes[j])
            X = np.asarray(e.X, dtype=np.float64)
            c = j * M1
            rbf = _kernel_parts(e.kernel)[0]
            Xw = X * lin_w[j]
            # linear: z.(w x) + b = u.(w x) + [s0.(w x) + b];  k(z,z) = (u*u).w + u.(2 s0 w) + s0.(s0 w) + b
            lin_const = Xw @ s0 + lin_b[j]
            if rbf is not None:
                # zs = (u - d) r, Xs = (x - s_j) r; exponent = zs.Xs - |zs|^2/2 + log s2 - |Xs|^2/2
                #    = u.(r Xs + d r^2) + (u*u).(-r^2/2) + [log s2 - |Xs|^2/2 - d.(r Xs) - |d r|^2/2]
                r = 1.0 / np.asarray(rbf.lengthscale, dtype=np.float64)
                sj = X.mean(0)
                d = sj - s0
                Xs = (X - sj) * r
                columns[U, c:c + n] = (Xs * r + d * r * r).T
                columns[SQ, c:c + n] = (-0.5 * r * r)[:, None]
                columns[ONE, c:c + n] = (math.log(rbf.variance) - 0.5 * (Xs * Xs).sum(1) - (Xs * r) @ d
                                         - 0.5 * float(((d * r) ** 2).sum()))
                columns[ONE, c + n] = 0.0  # exp(0) = 1
                if split:
                    columns[U, R + c:R + c + n] = Xw.T
                    columns[ONE, R + c:R + c + n] = lin_const
            else:
                columns[U, c:c + n] = Xw.T
                columns[ONE, c:c + n] = lin_const
                columns[ONE, c + n] = 1.0
            kzz = width - J + j  # prior variance column
            columns[U, kzz] = 2.0 * s0 * lin_w[j]
            columns[SQ, kzz] = lin_w[j]
            columns[ONE, kzz] = float(s0 @ (s0 * lin_w[j])) + lin_b[j] + (rbf.variance if rbf is not None else 0.0)
            alpha = np.asarray(e.alpha, dtype=np.float64)
            self._W[j, :n, :D] = alpha
            self._W[j, n, :D] = e.mean_offset
            self._W[j, :n, D:D + n] = np.asarray(e.L_inv).T
            if split:
                lin_mean[j, :q] = Xw.T @ alpha
                lin_mean[j, q] = lin_const @ alpha
            self.noise_var[j] = float(e.noise_var)
            self.inv_w2[j] = e.inv_w2
            self.offset[j] = e.mean_offset
        self.columns = np.ascontiguousarray(columns)
        self._kernel_columns = self.columns[:, :R]  # view (the mean-only path)
        self._W_mean = self._W[:, :, :D]  # view
        # each expert's own columns [kernel (N_j + 1) | linear (N_j + 1, if split) | k_j(z, z)], contiguous,
        # and views of W_j without the padding (BLAS reads them with a leading dimension)
        self._blocks, self._head, self._Wj, self._Wj_mean = [], [], [], []
        for j in range(J):
            lo, n = j * M1, int(sizes[j])
            parts = [self.columns[:, lo:lo + n + 1]] + ([self.columns[:, R + lo:R + lo + n + 1]] if split else []) + \
                    [self.columns[:, width - J + j:width - J + j + 1]]
            block = np.ascontiguousarray(np.hstack(parts))
            self._blocks.append(block)
            self._head.append(block[:, :n + 1])
            self._Wj.append(self._W[j, :n + 1, :D + n])
            self._Wj_mean.append(self._W[j, :n + 1, :D])
        self._lin_mean_flat = lin_mean.reshape(J, (q + 1) * D)
        # the mean-only path of expert j: f @ mhead_j = [kernel part (N_j + 1) | u, 1 (if split)], exp of the
        # first N_j + 1 entries (with an RBF part), then one product with mW_j = [alpha_j; m_j; lin_mean_j]
        self._mhead, self._mW = [], []
        self._n_exp = [int(n) + 1 if self.has_rbf else 0 for n in sizes]
        for j in range(J):
            n = int(sizes[j])
            head, W = self._head[j], self._Wj_mean[j]
            if split:
                selector = np.zeros((Fd, q + 1))
                selector[np.arange(q), np.arange(q)] = 1.0  # f @ selector = [u, 1], exactly
                selector[ONE, q] = 1.0
                head = np.hstack([head, selector])
                W = np.vstack([W, lin_mean[j]])
            self._mhead.append(np.ascontiguousarray(head))
            self._mW.append(np.ascontiguousarray(W))
        self._n = sizes.tolist()
        self._noise = self.noise_var.tolist()

    # -- features ----------------------------------------------------------------------
    def features_one(self, z: np.ndarray) -> np.ndarray:
        """:meth:`features` of one point ``z: (q,)`` -> ``(2q+1,)``."""
        u = z - self.center
        return np.concatenate((u, _ONE, u * u))

    def features(self, Z: np.ndarray) -> np.ndarray:
        """``[u, 1, u*u]`` with ``u = Z - center``: ``Z: (S, q)`` -> ``(S, 2q+1)``."""
        S, q = Z.shape
        F = np.empty((S, 2 * q + 1))
        u = F[:, :q]
        np.subtract(Z, self.center, out=u)
        F[:, q] = 1.0
        np.multiply(u, u, out=F[:, q + 1:])
        return F

    # -- one query ---------------------------------------------------------------------
    def predict_one(self, f: np.ndarray, active, weights, p: np.ndarray | None = None, with_var: bool = True
                    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Eq. 20 at one query from its features ``f: (2q+1,)`` (:meth:`features_one`), the
        selected experts ``active`` (list of indices) and their gates ``weights`` (list,
        summing to 1; optionally also as ``p: (J,)``, 0 for the others) -> ``mean, var:
        (D,)`` (``var`` None with ``with_var=False``). Only the selected experts' kernel rows
        are computed — or, with most experts selected, every expert's in one product (the
        others then have weight 0). The latent variances are clamped at 0 against
        round-off, as in ExactGPPredictor."""
        na = len(active)
        if na == self.n_experts:
            if p is None:
                p = np.array(weights)
            return self._predict_one_all(f, p, with_var)
        sizes, rbf = self._n, self.has_rbf
        M1 = self.max_points + 1
        # with many experts selected, one product (and exp) over every expert's columns
        E = None
        if na >= self.all_experts_fraction * self.n_experts:
            E = f @ (self.columns if with_var else self._kernel_columns)
            if rbf:
                np.exp(E[:self._R], out=E[:self._R])
                if with_var and self._split:
                    E[:self._R] += E[self._R:2 * self._R]
        if not with_var and E is None:
            return self.mean_one_selected(f, active, weights), None
        w = np.array(weights)
        if not with_var:
            rows = np.empty((len(active), self.output_dim))
            for i, j in enumerate(active):
                if E is None:
                    k = f @ self._head[j]
                    if rbf:
                        np.exp(k, out=k)
                else:
                    k = E[j * M1:j * M1 + sizes[j] + 1]
                np.dot(k, self._Wj_mean[j], out=rows[i])
            mean = w @ rows
            if self._split:
                q1 = self.input_dim + 1
                mean += f[:q1] @ (w @ self._lin_mean_flat[active]).reshape(q1, -1)
            return mean, None
        split = self._split
        D = self.output_dim
        out = np.zeros((len(active), D + self.max_points))  # rows [mean_j | (L_j^-1 k_j)^T | 0..]
        kzz = [0.0] * len(active)
        kz = None if E is None else E[E.size - self.n_experts:].tolist()
        for i, j in enumerate(active):
            n = sizes[j]
            if E is None:
                e = f @ self._blocks[j]
                k = e[:n + 1]
                if rbf:
                    np.exp(k, out=k)
                    if split:
                        k += e[n + 1:2 * n + 2]
                kzz[i] = float(e[-1])
            else:
                k = E[j * M1:j * M1 + n + 1]
                kzz[i] = kz[j]
            np.dot(k, self._Wj[j], out=out[i, :D + n])
        vv = np.vecdot(out[:, D:], out[:, D:]).tolist()
        noise = self._noise
        lat = [0.0] * self.n_experts
        for i, j in enumerate(active):
            lv = kzz[i] - vv[i]
            wi = weights[i]
            lat[j] = wi * wi * ((lv if lv > 0.0 else 0.0) + noise[j])
        return w @ out[:, :D], np.array(lat) @ self.inv_w2

    def mean_one_selected(self, f: np.ndarray, active, weights) -> np.ndarray:
        """Eq. 20's mean at one query from its features ``f: (2q+1,)``, the selected experts
        ``active`` (list of indices) and their gates ``weights`` (list, summing to 1) ->
        ``(D,)``: per expert one product with its kernel and linear columns, one ``exp``
        and one product with ``[alpha_j; m_j; linear mean]`` (the rollouts' path)."""
        out = None
        for j, w in zip(active, weights):
            e = f @ self._mhead[j]
            ne = self._n_exp[j]
            if ne:
                k = e[:ne]
                np.exp(k, out=k)
            if len(active) > 1:
                e *= w
            if out is None:
                out = e @ self._mW[j]
            else:
                out += e @ self._mW[j]
        return out

    def predict_mean(self, F: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Eq. 20's mean from features ``F: (S, 2q+1)`` and gates ``P: (S, J)`` (rows summing
        to 1, zeros where an expert is not selected) -> ``(S, D)``: each expert with a
        non-zero gate somewhere is evaluated at the rows where its gate is non-zero only."""
        S = F.shape[0]
        mean = np.zeros((S, self.output_dim))
        for j in np.flatnonzero(P.max(0) > 0).tolist():
            col = P[:, j]
            rows = np.flatnonzero(col > 0)
            every = rows.size == S
            E = (F if every else F[rows]) @ self._mhead[j]
            ne = self._n_exp[j]
            if ne:
                exp_inplace(E[:, :ne])
            M = E @ self._mW[j]
            M *= (col if every else col[rows])[:, None]
            if every:
                mean += M
            else:
                mean[rows] += M
        return mean

    def _predict_one_all(self, f, p, with_var):
        """:meth:`predict_one` with one product over every expert's columns, gates ``p: (J,)``."""
        J, D, R = self.n_experts, self.output_dim, self._R
        if not with_var:
            K = f @ self._kernel_columns
            if self.has_rbf:
                np.exp(K, out=K)
            mean = p @ np.matmul(K.reshape(J, 1, -1), self._W_mean).reshape(J, D)
            if self._split:
                q1 = self.input_dim + 1
                mean += f[:q1] @ (p @ self._lin_mean_flat).reshape(q1, -1)
            return mean, None
        E = f @ self.columns
        K = E[:R]
        if self.has_rbf:
            np.exp(K, out=K)
            if self._split:
                K += E[R:2 * R]
        O = np.matmul(K.reshape(J, 1, -1), self._W).reshape(J, -1)  # rows [mean_j | (L_j^-1 k_j)^T]
        vv = np.vecdot(O[:, D:], O[:, D:]).tolist()
        kzz = E[E.size - J:].tolist()
        noise = self._noise
        pl = p.tolist()
        lat = [0.0] * J
        for j in range(J):
            lv = kzz[j] - vv[j]
            lat[j] = pl[j] * pl[j] * ((lv if lv > 0.0 else 0.0) + noise[j])
        return p @ O[:, :D], np.array(lat) @ self.inv_w2

    # -- many queries ------------------------------------------------------------------
    def predict(self, F: np.ndarray, P: np.ndarray, with_var: bool = True
                ) -> tuple[np.ndarray, np.ndarray | None]:
        """Eq. 20 from features ``F: (S, 2q+1)`` (:meth:`features`) and gates ``P: (S, J)``
        (rows summing to 1, zeros where an expert is not selected) -> ``mean, var: (S, D)``
        (``var`` None with ``with_var=False``). Experts with a zero gate in every row are
        not evaluated; an expert evaluated for a row where its gate is 0 adds exactly 0."""
        if not with_var:
            return self.predict_mean(F, P), None
        S, D = F.shape[0], self.output_dim
        mean = np.zeros((S, D))
        lat = np.zeros((S, self.n_experts))
        for j in np.flatnonzero(P.max(0) > 0).tolist():
            K1, kzz = self._rows(F, j)
            O = K1 @ self._Wj[j]
            mean += O[:, :D] * P[:, j:j + 1]
            lat[:, j] = kzz - np.vecdot(O[:, D:], O[:, D:])
        np.maximum(lat, 0.0, out=lat)
        lat += self.noise_var
        lat *= P
        lat *= P
        return mean, lat @ self.inv_w2

    def _rows(self, F: np.ndarray, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Expert ``j``'s kernel rows with a trailing 1, ``(S, N_j + 1)``, and prior variances
        ``(S,)`` at features ``F: (S, 2q+1)``."""
        n = self._n[j]
        E = F @ self._blocks[j]
        K = E[:, :n + 1]
        if self.has_rbf:
            exp_inplace(K)
            if self._split:
                K += E[:, n + 1:2 * n + 2]
        return K, E[:, -1]

    def means_vars(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every expert's predictive mean and (new-output) variance at ``Z: (S, q)`` ->
        ``means, vars: (J, S, D)`` (the per-expert view; for tests and diagnostics)."""
        F = self.features(Z)
        J, S, D = self.n_experts, Z.shape[0], self.output_dim
        means = np.empty((J, S, D))
        var = np.empty_like(means)
        for j in range(J):
            K1, kzz = self._rows(F, j)
            O = K1 @ self._Wj[j]
            means[j] = O[:, :D]
            lat = np.maximum(kzz - np.vecdot(O[:, D:], O[:, D:]), 0.0) + self.noise_var[j]
            var[j] = lat[:, None] * self.inv_w2[j]
        return means, var
