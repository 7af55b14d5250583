"""Combinators of GP predictors for the imitation DBN's forward and backward models.

Both implement ``GPPredictor`` (``gpfactors.factors.protocols``): ``mean_var(Z: (S, q))
-> mean, var: (S, D)`` and ``mean_var_jacobian`` with Jacobians ``(S, D, q)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["ConcatPredictor", "FixedInputPredictor", "LastEvaluationPredictor", "ScaledVariancePredictor"]


class ConcatPredictor:
    """Several GP predictors side by side, with an optional identity skip per output.

    ``mean(z) = [p_1.mean(z), ..., p_n.mean(z)] + z[skip]`` (the skip only where
    ``skip[j] >= 0``: output j then predicts a *change* of input ``skip[j]``, e.g.
    ``k_{t+1} = k_t + f(s_t, a_t)``); ``var`` is the parts' concatenated. Implements
    ``GPPredictor``: ``Z: (S, q)`` -> ``mean, var: (S, D)``, Jacobians ``(S, D, q)``.
    """

    def __init__(self, parts: Sequence, skip: Sequence[int] | None = None):
        parts = list(parts)
        if not parts:
            raise ValueError("parts: expected at least one predictor")
        q = {int(p.input_dim) for p in parts}
        if len(q) != 1:
            raise ValueError(f"parts: all predictors must share input_dim, got {sorted(q)}")
        self.parts = parts
        self.input_dim = q.pop()
        self.output_dim = int(sum(p.output_dim for p in parts))
        skip = np.full(self.output_dim, -1) if skip is None else np.asarray(skip, dtype=np.intp)
        if skip.shape != (self.output_dim,) or skip.max() >= self.input_dim:
            raise ValueError(f"skip: expected ({self.output_dim},) input indices or -1, got {skip}")
        self.skip = skip
        self._out = np.nonzero(skip >= 0)[0]
        self._in = skip[self._out]

    def mean_var(self, Z):
        Z = np.asarray(Z, dtype=np.float64)
        outs = [p.mean_var(Z) for p in self.parts]
        mean = np.concatenate([o[0] for o in outs], axis=1)
        var = np.concatenate([o[1] for o in outs], axis=1)
        if self._out.size:
            mean[:, self._out] += Z[:, self._in]
        return mean, var

    def mean_var_jacobian(self, Z):
        Z = np.asarray(Z, dtype=np.float64)
        outs = [p.mean_var_jacobian(Z) for p in self.parts]
        mean, var, dmean, dvar = (np.concatenate([o[i] for o in outs], axis=1) for i in range(4))
        if self._out.size:
            mean[:, self._out] += Z[:, self._in]
            dmean[:, self._out, self._in] += 1.0
        return mean, var, dmean, dvar


class ScaledVariancePredictor:
    """A predictor with its predictive variance multiplied by ``scale`` (> 0).

    For MAP planning: with ``scale`` << 1 the forward model's factors become near-equality
    constraints ``s_{t+1} = mean(s_t, a_t)``, so the balance evidence on ``d_{t+1}`` acts on
    the actions through the GP mean instead of being absorbed by a free ``d_{t+1}`` (MAP
    has no belief over d to spread that evidence over, unlike NBP).
    """

    def __init__(self, predictor, scale: float):
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale: expected a positive number, got {scale}")
        self.predictor = predictor
        self.scale = float(scale)
        self.input_dim = predictor.input_dim
        self.output_dim = predictor.output_dim

    def mean_var(self, Z):
        mean, var = self.predictor.mean_var(Z)
        return mean, var * self.scale

    def mean_var_jacobian(self, Z):
        mean, var, dmean, dvar = self.predictor.mean_var_jacobian(Z)
        return mean, var * self.scale, dmean, dvar * self.scale


class LastEvaluationPredictor:
    """A predictor that keeps its last evaluation: called again at an equal ``Z`` it returns
    the same arrays without calling ``predictor`` (``mean_var`` is served from a kept
    ``mean_var_jacobian`` too).

    For two factors of one DBN on the same GP inputs, the dynamics factors and the
    expected-balance factors of MAP (``MAPSettings.expected_balance``): one forward-GP call
    per linearisation instead of two. The returned arrays are shared between the callers,
    which only read them.
    """

    def __init__(self, predictor):
        self.predictor = predictor
        self.input_dim = predictor.input_dim
        self.output_dim = predictor.output_dim
        self._Z = None
        self._out = None  # (mean, var, dmean or None, dvar or None)

    def _kept(self, Z, jacobian: bool):
        if self._out is None or (jacobian and self._out[2] is None):
            return None
        return self._out if np.array_equal(Z, self._Z) else None

    def mean_var(self, Z):
        kept = self._kept(Z, False)
        if kept is None:
            mean, var = self.predictor.mean_var(Z)
            self._Z, self._out = np.array(Z, dtype=np.float64), (mean, var, None, None)
            return mean, var
        return kept[0], kept[1]

    def mean_var_jacobian(self, Z):
        kept = self._kept(Z, True)
        if kept is None:
            kept = self.predictor.mean_var_jacobian(Z)
            self._Z, self._out = np.array(Z, dtype=np.float64), tuple(kept)
        return tuple(kept)


class FixedInputPredictor:
    """A predictor whose last inputs are fixed: ``mean_var(Z) = predictor.mean_var([Z, c])``.

    For the phase input of the forward model (``ForwardModelSettings.phase_input``): the GPs
    are fitted on ``[s_t; a_t; phase_t]``, and the DBN's factor of slice t sees the
    predictor of ``[s_t; a_t]`` with ``phase_t`` fixed. ``fixed: (F,)`` finite values;
    ``input_dim = predictor.input_dim - F``; the Jacobians ``(S, D, input_dim)`` drop the
    fixed columns.
    """

    def __init__(self, predictor, fixed):
        c = np.atleast_1d(np.asarray(fixed, dtype=np.float64))
        if c.ndim != 1 or c.size < 1 or not np.all(np.isfinite(c)):
            raise ValueError(f"fixed: expected a finite (F,) vector, got {np.asarray(fixed)!r}")
        if c.size >= predictor.input_dim:
            raise ValueError(f"fixed: {c.size} fixed inputs leave none of the predictor's {predictor.input_dim}")
        self.predictor = predictor
        self.fixed = c
        self.input_dim = int(predictor.input_dim) - c.size
        self.output_dim = int(predictor.output_dim)

    def _full(self, Z):
        Z = np.asarray(Z, dtype=np.float64)
        if Z.ndim != 2 or Z.shape[1] != self.input_dim:
            raise ValueError(f"Z: expected shape (S, {self.input_dim}), got {Z.shape}")
        return np.hstack([Z, np.broadcast_to(self.fixed, (Z.shape[0], self.fixed.size))])

    def mean_var(self, Z):
        return self.predictor.mean_var(self._full(Z))

    def mean_var_jacobian(self, Z):
        mean, var, dmean, dvar = self.predictor.mean_var_jacobian(self._full(Z))
        q = self.input_dim
        return mean, var, dmean[..., :q], dvar[..., :q]
