"""The factor-graph solver of cloth MPC: trajectory optimisation over latent states and controls.

One decision at step t is the MAP of a GTSAM factor graph (keys ``gtsam.symbol``):

- ``x(i)``, ``i = 0 .. W+H-1``: latent states of steps ``t-W+1 .. t+H`` (``x(W-1)`` is now);
- ``v(j)``, ``j = 0 .. H-1``: the reduced controls of steps ``t .. t+H-1`` (the decision);
- ``p(j)``, ``j = 0 .. H``: the grasped corner A's position at steps ``t .. t+H``;

with the factors

- :class:`~gpfactors.factors.GPObservationFactor` on the W observed steps (the
  observed columns only, so partial observations work; the sensor noise is added to
  the mapping's variance, :class:`~gpfactors.control.cloth_mpc_plant.NoisyPredictor`);
- :class:`~gpfactors.factors.GPDynamicsFactor` between consecutive states: with the
  executed (known) controls in the history, with the control *key* ``v(j)`` as a GP
  input over the horizon;
- :class:`~gpfactors.factors.SmoothnessFactor` between consecutive controls, a prior
  tying ``v(0)`` to the last executed control and a weak prior towards no motion;
- :class:`CornerStepFactor` ``p(j+1) = p(j) + lift(v(j))_A`` and a prior on ``p(0)``
  (the commanded corner, known);
- :class:`CornerTargetFactor`, the task cost: the lower corners predicted at step
  ``t+1+j`` (readout of ``x(W+j)`` plus ``p(j+1)`` in the grasp frame, plus the
  disturbance estimate) against the reference's, with standard deviation ``track_sigma``.

Solved by :func:`gpfactors.inference.optimize` from the previous decision's solution,
shifted by one step.
"""

from __future__ import annotations

import gtsam
import numpy as np

from gpfactors.control.cloth_mpc_plant import NoisyPredictor
from gpfactors.factors import GPDynamicsFactor, GPObservationFactor
from gpfactors.factors.base import BatchedFactor, repeat_block
from gpfactors.factors.smoothness import SmoothnessFactor
from gpfactors.inference.levenberg_marquardt import OptimizeOptions, optimize

__all__ = ["CornerStepFactor", "CornerTargetFactor", "GraphPlanner"]


class CornerStepFactor(BatchedFactor):
    """``p_next = p_prev + v @ M + m`` (corner A moved by the lifted control), ``sigma`` metres.

    ``M: (r, 3)``, ``m: (3,)``; keys ``p_prev, p_next: (3,)``, ``v: (r,)``; residual ``(3,)``.
    """

    def __init__(self, p_prev: int, p_next: int, v: int, M, m, sigma: float):
        self.M, self.m = np.asarray(M, dtype=np.float64), np.asarray(m, dtype=np.float64)
        super().__init__([p_prev, p_next, v], [3, 3, self.M.shape[0]], 3)
        self.p_prev, self.p_next, self.v = p_prev, p_next, v
        self.inv = 1.0 / float(sigma)

    def stack_key(self):
        return ("corner_step", self.M.tobytes(), self.m.tobytes(), self.inv)

    def residual(self, batch, jacobians=False):
        return self.residual_rows(batch, {}, jacobians)

    def residual_rows(self, batch, rows, jacobians=False):
        r = (batch[self.p_next] - batch[self.p_prev] - batch[self.v] @ self.M - self.m) * self.inv
        if not jacobians:
            return r, None
        S, eye = r.shape[0], np.eye(3) * self.inv
        return r, [repeat_block(-eye, S), repeat_block(eye, S), repeat_block(-self.M.T * self.inv, S)]


class CornerTargetFactor(BatchedFactor):
    """The lower corners at one step against a target: ``(readout(x) + tile(p) - target) / sigma``.

    ``readout``: the plant (``readout_jacobian``); ``grasp``: whether ``p`` (corner A, ``(3,)``)
    is added (grasp frame); ``target: (6,)`` metres (the reference minus the disturbance).
    """

    def __init__(self, plant, x: int, p: int, target, sigma: float):
        super().__init__([x, p], [plant.d, 3], 6)
        self.plant, self.x, self.p = plant, x, p
        self.target = np.asarray(target, dtype=np.float64)
        self.inv = 1.0 / float(sigma)
        self.grasp = plant.grasp_node is not None
        self._rows = {"target": self.target[None]}

    def stack_key(self):
        return ("corner_target", id(self.plant), self.inv)

    def stack_rows(self):
        return {"target": self.target}

    def residual(self, batch, jacobians=False):
        return self.residual_rows(batch, self._rows, jacobians)

    def residual_rows(self, batch, rows, jacobians=False):
        P = batch[self.p]
        if jacobians:
            m, J = self.plant.readout_jacobian(batch[self.x])
        else:
            m = self.plant.readout(batch[self.x])
        if self.grasp:
            m = m + np.tile(P, 2)
        r = (m - rows["target"]) * self.inv
        if not jacobians:
            return r, None
        dp = np.vstack([np.eye(3), np.eye(3)]) * (self.inv if self.grasp else 0.0)
        return r, [J * self.inv, repeat_block(dp, r.shape[0])]


def _sym(c: str, i: int) -> int:
    return gtsam.symbol(c, i)


class GraphPlanner:
    """The graph solver for one plant and one options object (:class:`~gpfactors.control.cloth_mpc.MPCOptions`).

    :meth:`plan` makes one decision; it keeps the last solution to warm-start the next.
    """

    def __init__(self, plant, options, obs_noise: float = 0.0):
        self.plant, self.options = plant, options
        self.W = int(options.history)
        extra = (float(obs_noise) / plant.y_scale) ** 2 + (options.obs_sigma / plant.y_scale) ** 2
        self.obs_predictor = NoisyPredictor(plant.mapping, np.full(plant.mapping.output_dim, extra))
        self.M, self.m = plant.lift_linear()
        self.v_still = plant.reduce(np.zeros((1, plant.c)))[0]
        self.lm = OptimizeOptions(max_iterations=int(options.iterations), relative_error_tol=1e-3,
                                  absolute_error_tol=1e-6)
        self._last = None

    def reset(self):
        self._last = None

    def plan(self, Q, mask, V_hist, corner, targets, v_prev, X_guess=None):
        """One decision.

        ``Q: (W, D')`` the last W observations (observation space; entries outside ``mask:
        (D',)`` ignored), ``V_hist: (W, r)`` the reduced controls executed at those steps
        (the last one is unused), ``corner: (3,)`` corner A now, ``targets: (H, 6)`` the
        lower corners wanted at steps t+1 .. t+H (disturbance removed), ``v_prev: (r,)``
        the last executed control, ``X_guess: (W, d)`` latent guesses of the history.
        Returns ``(V: (H, r), X: (W + H, d))``, the planned controls and states.
        """
        p, o = self.plant, self.options
        W, H, d = self.W, targets.shape[0], p.d
        graph = gtsam.NonlinearFactorGraph()
        for i in range(W):
            graph.add(GPObservationFactor(self.obs_predictor, _sym("x", i), np.where(mask, Q[i], 0.0),
                                          observed=mask))
        for i in range(1, W - 1):
            graph.add(GPDynamicsFactor.second_order(p.dynamics, _sym("x", i - 1), _sym("x", i), _sym("x", i + 1),
                                                    control=V_hist[i] if p.r else None))
        for j in range(H):
            i = W - 1 + j
            graph.add(GPDynamicsFactor(p.dynamics, _sym("x", i + 1), [_sym("x", i - 1), _sym("x", i), _sym("v", j)],
                                       input_dims=[d, d, p.r], base=_sym("x", i)))
            graph.add(CornerStepFactor(_sym("p", j), _sym("p", j + 1), _sym("v", j), self.M[:, :3], self.m[:3],
                                       o.corner_sigma))
            graph.add(CornerTargetFactor(p, _sym("x", i + 1), _sym("p", j + 1), targets[j], o.track_sigma))
            graph.add(gtsam.PriorFactorVector(_sym("v", j), self.v_still,
                                              gtsam.noiseModel.Isotropic.Sigma(p.r, o.control_sigma)))
            if j:
                graph.add(SmoothnessFactor(_sym("v", j - 1), _sym("v", j), o.smooth_sigma, dim=p.r))
        graph.add(gtsam.PriorFactorVector(_sym("v", 0), v_prev, gtsam.noiseModel.Isotropic.Sigma(p.r, o.smooth_sigma)))
        graph.add(gtsam.PriorFactorVector(_sym("p", 0), corner, gtsam.noiseModel.Isotropic.Sigma(3, o.corner_sigma)))
        X0, V0 = self._initial(Q, mask, V_hist, X_guess, H, v_prev)
        initial = gtsam.Values()
        for i in range(W + H):
            initial.insert(_sym("x", i), X0[i])
        pos = corner.copy()
        initial.insert(_sym("p", 0), pos)
        for j in range(H):
            initial.insert(_sym("v", j), V0[j])
            pos = pos + V0[j] @ self.M[:, :3] + self.m[:3]
            initial.insert(_sym("p", j + 1), pos)
        result = optimize(graph, initial, self.lm)
        X = np.array([result.atVector(_sym("x", i)) for i in range(W + H)])
        V = np.array([result.atVector(_sym("v", j)) for j in range(H)])
        self._last = (X, V)
        return V, X

    def _initial(self, Q, mask, V_hist, X_guess, H, v_prev):
        p = self.plant
        if self._last is not None and self._last[1].shape[0] == H:
            X, V = self._last
            X0 = np.vstack([X[1:], X[-1:]])
            V0 = np.vstack([V[1:], V[-1:]])
            return X0, V0
        Xh = p.encode(Q, mask) if X_guess is None else np.asarray(X_guess, dtype=np.float64)
        V0 = np.repeat(np.asarray(v_prev, dtype=np.float64)[None], H, axis=0)
        Xf = p.rollout(Xh[-2][None], Xh[-1][None], V0[None])[0]
        return np.vstack([Xh, Xf]), V0
