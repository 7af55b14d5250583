r"""The balance prior's cost taken in expectation over a GP forward model's prediction.

The balance evidence (``BalancePrior``, imitation paper Eq. 3) on the predicted next
state ``s_{t+1} ~ N(mu(z), diag sigma^2(z))``, ``z = [s_t; a_t]``, has the expected cost

    E[1/2 sum_i s_{t+1,i}^2 / b_i^2] = 1/2 sum_i mu_i(z)^2 / b_i^2 + 1/2 sum_i sigma_i^2(z) / b_i^2.

In the DBN the first term is the ``BalancePrior`` on ``S(t+1)``, tied to ``mu(z)`` by the
dynamics factor. A MAP estimate drops the second: it prefers actions whose outcome the
forward model does not know, where its mean reverts to the training mean of the sensors,
which looks balanced. ``ExpectedBalanceFactor`` is that second term as a factor on
``(s_t, a_t)``, residual ``r = sqrt(w sum_i sigma_i^2(z) / b_i^2)`` (one row; ``w`` a
weight, 1 for the expectation itself), so the MAP plan stays where the forward model has
seen what happens.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from gpfactors.errors import NumericalError
from gpfactors.factors.base import BatchedFactor, with_control
from gpfactors.factors.validation import as_key, as_positive, as_vector, check_predictor

__all__ = ["ExpectedBalanceFactor"]


class ExpectedBalanceFactor(BatchedFactor):
    """Predictive-variance cost of the balance prior on a GP's prediction.

    Parameters
    ----------
    predictor : GP predictor of ``s_{t+1}`` from ``z = [s_t; a_t]`` (``mean_var``,
        ``mean_var_jacobian``), input ``n + d``.
    state, action : keys of ``s_t: (n,)`` and ``a_t: (d,)``.
    indices : the balanced components of ``s_{t+1}`` (those of the ``BalancePrior``).
    sigmas : their balance standard deviations ``b_i`` (positive).
    weight : ``w`` (positive; 1: the expected cost).
    control : ``(u,)`` fixed last inputs of the predictor (``z = [s_t; a_t; control]``, e.g.
        the slice's phase); factors that differ only in it stack.
    """

    def __init__(self, predictor, state: int, action: int, *, state_dim: int, action_dim: int, indices, sigmas,
                 weight: float = 1.0, control=None):
        n, d = int(state_dim), int(action_dim)
        q, _ = check_predictor("predictor", predictor)
        control = np.zeros(0) if control is None else as_vector("control", control)
        if q != n + d + control.size:
            raise ValueError(f"predictor: expected input_dim {n + d + control.size} (state_dim + action_dim + "
                             f"control), got {q}")
        idx = np.asarray(indices)
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"indices: expected a non-empty list of component indices, got {indices!r}")
        if idx.min() < 0 or idx.max() >= predictor.output_dim:
            raise ValueError(f"indices: expected components in [0, {predictor.output_dim}), got {idx.tolist()}")
        sig = as_positive("sigmas", sigmas, idx.size)
        w = float(weight)
        if not (np.isfinite(w) and w > 0):
            raise ValueError(f"weight: expected a positive number, got {weight!r}")
        state, action = as_key("state", state), as_key("action", action)
        super().__init__([state, action], [n, d], 1)
        self.predictor, self.state, self.action = predictor, state, action
        self.n, self.d = n, d
        self.indices = idx.astype(np.intp)
        self.weight = w
        self._w = w / sig ** 2  # (k,)
        self.control = control
        self._rows = {"control": control[None]}

    def stack_key(self):
        return (id(self.predictor), self.indices.tobytes(), self._w.tobytes(), self.control.size)

    def stack_rows(self):
        return {"control": self.control}

    def residual(self, batch: Mapping[int, np.ndarray], jacobians: bool = False):
        return self.residual_rows(batch, self._rows, jacobians)

    def residual_rows(self, batch: Mapping[int, np.ndarray], rows, jacobians: bool = False):
        Z = with_control([batch[self.state], batch[self.action]], rows["control"])
        if jacobians:
            _, var, _, dvar = self.predictor.mean_var_jacobian(Z)
        else:
            _, var = self.predictor.mean_var(Z)
        cost = var[:, self.indices] @ self._w  # (S,)
        if not np.all(np.isfinite(cost)) or np.any(cost < 0):
            raise NumericalError("ExpectedBalanceFactor: the forward model's predictive variance is not finite "
                                 "and non-negative")
        r = np.sqrt(cost)[:, None]
        if not jacobians:
            return r, None
        # d sqrt(c) / dz = (dc / dz) / (2 sqrt(c)); c > 0 for a GP with noise, guarded anyway
        g = np.einsum("k,skq->sq", self._w, dvar[:, self.indices, :]) / (2.0 * np.maximum(r, 1e-12))
        return r, [g[:, None, :self.n], g[:, None, self.n:self.n + self.d]]
