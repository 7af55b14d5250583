r"""Latent trajectory models made of parts: CGPDM's and MoCGPDM's common base.

A fitted model is

- ``data``: its :class:`~gpfactors.models.cloth.trajectory_set.TrajectorySet` (the
  observation frame, the control reduction, the normalised training observations
  ``Yn: (N, D')`` and reduced controls ``V: (N, r)``, the dynamics triples);
- ``X: (N, d)``: the latent points of the training observations;
- ``mapping``: a predictor ``x: (d,) -> y: (D',)`` (normalised observations; Eq. 2);
- ``dynamics``: a predictor ``[x_{t-1}, x_t, v_t]: (2d + r,) -> x_{t+1} - x_t: (d,)``
  (Eq. 3);

where a predictor is anything with ``mean``, ``mean_one`` and ``mean_var`` (and the
Jacobians the GTSAM factors use): an exact GP
(:class:`~gpfactors.models.gp.regression.ExactGPPredictor`) in CGPDM, a mixture of GP
experts (:class:`~gpfactors.models.cloth.mixture_predictor.MixtureGPPredictor`) in
MoCGPDM. Prediction, the rule that maps new observations to latent space and the
factor graph export depend on these parts only, so they live here;
a model class adds how the parts are trained (its own ``fit``), saved and loaded.

Prediction: :meth:`LatentTrajectoryModel.rollout` (latent mean rollout from two latent
states and a control sequence; :meth:`~LatentTrajectoryModel.rollout_batch` runs B of them
at once with one batched dynamics prediction per step, and
:meth:`~LatentTrajectoryModel.step` takes one state or a batch), :meth:`~LatentTrajectoryModel.observations_to_latent`
(the paper's rule: average of the latents of the ``neighbours`` nearest training
observations) and :meth:`~LatentTrajectoryModel.predict_trajectory` (both, mapped back
to the data's frame). :meth:`~LatentTrajectoryModel.factor_graph` exports the model as
gpfactors GTSAM factors (:mod:`gpfactors.models.cloth.factor_export`).
"""

from __future__ import annotations

import math

import numpy as np

from gpfactors.errors import NumericalError
from gpfactors.models.cloth.baselines import (
    check_batch_rollout_inputs,
    check_rollout_inputs,
    check_step_inputs,
)
from gpfactors.models.cloth.trajectory_set import TrajectorySet
from gpfactors.models.gp.pca import PCA

__all__ = ["LatentTrajectoryModel", "pca_latents"]

LATENT_TRAINING = ("fixed", "staged", "joint")


def pca_latents(Yn: np.ndarray, latent_dim: int) -> np.ndarray:
    """Initial latent points: the PCA projection of ``Yn: (N, D')`` to ``(N, d)``, scaled so
    that the first coordinate has unit spread (the others keep their ratios)."""
    X = PCA.fit(Yn, latent_dim).transform(Yn)
    return X / X[:, 0].std()


def _data_attribute(name: str, doc: str) -> property:
    def get(self):
        if self.data is None:
            raise AttributeError(f"{name}: the model has no training data (call fit or load first)")
        return getattr(self.data, name)
    return property(get, doc=doc)


class LatentTrajectoryModel:
    """A trajectory model made of a training set, latent points, a mapping and a dynamics
    predictor (see the module docstring).

    Parameters (the options every model here shares)
    ----------
    latent_dim : int
        d, the latent dimension (default 5, the paper's choice).
    frame : "auto", "grasp" or "world"
        The frame observations are modelled in (errors are always reported in the
        data's frame); "auto" picks "grasp" where a grasped node is detected.
    neighbours : int
        k of the mapping rule for new observations (average latent of the k nearest
        training observations).
    linear_term : bool
        Include the linear + bias term of Eq. 14 in the dynamics kernel.
    noise_floor : float
        Lower bound of the GPs' noise variances (in normalised units).
    latent_training : "fixed", "staged" or "joint"
        How X is trained (the model's ``fit`` says how).
    """

    model_type = ""

    def __init__(self, latent_dim: int = 5, frame: str = "auto", neighbours: int = 3, linear_term: bool = True,
                 noise_floor: float = 1e-6, latent_training: str = "fixed"):
        if int(latent_dim) != latent_dim or latent_dim < 1:
            raise ValueError(f"latent_dim: expected a positive integer, got {latent_dim}")
        if frame not in ("auto", "grasp", "world"):
            raise ValueError(f"frame: expected 'auto', 'grasp' or 'world', got {frame!r}")
        if int(neighbours) != neighbours or neighbours < 1:
            raise ValueError(f"neighbours: expected a positive integer, got {neighbours}")
        if not (noise_floor > 0 and math.isfinite(noise_floor)):
            raise ValueError(f"noise_floor: expected a positive number, got {noise_floor}")
        if latent_training not in LATENT_TRAINING:
            raise ValueError(f"latent_training: expected 'staged', 'joint' or 'fixed', got {latent_training!r}")
        self.latent_dim = int(latent_dim)
        self.frame_kind = frame
        self.neighbours = int(neighbours)
        self.linear_term = bool(linear_term)
        self.noise_floor = float(noise_floor)
        self.latent_training = latent_training
        self.data: TrajectorySet | None = None
        self.X: np.ndarray | None = None
        self.Z: np.ndarray | None = None
        self.mapping = None
        self.dynamics = None

    # the training set's arrays, read through the model
    lengths = _data_attribute("lengths", "``(n_traj,)``: length of each training trajectory.")
    trajectory_indices = _data_attribute("trajectory_indices", "``(n_traj,)``: the training trajectories' indices.")
    train_Y = _data_attribute("train_Y", "``(N, D)``: training observations (data frame).")
    train_U = _data_attribute("train_U", "``(N, c)``: training controls.")
    frame = _data_attribute("frame", "The fitted :class:`ObservationFrame`.")
    controls = _data_attribute("controls", "The fitted :class:`ControlReduction`.")
    y_mean = _data_attribute("y_mean", "``(D',)``: centre of the modelled columns.")
    y_scale = _data_attribute("y_scale", "Global scale of the modelled columns.")
    Yn = _data_attribute("Yn", "``(N, D')``: normalised training observations (the mapping's outputs).")
    V = _data_attribute("V", "``(N, r)``: reduced training controls.")
    prev = _data_attribute("prev", "``(M,)``: first point of each dynamics triple.")
    curr = _data_attribute("curr", "``(M,)``: middle point of each dynamics triple.")
    nxt = _data_attribute("nxt", "``(M,)``: last point of each dynamics triple.")
    D = _data_attribute("D", "Observation dimension (data frame).")
    c = _data_attribute("c", "Raw control dimension.")

    def prepare(self, trajectories, indices=None) -> TrajectorySet:
        """The training set of ``trajectories`` in this model's frame, checked against its
        ``latent_dim`` (:meth:`TrajectorySet.fit`)."""
        return TrajectorySet.fit(trajectories, self.frame_kind, indices, self.latent_dim)

    def _set_parts(self, data: TrajectorySet, X: np.ndarray, mapping, dynamics) -> None:
        """Install fitted parts: training set, latent points ``X: (N, d)``, both predictors."""
        self.data = data
        self.X = X
        self.Z = data.dynamics_data(X)[0]
        self.mapping = mapping
        self.dynamics = dynamics
        self._Yn_sq = (data.Yn ** 2).sum(1)

    def _require_trained(self):
        if self.mapping is None:
            raise ValueError("model: not trained (call fit or load first)")

    # ------------------------------------------------------------------------------------
    # prediction
    # ------------------------------------------------------------------------------------
    def reduced_controls(self, U) -> np.ndarray:
        """Controls as the dynamics see them: ``U: (T, c)`` -> ``(T, r)``."""
        self._require_trained()
        return self.controls.transform(U)

    def step(self, x_prev, x_curr, u) -> np.ndarray:
        """One-step mean: ``x_{t+1} = x_t + f([x_{t-1}, x_t, v_t])``; ``x_prev, x_curr: (d,)``,
        ``u: (c,)`` raw -> ``(d,)``, or a batch ``x_prev, x_curr: (B, d)``, ``u: (B, c)`` ->
        ``(B, d)`` (row b is the step of row b's inputs, to round-off). ValueError naming the
        argument on a wrong shape."""
        self._require_trained()
        P, C, u, single = check_step_inputs(x_prev, x_curr, u, self.latent_dim, self.c)
        V = self.controls.transform(u)
        if single:
            z = np.concatenate([P[0], C[0], V[0]])
            return C[0] + self.dynamics.mean(z[None])[0]
        return C + self.dynamics.mean(np.hstack([P, C, V]))

    def rollout(self, x0, x1, U) -> np.ndarray:
        """Mean latent rollout: ``x0, x1: (d,)``, ``U: (T, c)`` -> ``X: (T, d)``.

        ``X[0], X[1] = x0, x1`` and ``X[t+1] = X[t] + f([X[t-1], X[t], v_t])`` for
        ``t = 1 .. T-2`` (``v_t`` the reduced ``U[t]``). Raises NumericalError if the
        rollout leaves the finite numbers.
        """
        self._require_trained()
        d = self.latent_dim
        x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
        x1 = np.asarray(x1, dtype=np.float64).reshape(-1)
        if x0.shape != (d,) or x1.shape != (d,):
            raise ValueError(f"x0, x1: expected shape ({d},), got {x0.shape} and {x1.shape}")
        U = np.asarray(U, dtype=np.float64)
        if U.ndim != 2 or U.shape[1] != self.c or U.shape[0] < 2:
            raise ValueError(f"U: expected shape (T, {self.c}) with T >= 2, got {U.shape}")
        V = self.controls.transform(U)
        T = U.shape[0]
        X = np.empty((T, d))
        X[0], X[1] = x0, x1
        z = np.empty(2 * d + V.shape[1])
        mean_one = self.dynamics.mean_one
        for t in range(1, T - 1):
            z[:d] = X[t - 1]
            z[d:2 * d] = X[t]
            z[2 * d:] = V[t]
            X[t + 1] = X[t] + mean_one(z)
        if not np.isfinite(X).all():
            bad = int(np.argmax(~np.isfinite(X).all(1)))
            raise NumericalError(f"{type(self).__name__} rollout: latent state became non-finite at step {bad}")
        return X

    def rollout_batch(self, x0, x1, U) -> np.ndarray:
        """B mean latent rollouts at once: ``x0, x1: (B, d)``, ``U: (B, T, c)`` -> ``X: (B, T, d)``.

        The recursion of :meth:`rollout` for every row, one batched dynamics prediction
        per step: ``X[:, 0], X[:, 1] = x0, x1``, ``X[:, t+1] = X[:, t] + f([X[:, t-1],
        X[:, t], v_t])``; ``X[b]`` equals ``rollout(x0[b], x1[b], U[b])`` to round-off.
        ValueError naming the argument on a wrong shape or non-finite input;
        NumericalError (naming the step) if a state leaves the finite numbers.
        """
        self._require_trained()
        d = self.latent_dim
        x0, x1, U = check_batch_rollout_inputs(x0, x1, U, d, self.c)
        B, T, _ = U.shape
        V = self.controls.transform(U.reshape(B * T, -1)).reshape(B, T, -1)
        X = np.empty((B, T, d))
        X[:, 0], X[:, 1] = x0, x1
        Z = np.empty((B, 2 * d + V.shape[2]))
        mean_batch = getattr(self.dynamics, "mean_batch", self.dynamics.mean)
        with np.errstate(over="ignore", invalid="ignore"):  # reported as NumericalError below
            for t in range(1, T - 1):
                Z[:, :d] = X[:, t - 1]
                Z[:, d:2 * d] = X[:, t]
                Z[:, 2 * d:] = V[:, t]
                np.add(X[:, t], mean_batch(Z), out=X[:, t + 1])
                if not np.isfinite(X[:, t + 1]).all():
                    raise NumericalError(f"{type(self).__name__} rollout_batch: latent state became non-finite at "
                                         f"step {t + 1}")
        return X

    def map_to_model_frame(self, X) -> np.ndarray:
        """Mapping mean in the model frame, all columns: ``X: (n, d)`` -> ``(n, D)``."""
        self._require_trained()
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.latent_dim:
            raise ValueError(f"X: expected shape (n, {self.latent_dim}), got {X.shape}")
        out = np.tile(self.frame.constant, (X.shape[0], 1))
        out[:, self.frame.varying] = self.mapping.mean(X) * self.y_scale + self.y_mean
        return out

    def map_to_observations(self, X, corner=None) -> np.ndarray:
        """Mapping mean in the data's frame: ``X: (n, d)`` -> ``(n, D)``.

        ``corner: (n, 3)`` is the grasped node's path (needed in the grasp frame).
        """
        Ym = self.map_to_model_frame(X)
        if self.frame.kind == "grasp":
            if corner is None:
                raise ValueError("corner: the grasp-frame model needs the grasped node's path (n, 3)")
            return self.frame.to_world(Ym, corner)
        return Ym

    def _normalised(self, Y, corner=None) -> np.ndarray:
        return self.data.normalised(Y, corner)

    def normalised_observations(self, Y, corner=None) -> np.ndarray:
        """``Y: (n, D)`` data frame -> the mapping's output space ``(n, D')`` (modelled columns, normalised)."""
        self._require_trained()
        return self._normalised(np.asarray(Y, dtype=np.float64), corner)

    def observations_to_latent(self, Y, k: int | None = None) -> np.ndarray:
        """The paper's rule: ``Y: (n, D)`` (data frame) -> ``(n, d)``, each row the mean
        latent of its ``k`` (default ``neighbours``) nearest training observations
        (Euclidean distance in the model frame)."""
        self._require_trained()
        Y = np.asarray(Y, dtype=np.float64)
        if Y.ndim != 2 or Y.shape[1] != self.D:
            raise ValueError(f"Y: expected shape (n, {self.D}), got {Y.shape}")
        if not np.isfinite(Y).all():
            raise ValueError("Y: contains NaN or infinite values")
        k = self.neighbours if k is None else int(k)
        Q = self._normalised(Y)
        d2 = (Q ** 2).sum(1)[:, None] + self._Yn_sq[None, :] - 2.0 * Q @ self.Yn.T
        k = min(k, self.Yn.shape[0])
        idx = np.argpartition(d2, k - 1, axis=1)[:, :k]
        return self.X[idx].mean(1)

    def predict_trajectory(self, Y_init, U) -> np.ndarray:
        """The evaluation protocol's prediction: ``Y_init: (2, D)`` (the first two
        observations, data frame), ``U: (T, c)`` -> ``(T, D)`` in the data frame.

        Rows 0-1 are the mapping of the two initial latents; rows 2.. are the open-loop
        rollout on ``U`` mapped to observations (in the grasp frame the corner path is
        integrated from ``U`` starting at ``Y_init[1]``'s corner).
        """
        self._require_trained()
        Y_init, U = check_rollout_inputs(Y_init, U, self.D, self.c)
        X0 = self.observations_to_latent(Y_init)
        X = self.rollout(X0[0], X0[1], U)
        corner = None
        if self.frame.kind == "grasp":
            corner = self.frame.integrate_corner(self.frame.corner(Y_init)[1], U, t0=1)
        return self.map_to_observations(X, corner)

    def training_trajectories(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The training data as ``[(Y (T, D), U (T, c)), ...]`` (data frame), for baselines."""
        self._require_trained()
        return self.data.trajectories()

    def factor_graph(self, Y_obs, U, mask=None, symbol: str = "x", start_prior: bool = True):
        """The model as a GTSAM factor graph over a latent trajectory, ``(graph, initial)``;
        see :func:`gpfactors.models.cloth.factor_export.latent_factor_graph` (``Y_obs: (T, D)``,
        ``U: (T, c)``, ``mask: (T, D)`` bool)."""
        from gpfactors.models.cloth.factor_export import latent_factor_graph

        return latent_factor_graph(self, Y_obs, U, mask=mask, symbol=symbol, start_prior=start_prior)
