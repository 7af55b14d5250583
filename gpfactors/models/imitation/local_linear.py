r"""Time-varying local linear dynamics of the imitation DBN: the forward model's mean per slice.

Every trial of a motion runs the same slices in the same order, so the transition of
slice t can be fitted to the tuples of the slices near t (as guided policy search's
time-varying linear dynamics). For each slice t = 0..T-1 a ridge regression

    s_{t+1} - [k_t; 0] ~ M_t^T [s_t; a_t] + b_t

on the tuples of all trials, each weighted by ``exp(-(t' - t)^2 / (2 width^2))`` (t' its
slice), with the inputs standardised over the data and the ridge penalty ``ridge`` on the
standardised slopes (the offsets unpenalised). ``ForwardModels`` uses it as the mean of
the forward model, the GPs fitted to what it leaves (``ForwardModelSettings.local_linear_width``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gpfactors.errors import NumericalError

__all__ = ["LinearMeanPredictor", "TimeVaryingLinear"]


@dataclass(frozen=True)
class TimeVaryingLinear:
    """Per-slice affine means: ``mean_t(z) = z @ M[t] + b[t] + [k_t; 0]``.

    M : (T, q, n) slopes on the raw inputs ``z = [s_t; a_t]: (q,)``; b : (T, n) offsets;
    skip : the latent kinematics' dimension d (the first d outputs predict a change of the
    first d inputs).
    """

    M: np.ndarray
    b: np.ndarray
    skip: int

    @classmethod
    def fit(cls, Z: np.ndarray, Y: np.ndarray, slices: np.ndarray, n_slices: int, width: float, ridge: float,
            skip: int) -> "TimeVaryingLinear":
        """Fit the T = ``n_slices`` slices' regressions to inputs ``Z: (N, q)``, next states
        ``Y: (N, n)`` of the tuples' slices ``slices: (N,)``, Gaussian weights of sd ``width``
        slices, ridge ``ridge`` (> 0); ``skip``: d (module docstring)."""
        Z = np.asarray(Z, dtype=np.float64)
        Y = np.asarray(Y, dtype=np.float64)
        slices = np.asarray(slices, dtype=np.float64)
        if Z.ndim != 2 or Y.ndim != 2 or Z.shape[0] != Y.shape[0] or slices.shape != (Z.shape[0],):
            raise ValueError(f"Z, Y, slices: expected (N, q), (N, n), (N,), got {Z.shape}, {Y.shape}, {slices.shape}")
        if Z.shape[0] < 1:
            raise ValueError("Z: expected at least one tuple")
        if not (np.isfinite(width) and width > 0):
            raise ValueError(f"width: expected > 0, got {width}")
        if not (np.isfinite(ridge) and ridge > 0):
            raise ValueError(f"ridge: expected > 0, got {ridge}")
        if isinstance(n_slices, bool) or int(n_slices) != n_slices or n_slices < 1:
            raise ValueError(f"n_slices: expected a positive integer, got {n_slices!r}")
        N, q = Z.shape
        target = Y.copy()
        target[:, :skip] -= Z[:, :skip]
        mu = Z.mean(0)
        sd = np.maximum(Z.std(0), 1e-6)
        X = np.hstack([(Z - mu) / sd, np.ones((N, 1))])
        penalty = np.diag(np.r_[np.full(q, float(ridge)), 1e-8])
        M, b = [], []
        for t in range(int(n_slices)):
            w = np.exp(-0.5 * ((slices - t) / width) ** 2)
            G = X.T @ (X * w[:, None]) + penalty
            W = np.linalg.solve(G, X.T @ (target * w[:, None]))          # (q + 1, n)
            M.append(W[:q] / sd[:, None])
            b.append(W[q] - (mu / sd) @ W[:q])
        M, b = np.stack(M), np.stack(b)
        if not (np.all(np.isfinite(M)) and np.all(np.isfinite(b))):
            raise NumericalError("TimeVaryingLinear.fit: the local regressions are not finite")
        return cls(M, b, int(skip))

    @property
    def n_slices(self) -> int:
        return int(self.M.shape[0])

    def mean(self, Z: np.ndarray, slices) -> np.ndarray:
        """``(S, n)`` means at ``Z: (S, q)`` of slices ``slices`` (int or ``(S,)``; clipped to
        0..T-1)."""
        Z = np.asarray(Z, dtype=np.float64)
        t = np.clip(np.broadcast_to(np.asarray(slices, dtype=np.intp), (Z.shape[0],)), 0, self.n_slices - 1)
        out = np.einsum("sq,sqn->sn", Z, self.M[t]) + self.b[t]
        out[:, :self.skip] += Z[:, :self.skip]
        return out

    def predictor(self, t: int, residual) -> "LinearMeanPredictor":
        """The forward predictor of slice ``t``: this mean plus ``residual`` (a ``GPPredictor``
        of the same inputs, fitted to what the mean leaves)."""
        t = min(max(int(t), 0), self.n_slices - 1)
        return LinearMeanPredictor(residual, self.M[t], self.b[t], self.skip)


class LinearMeanPredictor:
    """``mean(z) = z @ M + b + [z_{:skip}; 0] + residual.mean(z)``, ``var = residual.var``.

    Implements ``GPPredictor``: ``Z: (S, q)`` -> ``mean, var: (S, n)``, Jacobians
    ``(S, n, q)``. M : (q', n) with q' the first inputs of ``Z`` it acts on (the rest, such as
    a phase input, only the residual sees); b : (n,).
    """

    def __init__(self, residual, M: np.ndarray, b: np.ndarray, skip: int):
        self.residual = residual
        self.M = np.asarray(M, dtype=np.float64)
        self.b = np.asarray(b, dtype=np.float64)
        self.skip = int(skip)
        self.input_dim = int(residual.input_dim)
        self.output_dim = int(residual.output_dim)
        if self.M.shape[1] != self.output_dim or self.M.shape[0] > self.input_dim or self.b.shape != (self.output_dim,):
            raise ValueError(f"M, b: expected (q' <= {self.input_dim}, {self.output_dim}) and ({self.output_dim},), "
                             f"got {self.M.shape} and {self.b.shape}")

    def _affine(self, Z):
        q = self.M.shape[0]
        out = Z[:, :q] @ self.M + self.b
        out[:, :self.skip] += Z[:, :self.skip]
        return out

    def mean_var(self, Z):
        Z = np.asarray(Z, dtype=np.float64)
        mean, var = self.residual.mean_var(Z)
        return mean + self._affine(Z), var

    def mean_var_jacobian(self, Z):
        Z = np.asarray(Z, dtype=np.float64)
        mean, var, dmean, dvar = self.residual.mean_var_jacobian(Z)
        q = self.M.shape[0]
        dmean = dmean.copy()
        dmean[:, :, :q] += self.M.T[None]
        idx = np.arange(self.skip)
        dmean[:, idx, idx] += 1.0
        return mean + self._affine(Z), var, dmean, dvar
