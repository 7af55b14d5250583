"""A small deterministic smooth GPPredictor for factor tests (a real function, not a mock).

    mean(z) = tanh(z A + b)                      (S, D)
    var(z)  = v0 + v1 * sigmoid(z B)             (S, D), positive and input dependent
"""

from __future__ import annotations

import numpy as np


class AnalyticPredictor:
    """Implements the GPPredictor protocol exactly with closed-form Jacobians."""

    def __init__(self, input_dim: int, output_dim: int, seed: int = 0, v0: float = 0.05, v1: float = 0.2):
        rng = np.random.default_rng(seed)
        self.input_dim, self.output_dim = input_dim, output_dim
        self.A = rng.normal(scale=0.7, size=(input_dim, output_dim))
        self.b = rng.normal(scale=0.3, size=output_dim)
        self.B = rng.normal(scale=0.7, size=(input_dim, output_dim))
        self.v0, self.v1 = v0, v1

    def mean_var(self, Z):
        Z = np.asarray(Z, dtype=np.float64)
        mean = np.tanh(Z @ self.A + self.b)
        var = self.v0 + self.v1 / (1.0 + np.exp(-(Z @ self.B)))
        return mean, var

    def mean_var_jacobian(self, Z):
        Z = np.asarray(Z, dtype=np.float64)
        mean = np.tanh(Z @ self.A + self.b)
        sig = 1.0 / (1.0 + np.exp(-(Z @ self.B)))
        var = self.v0 + self.v1 * sig
        dmean = (1.0 - mean**2)[:, :, None] * self.A.T[None]
        dvar = (self.v1 * sig * (1.0 - sig))[:, :, None] * self.B.T[None]
        return mean, var, dmean, dvar
