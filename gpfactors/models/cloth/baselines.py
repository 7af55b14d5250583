"""Baselines reported beside every cloth-model result.

Both implement the trajectory-prediction interface of :mod:`gpfactors.models.cloth.evaluation`:
``predict_trajectory(Y_init (2, D), U (T, c)) -> (T, D)`` (rows 0-1 reproduce or
reconstruct the two given observations, rows 2.. are open-loop predictions driven by
``U[1:T-1]``; ``U[t]`` moves the cloth from step t to t+1).

- :class:`RepeatLast` ("repeat_last"): every future step equals the last observation.
- :class:`LinearLatent` ("linear_latent"): PCA to ``d`` dimensions plus least-squares
  linear dynamics ``x_{t+1} - x_t = A^T [x_{t-1}, x_t, u_t, 1]`` on the (reduced,
  standardised, see :mod:`gpfactors.models.cloth.controls`) controls, fitted on all
  consecutive triples of every training trajectory; observations map to latent space
  by the PCA projection and back by the PCA reconstruction. Works in the data's frame.
  Its ``step`` and ``rollout_batch`` (one state or a batch; B rollouts at once) have the
  signatures of :class:`~gpfactors.models.cloth.latent_model.LatentTrajectoryModel`'s.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from gpfactors.errors import NumericalError
from gpfactors.models.cloth.controls import ControlReduction
from gpfactors.models.gp.pca import PCA

__all__ = ["RepeatLast", "LinearLatent", "BASELINES", "fit_baselines", "as_arrays", "check_step_inputs",
           "check_batch_rollout_inputs"]


def as_arrays(trajectories) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(Y (T, D), U (T, c)), ...]`` from ClothTrajectory objects or (Y, U) pairs, validated.

    Raises ValueError naming ``trajectories`` on empty input, mismatched lengths,
    trajectories shorter than 3 steps, NaN, or inconsistent column counts.
    """
    if trajectories is None or len(trajectories) == 0:
        raise ValueError("trajectories: expected at least one trajectory")
    out = []
    for i, tr in enumerate(trajectories):
        if hasattr(tr, "states") and hasattr(tr, "controls"):
            Y, U = tr.states, tr.controls
        else:
            try:
                Y, U = tr
            except (TypeError, ValueError):
                raise ValueError(f"trajectories[{i}]: expected a ClothTrajectory or a (Y, U) pair") from None
        Y = np.asarray(Y, dtype=np.float64)
        U = np.asarray(U, dtype=np.float64)
        if Y.ndim != 2:
            raise ValueError(f"trajectories[{i}]: Y must be a (T, D) array, got shape {Y.shape}")
        if U.ndim != 2:
            raise ValueError(f"trajectories[{i}]: U must be a (T, c) array, got shape {U.shape}")
        if Y.shape[0] != U.shape[0]:
            raise ValueError(f"trajectories[{i}]: Y and U must have the same length T, got {Y.shape[0]} and {U.shape[0]}")
        if Y.shape[0] < 3:
            raise ValueError(f"trajectories[{i}]: expected at least 3 steps (two to start, one to predict), got {Y.shape[0]}")
        if not np.isfinite(Y).all():
            raise ValueError(f"trajectories[{i}]: Y contains NaN or infinite values")
        if not np.isfinite(U).all():
            raise ValueError(f"trajectories[{i}]: U contains NaN or infinite values")
        if out and (Y.shape[1] != out[0][0].shape[1] or U.shape[1] != out[0][1].shape[1]):
            raise ValueError(f"trajectories[{i}]: expected {out[0][0].shape[1]} state and {out[0][1].shape[1]} control "
                             f"columns like trajectories[0], got {Y.shape[1]} and {U.shape[1]}")
        out.append((Y, U))
    return out


def check_rollout_inputs(Y_init, U, D: int, c: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate ``Y_init: (2, D)`` and ``U: (T, c)`` with T >= 2; returns float64 copies."""
    Y_init = np.asarray(Y_init, dtype=np.float64)
    U = np.asarray(U, dtype=np.float64)
    if Y_init.shape != (2, D):
        raise ValueError(f"Y_init: expected the first two observations, shape (2, {D}), got {Y_init.shape}")
    if U.ndim != 2 or U.shape[1] != c or U.shape[0] < 2:
        raise ValueError(f"U: expected controls of shape (T, {c}) with T >= 2, got {U.shape}")
    if not np.isfinite(Y_init).all():
        raise ValueError("Y_init: contains NaN or infinite values")
    if not np.isfinite(U).all():
        raise ValueError("U: contains NaN or infinite values")
    return Y_init, U


def check_step_inputs(x_prev, x_curr, u, d: int, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Inputs of one (batched) step: ``x_prev, x_curr: (d,)`` and ``u: (c,)``, or ``(B, d)``,
    ``(B, d)`` and ``(B, c)``; returns float64 2-D arrays and whether the input was one
    state. ValueError naming the argument on a wrong shape (values are not checked: a
    non-finite state gives a non-finite result)."""
    x_prev = np.asarray(x_prev, dtype=np.float64)
    x_curr = np.asarray(x_curr, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    single = x_curr.ndim == 1
    if single:
        for name, a, n in (("x_prev", x_prev, d), ("x_curr", x_curr, d), ("u", u, c)):
            if a.shape != (n,):
                raise ValueError(f"{name}: expected shape ({n},) (one state, as x_curr is 1-D), got {a.shape}")
        return x_prev[None], x_curr[None], u[None], True
    if x_curr.ndim != 2 or x_curr.shape[1] != d or x_curr.shape[0] < 1:
        raise ValueError(f"x_curr: expected shape ({d},) or (B, {d}) with B >= 1, got {x_curr.shape}")
    B = x_curr.shape[0]
    for name, a, n in (("x_prev", x_prev, d), ("u", u, c)):
        if a.shape != (B, n):
            raise ValueError(f"{name}: expected shape ({B}, {n}) like x_curr, got {a.shape}")
    return x_prev, x_curr, u, False


def check_batch_rollout_inputs(x0, x1, U, d: int, c: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs of a batched rollout: ``x0, x1: (B, d)``, ``U: (B, T, c)`` with T >= 2, all
    finite; returns float64 arrays. ValueError naming the argument otherwise."""
    x0 = np.asarray(x0, dtype=np.float64)
    x1 = np.asarray(x1, dtype=np.float64)
    U = np.asarray(U, dtype=np.float64)
    if x0.ndim != 2 or x0.shape[1] != d or x0.shape[0] < 1:
        raise ValueError(f"x0: expected shape (B, {d}) with B >= 1, got {x0.shape}")
    if x1.shape != x0.shape:
        raise ValueError(f"x1: expected shape {x0.shape} like x0, got {x1.shape}")
    if U.ndim != 3 or U.shape[0] != x0.shape[0] or U.shape[2] != c or U.shape[1] < 2:
        raise ValueError(f"U: expected shape ({x0.shape[0]}, T, {c}) with T >= 2, got {U.shape}")
    for name, a in (("x0", x0), ("x1", x1), ("U", U)):
        if not np.isfinite(a).all():
            raise ValueError(f"{name}: contains NaN or infinite values")
    return x0, x1, U


class RepeatLast:
    """Predict that nothing moves: ``Y[t] = Y_init[1]`` for every ``t >= 1``."""

    name = "repeat_last"

    def fit(self, trajectories) -> "RepeatLast":
        data = as_arrays(trajectories)
        self.D, self.c = data[0][0].shape[1], data[0][1].shape[1]
        return self

    def predict_trajectory(self, Y_init, U) -> np.ndarray:
        """``Y_init: (2, D)``, ``U: (T, c)`` -> ``(T, D)``."""
        Y_init, U = check_rollout_inputs(Y_init, U, self.D, self.c)
        out = np.repeat(Y_init[1:2], U.shape[0], axis=0)
        out[0] = Y_init[0]
        return out


class LinearLatent:
    """PCA (``latent_dim``) + least-squares linear latent dynamics on ``[x_{t-1}, x_t, u_t, 1]``."""

    name = "linear_latent"

    def __init__(self, latent_dim: int = 5):
        if int(latent_dim) != latent_dim or latent_dim < 1:
            raise ValueError(f"latent_dim: expected a positive integer, got {latent_dim}")
        self.latent_dim = int(latent_dim)

    def fit(self, trajectories) -> "LinearLatent":
        """Fit on trajectories (ClothTrajectory or (Y (T, D), U (T, c)) pairs)."""
        data = as_arrays(trajectories)
        self.D, self.c = data[0][0].shape[1], data[0][1].shape[1]
        if self.latent_dim > self.D:
            raise ValueError(f"latent_dim: expected at most D = {self.D}, got {self.latent_dim}")
        self.pca = PCA.fit(np.vstack([Y for Y, _ in data]), self.latent_dim)
        self.controls = ControlReduction.fit(np.vstack([U for _, U in data]))
        rows, targets = [], []
        for Y, U in data:
            X = self.pca.transform(Y)
            V = self.controls.transform(U)
            rows.append(self._features(X[:-2], X[1:-1], V[1:-1]))
            targets.append(X[2:] - X[1:-1])
        self.A, *_ = np.linalg.lstsq(np.vstack(rows), np.vstack(targets), rcond=None)
        return self

    @staticmethod
    def _features(X_prev, X_curr, V) -> np.ndarray:
        return np.hstack([X_prev, X_curr, V, np.ones((X_prev.shape[0], 1))])

    def rollout(self, x0, x1, U) -> np.ndarray:
        """Latent mean rollout: ``x0, x1: (d,)``, ``U: (T, c)`` -> ``X: (T, d)``."""
        V = self.controls.transform(U)
        T = V.shape[0]
        X = np.empty((T, self.latent_dim))
        X[0], X[1] = x0, x1
        for t in range(1, T - 1):
            z = np.concatenate([X[t - 1], X[t], V[t], [1.0]])
            X[t + 1] = X[t] + z @ self.A
        return X

    def step(self, x_prev, x_curr, u) -> np.ndarray:
        """One-step mean ``x_{t+1} = x_t + A^T [x_{t-1}, x_t, v_t, 1]``: ``x_prev, x_curr: (d,)``,
        ``u: (c,)`` raw -> ``(d,)``, or a batch ``(B, d)``, ``(B, d)``, ``(B, c)`` -> ``(B, d)``."""
        P, C, u, single = check_step_inputs(x_prev, x_curr, u, self.latent_dim, self.c)
        out = C + self._features(P, C, self.controls.transform(u)) @ self.A
        return out[0] if single else out

    def rollout_batch(self, x0, x1, U) -> np.ndarray:
        """:meth:`rollout` of B sequences at once: ``x0, x1: (B, d)``, ``U: (B, T, c)`` ->
        ``X: (B, T, d)`` (``X[b]`` is ``rollout(x0[b], x1[b], U[b])`` to round-off).
        ValueError on bad input; NumericalError if a state leaves the finite numbers."""
        d = self.latent_dim
        x0, x1, U = check_batch_rollout_inputs(x0, x1, U, d, self.c)
        B, T, _ = U.shape
        V = self.controls.transform(U.reshape(B * T, -1)).reshape(B, T, -1)
        r = V.shape[2]
        A_prev, A_curr, A_v, a_1 = self.A[:d], self.A[d:2 * d], self.A[2 * d:2 * d + r], self.A[2 * d + r]
        X = np.empty((B, T, d))
        X[:, 0], X[:, 1] = x0, x1
        with np.errstate(over="ignore", invalid="ignore"):  # reported as NumericalError below
            for t in range(1, T - 1):
                X[:, t + 1] = X[:, t] + X[:, t - 1] @ A_prev + X[:, t] @ A_curr + V[:, t] @ A_v + a_1
                if not np.isfinite(X[:, t + 1]).all():
                    raise NumericalError(f"LinearLatent rollout_batch: latent state became non-finite at step {t + 1}")
        return X

    def predict_trajectory(self, Y_init, U) -> np.ndarray:
        """``Y_init: (2, D)``, ``U: (T, c)`` -> ``(T, D)`` (PCA reconstruction of the rollout)."""
        Y_init, U = check_rollout_inputs(Y_init, U, self.D, self.c)
        X0 = self.pca.transform(Y_init)
        return self.pca.inverse_transform(self.rollout(X0[0], X0[1], U))


#: name -> factory (no arguments besides the latent dimension)
BASELINES = {"repeat_last": lambda latent_dim: RepeatLast(), "linear_latent": lambda latent_dim: LinearLatent(latent_dim)}


def fit_baselines(trajectories, latent_dim: int = 5, names: Sequence[str] = tuple(BASELINES)) -> dict:
    """``{name: fitted baseline}`` for ``names`` (default both), fitted on ``trajectories``."""
    unknown = [n for n in names if n not in BASELINES]
    if unknown:
        raise ValueError(f"names: unknown baselines {unknown}; known: {sorted(BASELINES)}")
    return {n: BASELINES[n](latent_dim).fit(trajectories) for n in names}
