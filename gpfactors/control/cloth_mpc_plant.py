"""What the cloth MPC controller needs of a trajectory model: :class:`ClothPlant`.

A plant wraps a trained model (CGPDM, MoCGPDM: :meth:`ClothPlant.from_model`; the
linear latent baseline: :meth:`ClothPlant.linear_latent`) behind one interface:

- ``mapping``: a GP predictor ``x: (d,) -> y': (D')`` into the *observation space*
  (the model's normalised, modelled columns; ``normalise`` takes node positions there);
- ``dynamics``: a GP predictor ``[x_{t-1}, x_t, v_t]: (2d + r,) -> x_{t+1} - x_t: (d,)``
  on *reduced* controls ``v`` (:class:`~gpfactors.models.cloth.controls.ControlReduction`),
  with :meth:`~ClothPlant.dynamics_jacobian`;
- ``lift(V) -> U``: reduced controls ``(..., r)`` to the raw ``(..., 6)`` corner
  displacements (kept columns un-standardised, the dropped collinear / constant columns
  by their least-squares fit on the kept ones over the training controls: exact for the
  duplicated corner B and the constant columns);
- ``readout(X) -> (n, 6)``: the two free lower corners (nodes 0 and ``n_side - 1``) in
  the model frame (relative to the grasped corner A in the grasp frame), with
  :meth:`~ClothPlant.readout_jacobian`;
- ``encode(Q, mask) -> X``: the latent state of observation-space rows (nearest
  training observations on the observed columns; least squares for the linear plant);
- ``rollout(x0, x1, V) -> (B, H, d)``: batched mean rollouts (the model's
  ``rollout_batch`` where it has one, else one batched dynamics call per step).

The linear baseline's predictors (:class:`LinearPredictor`) have constant variances
(the residual variances of the fits), so the same GP factors build its factor graph.
"""

from __future__ import annotations

import numpy as np

from gpfactors.errors import NumericalError
from gpfactors.models.gp.predictor import ExactGPPredictor, mean_and_jacobian

__all__ = ["ClothPlant", "LinearPredictor", "NoisyPredictor", "lower_corner_nodes"]


def lower_corner_nodes(n_side: int) -> tuple[int, int]:
    """The free lower corners of the ``n_side x n_side`` cloth: nodes 0 and ``n_side - 1``."""
    return (0, int(n_side) - 1)


def _columns(nodes) -> np.ndarray:
    return np.concatenate([np.arange(3 * n, 3 * n + 3) for n in nodes])


class LinearPredictor:
    """``z: (q,) -> mean = z @ A + b: (D,)`` with constant variances ``var: (D,)``
    (the GPPredictor protocol with zero variance Jacobians)."""

    def __init__(self, A, b, var):
        self.A = np.asarray(A, dtype=np.float64)
        self.b = np.asarray(b, dtype=np.float64).reshape(-1)
        self.var = np.maximum(np.asarray(var, dtype=np.float64).reshape(-1), 1e-12)
        self.input_dim, self.output_dim = self.A.shape

    def mean(self, Z) -> np.ndarray:
        return np.asarray(Z, dtype=np.float64) @ self.A + self.b

    def mean_one(self, z) -> np.ndarray:
        return z @ self.A + self.b

    def mean_var(self, Z):
        m = self.mean(Z)
        return m, np.broadcast_to(self.var, m.shape).copy()

    def mean_jacobian(self, Z):
        m = self.mean(Z)
        return m, np.broadcast_to(self.A.T, (m.shape[0], *self.A.T.shape)).copy()

    def mean_var_jacobian(self, Z):
        m, dm = self.mean_jacobian(Z)
        return m, np.broadcast_to(self.var, m.shape).copy(), dm, np.zeros_like(dm)


class NoisyPredictor:
    """A predictor whose variances get ``extra: (D,)`` added (sensor noise on top of the
    model's own predictive variance), for observation factors of noisy measurements."""

    def __init__(self, predictor, extra):
        self.predictor = predictor
        self.extra = np.asarray(extra, dtype=np.float64)
        self.input_dim, self.output_dim = predictor.input_dim, predictor.output_dim

    def mean_var(self, Z):
        m, v = self.predictor.mean_var(Z)
        return m, v + self.extra

    def mean_var_jacobian(self, Z):
        m, v, dm, dv = self.predictor.mean_var_jacobian(Z)
        return m, v + self.extra, dm, dv


def _lift_matrix(controls, U_train: np.ndarray) -> np.ndarray:
    """``W: (r + 1, c)`` with ``U ~= [U[:, kept], 1] @ W`` (least squares over the training controls)."""
    F = np.hstack([U_train[:, controls.kept], np.ones((U_train.shape[0], 1))])
    W, *_ = np.linalg.lstsq(F, U_train, rcond=None)
    W[:, controls.kept] = 0.0
    W[np.arange(controls.output_dim), controls.kept] = 1.0  # kept columns exactly themselves
    W[-1, controls.kept] = 0.0
    return W


class ClothPlant:
    """A trained cloth model as the controller sees it (see the module docstring).

    Attributes: ``name``; ``d``, ``r`` (latent and reduced control dimensions), ``D``
    (observation dimension, ``3 n_side^2``), ``n_side``; ``grasp_node`` (the node the
    model frame is relative to, None for the world frame); ``varying: (D,)`` bool (the
    modelled columns, observation space = those); ``mapping``, ``dynamics``
    (predictors); ``y_mean: (D',)``, ``y_scale`` (observation space -> model frame).
    """

    def __init__(self, name, *, d, D, grasp_node, varying, constant, y_mean, y_scale, mapping, dynamics,
                 controls, U_train, X_train, Q_train, model=None, pca=None):
        self.name = str(name)
        self.d, self.D = int(d), int(D)
        self.n_side = int(round(np.sqrt(self.D // 3)))
        self.grasp_node = None if grasp_node is None else int(grasp_node)
        self.varying = np.asarray(varying, dtype=bool)
        self.constant = np.asarray(constant, dtype=np.float64)
        self.y_mean = np.asarray(y_mean, dtype=np.float64)
        self.y_scale = float(y_scale)
        self.mapping, self.dynamics = mapping, dynamics
        self.controls = controls
        self.r = int(controls.output_dim)
        self.c = int(controls.input_dim)
        self._W = _lift_matrix(controls, np.asarray(U_train, dtype=np.float64))
        self.X_train = np.asarray(X_train, dtype=np.float64)
        self.Q_train = np.asarray(Q_train, dtype=np.float64)
        self.model, self.pca = model, pca
        self.lower_nodes = lower_corner_nodes(self.n_side)
        cols = _columns(self.lower_nodes)
        where = np.cumsum(self.varying) - 1  # column of the data frame -> observation-space column
        if not self.varying[cols].all():
            raise ValueError(f"model: the lower corners (nodes {self.lower_nodes}) are not modelled columns")
        self.lower_cols = where[cols]  # (6,) observation-space columns of the lower corners
        self._readout = _sliced_readout(mapping, self.lower_cols)
        # least-squares inverse of the linear mapping (linear plant)
        self._vspan = np.sqrt(np.maximum(self.X_train.var(0), 1e-12))

    # ---- construction -----------------------------------------------------------------------
    @classmethod
    def from_model(cls, model) -> ClothPlant:
        """The plant of a trained :class:`~gpfactors.models.cloth.latent_model.LatentTrajectoryModel`."""
        for attr in ("mapping", "dynamics", "data", "latent_dim"):
            if getattr(model, attr, None) is None:
                raise ValueError(f"model: expected a trained CGPDM or MoCGPDM (no {attr!r}), got {type(model).__name__}")
        frame = model.frame
        return cls(getattr(model, "model_type", type(model).__name__.lower()), d=model.latent_dim, D=model.D,
                   grasp_node=frame.node if frame.kind == "grasp" else None, varying=frame.varying,
                   constant=frame.constant, y_mean=model.y_mean, y_scale=model.y_scale, mapping=model.mapping,
                   dynamics=model.dynamics, controls=model.controls, U_train=model.train_U, X_train=model.X,
                   Q_train=model.Yn, model=model)

    @classmethod
    def linear_latent(cls, trajectories, latent_dim: int = 5) -> ClothPlant:
        """The linear latent baseline (:class:`~gpfactors.models.cloth.baselines.LinearLatent`)
        fitted on ``trajectories``, as a plant in the world frame."""
        from gpfactors.models.cloth.baselines import LinearLatent, as_arrays

        data = as_arrays(trajectories)
        lin = LinearLatent(latent_dim).fit(data)
        Y = np.vstack([Yk for Yk, _ in data])
        U = np.vstack([Uk for _, Uk in data])
        scale = float(Y.std())
        pca = lin.pca
        Q = (Y - pca.mean) / scale
        X = pca.transform(Y)
        recon_var = ((Q - X @ pca.components / scale) ** 2).mean(0)
        mapping = LinearPredictor(pca.components / scale, np.zeros(Y.shape[1]), np.maximum(recon_var, 1e-8))
        d, r = lin.latent_dim, lin.controls.output_dim
        resid = []
        for Yk, Uk in data:
            Xk, Vk = pca.transform(Yk), lin.controls.transform(Uk)
            F = lin._features(Xk[:-2], Xk[1:-1], Vk[1:-1])
            resid.append(Xk[2:] - Xk[1:-1] - F @ lin.A)
        dyn_var = np.vstack(resid).var(0)
        dynamics = LinearPredictor(lin.A[:2 * d + r], lin.A[-1], np.maximum(dyn_var, 1e-10))
        return cls("linear_latent", d=d, D=Y.shape[1], grasp_node=None, varying=np.ones(Y.shape[1], bool),
                   constant=np.zeros(Y.shape[1]), y_mean=pca.mean, y_scale=scale, mapping=mapping,
                   dynamics=dynamics, controls=lin.controls, U_train=U, X_train=X, Q_train=Q, pca=pca)

    # ---- spaces ---------------------------------------------------------------------------
    def normalise(self, Y, corner=None) -> np.ndarray:
        """Node positions ``Y: (n, D)`` (data frame) -> observation space ``(n, D')``; ``corner:
        (n, 3)`` the grasped node's positions (grasp frame; default read from ``Y``)."""
        Y = np.asarray(Y, dtype=np.float64)
        if self.grasp_node is not None:
            corner = Y[:, 3 * self.grasp_node:3 * self.grasp_node + 3] if corner is None else corner
            Y = Y - np.tile(np.asarray(corner, dtype=np.float64), self.D // 3)
        return (Y[:, self.varying] - self.y_mean) / self.y_scale

    def observation_mask(self, mask) -> np.ndarray:
        """A data-frame mask ``(D,)`` -> observation-space mask ``(D',)``."""
        return np.asarray(mask, dtype=bool)[self.varying]

    def to_world(self, X, corner) -> np.ndarray:
        """Mapping mean as node positions: ``X: (n, d)``, ``corner: (n, 3)`` -> ``(n, D)``."""
        out = np.tile(self.constant, (X.shape[0], 1))
        out[:, self.varying] = self.mapping.mean_var(np.asarray(X, dtype=np.float64))[0] * self.y_scale + self.y_mean
        if self.grasp_node is not None:
            out += np.tile(np.asarray(corner, dtype=np.float64), self.D // 3)
        return out

    def corner_offsets(self, corners) -> np.ndarray:
        """What the readout is relative to, ``(n, 6)``: corner A tiled twice (grasp frame), zeros (world)."""
        corners = np.asarray(corners, dtype=np.float64).reshape(-1, 3)
        return np.tile(corners, 2) if self.grasp_node is not None else np.zeros((corners.shape[0], 6))

    # ---- controls -------------------------------------------------------------------------
    def lift(self, V) -> np.ndarray:
        """Reduced controls ``V: (..., r)`` -> raw corner displacements ``(..., c)``."""
        V = np.asarray(V, dtype=np.float64)
        raw = V * self.controls.scale + self.controls.mean
        return raw @ self._W[:-1] + self._W[-1]

    def lift_linear(self) -> tuple[np.ndarray, np.ndarray]:
        """``(M: (r, c), m: (c,))`` with ``lift(v) = v @ M + m``."""
        M = self.controls.scale[:, None] * self._W[:-1]
        return M, self.controls.mean @ self._W[:-1] + self._W[-1]

    def reduce(self, U) -> np.ndarray:
        """Raw controls ``U: (T, c)`` -> reduced ``(T, r)``."""
        return self.controls.transform(np.asarray(U, dtype=np.float64).reshape(-1, self.c))

    # ---- prediction -----------------------------------------------------------------------
    def readout(self, X) -> np.ndarray:
        """Lower corners in the model frame, ``X: (n, d)`` -> ``(n, 6)`` metres."""
        return self._readout.mean(np.asarray(X, dtype=np.float64)) * self.y_scale + self.y_mean[self.lower_cols]

    def readout_jacobian(self, X) -> tuple[np.ndarray, np.ndarray]:
        """``X: (n, d)`` -> readout ``(n, 6)`` and its Jacobian ``(n, 6, d)``."""
        m, dm = mean_and_jacobian(self._readout, np.asarray(X, dtype=np.float64))
        return m * self.y_scale + self.y_mean[self.lower_cols], dm * self.y_scale

    def dynamics_jacobian(self, Z) -> tuple[np.ndarray, np.ndarray]:
        """``Z: (n, 2d + r)`` rows ``[x_{t-1}, x_t, v_t]`` -> the dynamics mean ``(n, d)``
        (``x_{t+1} - x_t``) and its Jacobian ``(n, d, 2d + r)``."""
        return mean_and_jacobian(self.dynamics, np.asarray(Z, dtype=np.float64))

    def encode(self, Q, mask=None) -> np.ndarray:
        """Latent states of observation-space rows ``Q: (n, D')`` observed where ``mask:
        (D',)`` (default all): mean latent of the 3 nearest training observations on the
        observed columns (least squares on the mapping for the linear plant)."""
        Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
        m = np.ones(Q.shape[1], bool) if mask is None else np.asarray(mask, dtype=bool)
        if self.pca is not None:
            A = self.mapping.A[:, m]  # (d, n_obs)
            sol, *_ = np.linalg.lstsq(A.T, (Q[:, m] - self.mapping.b[m]).T, rcond=None)
            return sol.T
        T = self.Q_train[:, m]
        d2 = (Q[:, m] ** 2).sum(1)[:, None] + (T ** 2).sum(1)[None] - 2.0 * Q[:, m] @ T.T
        k = min(3, T.shape[0])
        idx = np.argpartition(d2, k - 1, axis=1)[:, :k]
        return self.X_train[idx].mean(1)

    def rollout(self, x0, x1, V) -> np.ndarray:
        """Batched mean rollouts: ``x0, x1: (B, d)`` (states t-1, t), ``V: (B, H, r)`` reduced
        controls of steps t .. t+H-1 -> ``(B, H, d)``, the states t+1 .. t+H."""
        x0 = np.asarray(x0, dtype=np.float64)
        x1 = np.asarray(x1, dtype=np.float64)
        V = np.asarray(V, dtype=np.float64)
        B, H = V.shape[:2]
        batch = getattr(self.model, "rollout_batch", None)
        if batch is not None:  # the model's own batched rollout on raw controls
            U = np.zeros((B, H + 2, self.c))
            U[:, 1:H + 1] = self.lift(V)
            X = batch(x0, x1, U)[:, 2:]
        else:  # one batched dynamics call per step
            X = np.empty((B, H, self.d))
            prev, curr = x0, x1
            mean = (getattr(self.dynamics, "mean_batch", None) or getattr(self.dynamics, "mean", None)
                    or (lambda Z: self.dynamics.mean_var(Z)[0]))
            for h in range(H):
                nxt = curr + mean(np.hstack([prev, curr, V[:, h]]))
                X[:, h] = nxt
                prev, curr = curr, nxt
        if not np.isfinite(X).all():
            raise NumericalError(f"{self.name} rollout: latent state became non-finite")
        return X


class _Columns:
    """Any predictor, its outputs then ``cols`` taken (mixtures, linear maps)."""

    def __init__(self, predictor, cols):
        self.predictor, self.cols = predictor, np.asarray(cols)

    def mean(self, X):
        mean = getattr(self.predictor, "mean", None)
        out = mean(X) if mean is not None else self.predictor.mean_var(X)[0]
        return out[:, self.cols]

    def mean_jacobian(self, X):
        m, dm = mean_and_jacobian(self.predictor, X)
        return m[:, self.cols], dm[:, self.cols]


def _sliced_readout(predictor, cols):
    """The lower corners' readout: an exact GP's predictor of the columns ``cols`` only
    (cheap), the linear map's columns, or any predictor's outputs then ``cols`` taken."""
    if all(hasattr(predictor, a) for a in ("kernel", "alpha", "L_inv", "mean_offset")):
        p = predictor
        return ExactGPPredictor(p.kernel, p.X, p.alpha[:, cols], p.L_inv, p.noise_var, p.output_scales[cols],
                                p.mean_offset[cols], jitter=p.jitter)
    if isinstance(predictor, LinearPredictor):
        return LinearPredictor(predictor.A[:, cols], predictor.b[cols], predictor.var[cols])
    return _Columns(predictor, cols)
