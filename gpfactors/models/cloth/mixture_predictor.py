r"""Gate-weighted mixture of GP experts as one predictor (the cloth paper's Eq. 20).

Each expert j predicts ``N(mu_j(z), sigma_j^2(z))`` per output; the gates ``P(j | z)``
are the normalized local occupancies of :func:`gpfactors.models.cloth.gating.log_gates`. The
experts' predictions are treated as independent Gaussian variables and summed with the
gate weights, so

.. math:: y(z) \sim \mathcal{N}\Big(\sum_j P(j|z)\, \mu_j(z),\ \sum_j P(j|z)^2\, \sigma_j^2(z)\Big).

Gates are computed in the log domain and never divide two vanishing sums (see
:mod:`gpfactors.models.cloth.gating`): far from all training inputs the gate mass collapses
onto the expert of the nearest training input — the documented fallback. Experts whose
gate is below ``min_gate`` (default 1e-4) at a queried input are not evaluated there
and the remaining gates are renormalized. With ``delta`` the dropped gate mass at z
(at most ``(K - 1) * min_gate``; :meth:`MixtureGPPredictor.gates` returns it with
``return_dropped=True``) the truncated mean differs from the exact Eq. 20 by

.. math:: |\mu' - \mu| = \delta\, |\bar\mu_{kept} - \bar\mu_{dropped}|
          \le \delta \,(\max_j \mu_j - \min_j \mu_j)

per output (the gate-weighted means of the kept and of the dropped experts), and the
variance by at most ``((1 - delta)^-2 - 1) * sum_kept P_j^2 sigma_j^2
+ sum_dropped P_j^2 sigma_j^2`` (exact gates ``P_j``; tested); ``min_gate=0`` keeps every
expert. Its effect on held-out accuracy on the cloth data is in BENCHMARKS.md, section
cloth_scaling. :class:`~gpfactors.models.cloth.mocgpdm.MoCGPDM` uses a larger
``min_gate`` by default (1-2 experts per query; see its docstring). The largest gate of a query is always kept. So a prediction costs the gates (linear in
the number of training points) plus a bounded number of experts of at most ``N_max``
points each.

Speed: where every expert is an :class:`~gpfactors.models.gp.predictor.ExactGPPredictor` whose
kernel describes itself as one RBF part plus linear parts (the cloth models' experts;
:func:`~gpfactors.models.cloth.expert_stack.stackable`) the experts are stacked
(:class:`~gpfactors.models.cloth.expert_stack.ExpertStack`, precomputed ``alpha`` and inverse
Cholesky factors) and ``mean``, ``mean_var`` and ``mean_one`` first compute the gates —
one product of the features ``[u, 1, u*u]`` with precomputed gate columns gives every
training input's exponent ``-|z - x_i|^2 / (2 phi^2) <= 0`` (no max-shift needed: it
cannot overflow; for a query where every term underflows, below 1e-280 in total, its
gates are recomputed in the max-shifted log domain, and a query whose features overflow,
``|z|`` beyond about 1e154, takes the per-expert path), one ``exp``, one
``np.add.reduceat`` over label-sorted inputs (a batch of queries leaves out each
query's common term of the exponents, ``-|u / phi|^2 / 2``, which the normalization
cancels: its product is over ``[u, 1]`` only, and a query whose sum then overflows,
``|u / phi|`` beyond about 37, takes the log-domain path as well) — and then evaluate
only the selected experts, with a few batched numpy calls each (a batch: each expert at
the rows where it is selected only) — the same numbers to round-off (tested at 1e-9 against the
per-expert path, ``stacked=False``). ``mean_var_jacobian`` (factor linearization) keeps
the per-expert path. :meth:`MixtureGPPredictor.mean_batch` is ``mean`` without the input
checks (batched rollouts).

:class:`MixtureGPPredictor` implements :class:`gpfactors.factors.protocols.GPPredictor`,
so a trained mixture exports the same GTSAM factors as one GP.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from gpfactors.models.cloth.expert_stack import ExpertStack, stackable
from gpfactors.models.gp.prepared import exp_inplace
from gpfactors.models.gp.predictor import mean_and_jacobian
from gpfactors.models.gp.regression import check_inputs

__all__ = ["MixtureGPPredictor", "combine_expert_predictions"]

_FLOAT_MAX = sys.float_info.max


def combine_expert_predictions(gates: np.ndarray, means: np.ndarray, variances: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 20: ``gates: (S, K)`` (rows sum to 1), ``means, variances: (K, S, D)`` ->
    ``mean: (S, D) = sum_j P_j mu_j`` and ``var: (S, D) = sum_j P_j^2 sigma_j^2``."""
    gates = np.asarray(gates, dtype=np.float64)
    means = np.asarray(means, dtype=np.float64)
    variances = np.asarray(variances, dtype=np.float64)
    if means.shape != variances.shape or means.ndim != 3 or gates.shape != means.shape[1::-1]:
        raise ValueError(f"gates, means, variances: expected (S, K), (K, S, D), (K, S, D); "
                         f"got {gates.shape}, {means.shape}, {variances.shape}")
    mean = np.einsum("sk,ksd->sd", gates, means)
    var = np.einsum("sk,ksd->sd", gates ** 2, variances)
    return mean, var


class MixtureGPPredictor:
    """Mixture of GP experts (Eq. 20) behind the :class:`GPPredictor` interface.

    Parameters
    ----------
    experts : list of predictors
        Each with ``mean_var``, ``mean_var_jacobian``, ``mean_one`` and ``input_dim`` /
        ``output_dim`` (e.g. :class:`gpfactors.models.gp.predictor.ExactGPPredictor`), all alike.
    gate_inputs : (n, q) array
        The training inputs of the gates (every point of every expert).
    gate_labels : (n,) int array
        Expert of each gate input, in ``0 .. len(experts) - 1``.
    gate_lengthscales : (q,) array
        The gating kernel's ``phi`` (Eqs. 16-17).
    min_gate : float
        Gates below this are dropped and the rest renormalized (default 1e-4; 0 keeps
        every expert, the exact Eq. 20).
    stacked : bool
        Use the stacked fast path where the experts allow it (default True; False: one
        call per expert, the reference path).
    """

    def __init__(self, experts, gate_inputs, gate_labels, gate_lengthscales, min_gate: float = 1e-4,
                 stacked: bool = True):
        if not experts:
            raise ValueError("experts: expected at least one expert")
        self.experts = list(experts)
        self.input_dim = int(self.experts[0].input_dim)
        self.output_dim = int(self.experts[0].output_dim)
        for e in self.experts:
            if e.input_dim != self.input_dim or e.output_dim != self.output_dim:
                raise ValueError("experts: every expert must have the same input_dim and output_dim")
        self.gate_inputs = np.ascontiguousarray(gate_inputs, dtype=np.float64)
        self.gate_labels = np.asarray(gate_labels, dtype=np.int64)
        if self.gate_inputs.ndim != 2 or self.gate_inputs.shape[1] != self.input_dim:
            raise ValueError(f"gate_inputs: expected shape (n, {self.input_dim}), got {self.gate_inputs.shape}")
        if self.gate_labels.shape != (self.gate_inputs.shape[0],):
            raise ValueError(f"gate_labels: expected shape ({self.gate_inputs.shape[0]},), got {self.gate_labels.shape}")
        K = len(self.experts)
        if self.gate_labels.min() < 0 or self.gate_labels.max() >= K:
            raise ValueError(f"gate_labels: expected labels in 0..{K - 1}")
        self.gate_lengthscales = np.asarray(gate_lengthscales, dtype=np.float64).reshape(-1)
        if self.gate_lengthscales.shape != (self.input_dim,) or not (self.gate_lengthscales > 0).all():
            raise ValueError(f"gate_lengthscales: expected ({self.input_dim},) positive values")
        self.min_gate = float(min_gate)
        if not (math.isfinite(self.min_gate) and 0.0 <= self.min_gate < 1.0):
            raise ValueError(f"min_gate: expected a number in [0, 1), got {min_gate}")
        self.n_experts = K
        # log k(z, x_i) = zs . xs_i - |xs_i|^2 / 2 - |zs|^2 / 2 with zs = z / phi; the last term
        # is shared by every i and cancels in the normalized gates, so it is never computed
        self._inv = 1.0 / self.gate_lengthscales
        self._XsT = np.ascontiguousarray((self.gate_inputs * self._inv).T)  # (q, n)
        self._half_sq = 0.5 * (self._XsT ** 2).sum(0)  # (n,)
        self._onehot = np.zeros((self.gate_inputs.shape[0], K))
        self._onehot[np.arange(self.gate_labels.size), self.gate_labels] = 1.0
        # the gate inputs sorted by expert: expert j's are rows bounds[j]:bounds[j + 1]
        self._label_order = np.argsort(self.gate_labels, kind="stable")
        counts = np.bincount(self.gate_labels, minlength=K)
        self._label_bounds = np.concatenate([[0], np.cumsum(counts)])
        self._stack = None
        if stacked and stackable(self.experts) and counts.min() > 0:
            # the gate exponents are quadratic in z, so linear in the stack's features
            # [u, 1, u*u] (u = z - c): one product gives every point's
            # -|z - x_i|^2 / (2 phi^2) = u.(x_i - c)/phi^2 - |u/phi|^2/2 - |(x_i - c)/phi|^2/2,
            # all <= 0, so their exp never overflows and needs no max-shift (a shifted
            # fallback handles queries where every term underflows)
            stack = ExpertStack(self.experts, center=self.gate_inputs.mean(0))
            q = self.input_dim
            # gate columns sorted by expert, so that a gate is the sum of one contiguous run
            self._starts = self._label_bounds[:-1]
            inv2 = self._inv ** 2
            Xc = self.gate_inputs[self._label_order] - stack.center
            gate_cols = np.empty((2 * q + 1, self.gate_inputs.shape[0]))
            gate_cols[:q] = (Xc * inv2).T
            gate_cols[q] = -0.5 * (Xc * Xc) @ inv2
            gate_cols[q + 1:] = -0.5 * inv2[:, None]
            self._gate_cols = np.ascontiguousarray(gate_cols)
            # a batch's product: the features [u, 1] only (rows :q+1), without the query's
            # common term -|u/phi|^2/2, which the normalized gates cancel
            self._gate_cols_batch = self._gate_cols[:q + 1]
            self._stack = stack

    def _point_weights(self, Z: np.ndarray) -> np.ndarray:
        """Normalized gate weights of every training input, ``(S, n)`` (log domain, max-shifted)."""
        e = (Z * self._inv) @ self._XsT
        e -= self._half_sq
        e -= e.max(1, keepdims=True)
        np.exp(e, out=e)
        e /= e.sum(1, keepdims=True)
        return e

    def _check_Z(self, Z) -> np.ndarray:
        return check_inputs(Z, self.input_dim)

    @property
    def stacked(self) -> bool:
        """Whether predictions take the stacked fast path."""
        return self._stack is not None

    def _dropped(self, P: np.ndarray) -> np.ndarray:
        """Mask of the gates of normalized ``P: (S, K)`` to drop: below ``min_gate``, except
        each row's largest gate, which is always kept (with ``min_gate > 1/K`` every gate of
        a row could otherwise be below it)."""
        return (P < self.min_gate) & (P < P.max(1, keepdims=True))

    def _truncate(self, P: np.ndarray) -> np.ndarray:
        """Drop gates below ``min_gate`` of normalized ``P: (S, K)`` (never a row's largest)
        and renormalize (in place)."""
        P[self._dropped(P)] = 0.0
        P /= P.sum(1, keepdims=True)
        return P

    #: below this unnormalized gate mass the unshifted exponentials may have underflowed:
    #: the gates are recomputed with the max-shift (log-domain) instead
    _UNDERFLOW = 1e-280

    def _point_weights_stacked(self, F: np.ndarray) -> np.ndarray:
        """Unnormalized gates ``(S, K)`` from stack features ``F: (S, 2q+1)``, row s scaled
        by ``exp(|u_s / phi|^2 / 2)`` (the query's common factor, never computed; these
        exponents are at most ``|u_s / phi|^2 / 2``, so a row may overflow to inf far from
        the data)."""
        g = F[:, :self._gate_cols_batch.shape[0]] @ self._gate_cols_batch
        with np.errstate(over="ignore"):  # an overflowed row takes the log-domain path
            exp_inplace(g)
        return np.add.reduceat(g, self._starts, axis=1)  # gate columns are sorted by expert

    def _unusable(self, total: np.ndarray) -> np.ndarray:
        """Where the unnormalized gate sums ``total: (S,)`` of :meth:`_point_weights_stacked`
        cannot be normalized: overflowed, NaN (features that overflowed) or possibly
        underflowed (below ``_UNDERFLOW``)."""
        return ~((total >= self._UNDERFLOW) & (total <= _FLOAT_MAX))

    def _gates_log_domain(self, Z: np.ndarray) -> np.ndarray:
        """Normalized gates ``(S, K)`` by the max-shifted log-domain path (finite for every
        finite ``Z``): the fallback where the stacked gate sums underflow or overflow."""
        return self._point_weights(Z) @ self._onehot

    def _stacked_gates(self, Z: np.ndarray, F: np.ndarray) -> np.ndarray:
        """Normalized, truncated gates ``(S, K)`` of the stacked path at ``Z`` with features ``F``."""
        P = self._point_weights_stacked(F)
        total = P.sum(1)
        low = self._unusable(total)
        if low.any():
            total[low] = 1.0
            P[low] = self._gates_log_domain(Z[low])
        P /= total[:, None]
        return self._truncate(P)

    def _fast(self, Z: np.ndarray, with_var: bool):
        """The stacked path: gates first, then Eq. 20 from the selected experts (``Z``
        checked). Queries whose features overflow (``|z|`` beyond about 1e154) take the
        per-expert path."""
        F = self._stack.features(Z)
        if not np.isfinite(F[:, self.input_dim + 1:]).all():
            return self._per_expert(Z, with_var)
        return self._stack.predict(F, self._stacked_gates(Z, F), with_var=with_var)

    def _fast_one(self, z: np.ndarray, with_var: bool):
        """:meth:`_fast` for one point ``z: (q,)`` -> ``mean, var: (D,)`` (``var`` None
        without ``with_var``): the gates, then only the selected experts' kernel rows."""
        stack = self._stack
        f = stack.features_one(z)
        g = exp_inplace(f @ self._gate_cols)
        P = np.add.reduceat(g, self._starts)  # gate columns are sorted by expert
        p = P.tolist()
        total = sum(p)
        if not total >= self._UNDERFLOW:  # NaN included
            if not np.isfinite(f).all():  # features overflowed: the per-expert path
                m, v = self._per_expert(z[None], with_var)
                return m[0], (None if v is None else v[0])
            P = self._gates_log_domain(z[None])[0]
            p = P.tolist()
            total = sum(p)
        thr = min(self.min_gate * total, max(p))  # the largest gate is always kept
        active = [j for j, pj in enumerate(p) if pj >= thr and pj > 0.0]
        if len(active) == len(p):
            s = 1.0 / total
            P *= s
            return stack.predict_one(f, active, [pj * s for pj in p], P, with_var=with_var)
        if len(active) == 1:
            weights = [1.0]
        else:
            s = 1.0 / sum([p[j] for j in active])
            weights = [p[j] * s for j in active]
        if not with_var and len(active) < stack.all_experts_fraction * stack.n_experts:
            return stack.mean_one_selected(f, active, weights), None
        return stack.predict_one(f, active, weights, None, with_var=with_var)

    def gates(self, Z, return_dropped: bool = False):
        """``P(j | z)``: ``Z: (S, q)`` -> ``(S, K)``, rows summing to 1, after dropping gates
        below ``min_gate`` and renormalizing; with ``return_dropped`` also the dropped
        (pre-renormalization) gate mass per row, ``(S,)``."""
        Z = self._check_Z(Z)
        P = self._point_weights(Z) @ self._onehot
        dropped = np.where(self._dropped(P), P, 0.0).sum(1)
        self._truncate(P)
        return (P, dropped) if return_dropped else P

    def _gates_and_grad(self, Z):
        w = self._point_weights(Z)  # (S, n)
        P = w @ self._onehot  # (S, K)
        inv2 = self._inv ** 2
        Xi = self.gate_inputs * inv2  # (n, q)
        zi = Z * inv2  # (S, q)
        mean_g = w @ Xi - zi  # sum_i w_i g_i with g_i = d log k_i / dz = (x_i - z) / phi^2, (S, q)
        # dP_j = sum_{i in j} w_i g_i - P_j sum_i w_i g_i (one product per expert's rows)
        w_o, Xi_o, bounds = w[:, self._label_order], Xi[self._label_order], self._label_bounds
        dP = np.stack([w_o[:, a:b] @ Xi_o[a:b] for a, b in zip(bounds[:-1], bounds[1:])], axis=1)
        dP -= P[:, :, None] * (zi + mean_g)[:, None, :]
        drop = self._dropped(P)
        P[drop] = 0.0
        dP[drop] = 0.0
        # renormalize: P' = P / s, dP' = (dP - P' ds) / s
        s = P.sum(1, keepdims=True)
        ds = dP.sum(1)
        P /= s
        dP = (dP - P[:, :, None] * ds[:, None, :]) / s[:, :, None]
        return P, dP

    def _per_expert(self, Z: np.ndarray, with_var: bool):
        """The reference path: the gates, then each selected expert's own predictor at the
        rows where it is selected -> ``mean, var: (S, D)`` (``var`` None without ``with_var``)."""
        P = self.gates(Z)
        mean = np.zeros((Z.shape[0], self.output_dim))
        var = np.zeros_like(mean) if with_var else None
        for j in np.flatnonzero(P.max(0) > 0):
            rows = np.flatnonzero(P[:, j] > 0)
            p = P[rows, j][:, None]
            if with_var:
                m, v = self.experts[j].mean_var(Z[rows])
                var[rows] += p * p * v
            else:
                m = self.experts[j].mean(Z[rows])
            mean[rows] += p * m
        return mean, var

    def mean_var(self, Z) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 20 at ``Z: (S, q)`` -> ``mean: (S, D)``, ``var: (S, D)``."""
        Z = self._check_Z(Z)
        if self._stack is not None:
            if Z.shape[0] == 1:
                m, v = self._fast_one(Z[0], True)
                return m[None], v[None]
            return self._fast(Z, True)
        return self._per_expert(Z, True)

    def mean(self, Z) -> np.ndarray:
        """Mixture mean, ``Z: (S, q)`` -> ``(S, D)``."""
        Z = self._check_Z(Z)
        if self._stack is not None:
            return self._fast(Z, False)[0]
        return self._per_expert(Z, False)[0]

    def mean_batch(self, Z: np.ndarray) -> np.ndarray:
        """:meth:`mean` without the input checks, ``Z: (S, q)`` finite float64 -> ``(S, D)``
        (batched rollouts)."""
        if self._stack is not None:
            return self._fast(Z, False)[0]
        return self.mean(Z)

    def mean_one(self, z: np.ndarray) -> np.ndarray:
        """Mixture mean at one point ``z: (q,)`` -> ``(D,)`` (no input checks; rollouts)."""
        if self._stack is not None:
            return self._fast_one(z, False)[0]
        e = (z * self._inv) @ self._XsT
        e -= self._half_sq
        e -= e.max()
        np.exp(e, out=e)
        P = e @ self._onehot
        P /= P.sum()
        keep = np.flatnonzero((P >= self.min_gate) | (P == P.max()))
        if keep.size == 1:
            return self.experts[keep[0]].mean_one(z)
        w = P[keep] / P[keep].sum()
        out = w[0] * self.experts[keep[0]].mean_one(z)
        for wj, j in zip(w[1:], keep[1:]):
            out += wj * self.experts[j].mean_one(z)
        return out

    def _jacobians(self, Z, with_var: bool):
        """Eq. 20 at ``Z: (S, q)`` with input Jacobians (gate derivatives included) ->
        ``mean, var, dmean, dvar`` (``var``, ``dvar`` None without ``with_var``)."""
        Z = self._check_Z(Z)
        P, dP = self._gates_and_grad(Z)
        S, D, q = Z.shape[0], self.output_dim, self.input_dim
        mean = np.zeros((S, D))
        dmean = np.zeros((S, D, q))
        var = np.zeros((S, D)) if with_var else None
        dvar = np.zeros((S, D, q)) if with_var else None
        for j in np.flatnonzero(P.max(0) > 0):
            rows = np.flatnonzero(P[:, j] > 0)
            expert = self.experts[j]
            p = P[rows, j]
            dp = dP[rows, j, :]  # (s, q)
            if with_var:
                m, v, dm, dv = expert.mean_var_jacobian(Z[rows])
            else:
                m, dm = mean_and_jacobian(expert, Z[rows])
            mean[rows] += p[:, None] * m
            dmean[rows] += dp[:, None, :] * m[:, :, None] + p[:, None, None] * dm
            if with_var:
                var[rows] += (p * p)[:, None] * v
                dvar[rows] += 2.0 * (p[:, None, None] * dp[:, None, :]) * v[:, :, None] + (p * p)[:, None, None] * dv
        return mean, var, dmean, dvar

    def mean_jacobian(self, Z) -> tuple[np.ndarray, np.ndarray]:
        """``Z: (S, q)`` -> ``mean: (S, D)`` and its input Jacobian ``dmean: (S, D, q)`` of
        Eq. 20 (gate derivatives included), without the variances."""
        mean, _, dmean, _ = self._jacobians(Z, with_var=False)
        return mean, dmean

    def mean_var_jacobian(self, Z) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``Z: (S, q)`` -> ``mean, var: (S, D)`` and input Jacobians ``dmean, dvar: (S, D, q)``
        of Eq. 20 (gate derivatives included)."""
        return self._jacobians(Z, with_var=True)
