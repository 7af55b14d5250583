"""Receding-horizon control of the cloth with a learned model (CGPDM, MoCGPDM, linear latent).

At every control step t the controller sees the cloth's node positions (all nodes or a
subset, optionally noisy), chooses the reduced controls ``v_t .. v_{t+H-1}`` (the model's
control inputs: per-step displacements of the two upper corners, moved together as in
the training data) that minimise

    cost = 1/2 sum_h ||c(x_{t+1+h}, p_{t+1+h}) + d_t + i_t - ref_{t+1+h}||^2 / track_sigma^2
         + 1/2 sum_h ||v_{t+h} - v_still||^2 / control_sigma^2
         + 1/2 sum_h ||v_{t+h} - v_{t+h-1}||^2 / smooth_sigma^2

(``c``: the model's lower corners at latent ``x`` and corner position ``p``; ``ref``: the
reference's lower corners, or the target for *reach*; ``i_t``: integral action, the
clipped running sum of the observed lower corners' error to the reference times
``integral_gain``, which removes the steady offset a mismatched cloth leaves (a heavier,
softer cloth sags lower), started at that offset as seen on the cloth at rest before the
first step (``calibrate``); ``d_t``: an optional output-disturbance estimate, a low-pass of
what the observed lower corners differ from the model's readout, off by default
(``disturbance_gain=0``: on the large swings the readout's own error at speed makes it
noisy)), executes the first and repeats. Two solvers (``MPCOptions.solver``):

- ``"graph"``: the MAP of a factor graph of GP dynamics, GP observation, smoothness and
  task factors (:mod:`gpfactors.control.cloth_mpc_graph`), by
  :func:`gpfactors.inference.optimize`, warm-started from the shifted previous plan;
- ``"sampling"``: MPPI (model predictive path integral control) over batched mean
  rollouts of the model (:meth:`ClothPlant.rollout`), a few re-weighting iterations
  per decision with shrinking exploration noise, then ``refine`` Gauss-Newton iterations
  on the MPPI plan by single shooting (:meth:`SamplingPlanner.refine`: the rollout's
  sensitivities to every control, a line search over a batch of step lengths; a step
  is taken only where it lowers the cost). MPPI explores and needs no gradient;
  Gauss-Newton then moves its plan to the nearby minimum of the smooth track cost.

:func:`run_episode` runs the loop in a :class:`SimWorld` (the PyBullet cloth, possibly
with other physical parameters than the model learned) or in a :class:`ModelWorld`
(the model itself: the open-loop plan). :mod:`gpfactors.control.cloth_mpc_tasks` builds
the *track* and *reach* tasks and their figures on top.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from gpfactors.control.cloth_mpc_plant import ClothPlant
from gpfactors.sim.cloth import ClothParams, ClothWorld, StretchMonitor, grid_edges, settled_positions

__all__ = ["SOLVERS", "Episode", "MPCController", "MPCOptions", "ModelWorld", "SimWorld", "run_episode"]

SOLVERS = ("graph", "sampling")


@dataclass(frozen=True)
class MPCOptions:
    """Settings of the cloth MPC controller (one object for both solvers).

    Attributes
    ----------
    horizon : int
        H, control steps planned ahead.
    solver : "graph" or "sampling"
    iterations : int
        LM iterations (graph) or MPPI re-weightings (sampling) per decision.
    samples : int
        MPPI rollouts per iteration.
    track_sigma : float
        Metres: the task cost's standard deviation per lower-corner coordinate.
    control_sigma, smooth_sigma : float
        Standard deviations (in reduced, standardised control units) of the prior
        towards no motion and of the change between consecutive controls.
    explore_sigma : float
        MPPI's first exploration noise (reduced units); halved each iteration.
    temperature : float
        MPPI's temperature as a fraction of the samples' median excess cost.
    history : int
        W, observed steps in the graph (>= 2).
    disturbance_gain : float
        Gain of the output-disturbance low-pass in [0, 1]; 0 (the default) disables it.
    integral_gain : float
        Integral action on the observed lower corners' error to the reference (>= 0, per
        step; 0 disables it); the integral is clipped at ``integral_limit`` metres.
    integral_limit : float
    calibrate : bool
        Start the integral action at the offset of the observed lower corners of the cloth
        at rest from the reference's first frame (:meth:`MPCController.calibrate`; the
        tasks call it before the first step), instead of at zero.
    obs_sigma : float
        Metres of observation noise assumed on top of ``obs_noise`` (the mapping's model error).
    corner_sigma : float
        Metres: how tightly the corner chain and the known corner position hold (graph).
    max_step : float
        Largest corner displacement per control step, metres (commands are clipped).
    seed : int
        MPPI's random stream.
    refine : int
        Gauss-Newton iterations on the sampling solver's plan after MPPI (through the
        model's mean rollout, :meth:`SamplingPlanner.refine`; default 1); 0 disables them.
    """

    horizon: int = 10
    solver: str = "sampling"
    iterations: int = 3
    samples: int = 128
    track_sigma: float = 0.005
    control_sigma: float = 3.0
    smooth_sigma: float = 0.4
    explore_sigma: float = 0.7
    temperature: float = 0.2
    history: int = 3
    disturbance_gain: float = 0.0
    calibrate: bool = True
    integral_gain: float = 0.06
    integral_limit: float = 0.03
    obs_sigma: float = 0.002
    corner_sigma: float = 1e-4
    max_step: float = 0.04
    seed: int = 0
    refine: int = 1

    def __post_init__(self):
        for name in ("horizon", "iterations", "samples", "history"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
        if isinstance(self.refine, bool) or not isinstance(self.refine, (int, np.integer)) or self.refine < 0:
            raise ValueError(f"refine: expected an integer >= 0, got {self.refine!r}")
        if self.history < 2:
            raise ValueError(f"history: expected >= 2, got {self.history}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver: expected one of {list(SOLVERS)}, got {self.solver!r}")
        for name in ("track_sigma", "control_sigma", "smooth_sigma", "explore_sigma", "temperature",
                     "obs_sigma", "corner_sigma", "max_step"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number, got {v!r}")
        if not (math.isfinite(self.integral_gain) and self.integral_gain >= 0):
            raise ValueError(f"integral_gain: expected a number >= 0, got {self.integral_gain!r}")
        if not (math.isfinite(self.integral_limit) and self.integral_limit > 0):
            raise ValueError(f"integral_limit: expected a positive number, got {self.integral_limit!r}")
        if not isinstance(self.calibrate, (bool, np.bool_)):
            raise ValueError(f"calibrate: expected True or False, got {self.calibrate!r}")
        if not 0.0 <= self.disturbance_gain <= 1.0:
            raise ValueError(f"disturbance_gain: expected a number in [0, 1], got {self.disturbance_gain!r}")

    def replace(self, **changes) -> MPCOptions:
        return replace(self, **changes)


class SamplingPlanner:
    """MPPI over batched model rollouts (see the module docstring)."""

    def __init__(self, plant: ClothPlant, options: MPCOptions):
        self.plant, self.options = plant, options
        self.rng = np.random.default_rng(np.random.SeedSequence(int(options.seed)))
        self.M, self.m = plant.lift_linear()
        self.v_still = plant.reduce(np.zeros((1, plant.c)))[0]
        self._last = None
        self.last_cost = float("nan")

    def reset(self):
        self._last = None

    def costs(self, x_prev, x_curr, corner, targets, v_prev, V) -> np.ndarray:
        """The cost of control sequences ``V: (K, H, r)`` from latents ``x_prev, x_curr: (d,)``,
        corner A ``(3,)``, targets ``(H, 6)``, last control ``v_prev: (r,)`` -> ``(K,)``."""
        p = self.plant
        K, H, _ = V.shape
        X = p.rollout(np.repeat(x_prev[None], K, 0), np.repeat(x_curr[None], K, 0), V)
        R = p.readout(X.reshape(K * H, p.d)).reshape(K, H, 6)
        return self._cost(R, V, corner, targets, v_prev)[0]

    def _cost(self, R, V, corner, targets, v_prev) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`costs` from the rollouts' readouts ``R: (K, H, 6)`` (model frame) -> the
        costs ``(K,)`` and the track residuals ``(K, H, 6)`` (world frame, minus the targets)."""
        p, o = self.plant, self.options
        K = V.shape[0]
        if p.grasp_node is not None:
            A = corner + np.cumsum(V @ self.M[:, :3] + self.m[:3], axis=1)
            R = R + np.concatenate([A, A], axis=2)
        res = R - targets[None]
        track = (res ** 2).sum((1, 2)) / o.track_sigma ** 2
        still = ((V - self.v_still) ** 2).sum((1, 2)) / o.control_sigma ** 2
        dV = np.diff(np.concatenate([np.broadcast_to(v_prev, (K, 1, p.r)), V], axis=1), axis=1)
        smooth = (dV ** 2).sum((1, 2)) / o.smooth_sigma ** 2
        return 0.5 * (track + still + smooth), res

    def plan(self, x_prev, x_curr, corner, targets, v_prev) -> np.ndarray:
        """One decision: ``(H, r)`` reduced controls."""
        p, o = self.plant, self.options
        H = targets.shape[0]
        if self._last is not None and self._last.shape[0] == H:
            nominal = np.vstack([self._last[1:], self._last[-1:]])
        else:
            nominal = np.repeat(np.asarray(v_prev, dtype=np.float64)[None], H, 0)
        sigma = o.explore_sigma
        kernel = np.array([0.25, 0.5, 0.25])
        for _ in range(o.iterations):
            eps = self.rng.standard_normal((o.samples, H + 2, p.r)) * sigma
            eps = kernel[0] * eps[:, :-2] + kernel[1] * eps[:, 1:-1] + kernel[2] * eps[:, 2:]
            eps *= 1.0 / np.sqrt((kernel ** 2).sum())
            eps[0] = 0.0  # the nominal itself
            V = nominal[None] + eps
            cost = self.costs(x_prev, x_curr, corner, targets, v_prev, V)
            best = cost.min()
            lam = o.temperature * max(float(np.median(cost) - best), 1e-12)
            w = np.exp(-(cost - best) / lam)
            nominal = np.tensordot(w / w.sum(), V, axes=1)
            sigma *= 0.5
        if o.refine == 0:
            cost = float(self.costs(x_prev, x_curr, corner, targets, v_prev, nominal[None])[0])
        for _ in range(o.refine):
            nominal, cost = self.refine(x_prev, x_curr, corner, targets, v_prev, nominal)
        self.last_cost = cost
        self._last = nominal
        return nominal

    #: the line search's step lengths of :meth:`refine`
    REFINE_STEPS = (1.0, 0.5, 0.25)

    def refine(self, x_prev, x_curr, corner, targets, v_prev, V) -> tuple[np.ndarray, float]:
        """One Gauss-Newton step on the plan ``V: (H, r)`` (the other arguments those of
        :meth:`costs`) -> the plan and its cost, the better of ``V`` and the step's candidates.

        Single shooting: the lower corners of the model's mean rollout of ``V`` and their
        Jacobian with respect to every control (the forward sensitivities of the dynamics
        recursion, ``x_{t+1} = x_t + f(x_{t-1}, x_t, v_t)``, times the readout's Jacobian)
        linearise the track cost; the control and smoothness costs are quadratic already.
        The step lengths ``REFINE_STEPS`` are evaluated as one batch of rollouts."""
        p, o = self.plant, self.options
        H, r = V.shape
        d, n = p.d, V.size
        X = p.rollout(x_prev[None], x_curr[None], V[None])[0]  # (H, d): x_{t+1} .. x_{t+H}
        S = np.vstack([x_prev[None], x_curr[None], X])
        _, F = p.dynamics_jacobian(np.hstack([S[:-2], S[1:-1], V]))  # (H, d, 2d + r)
        R, G = p.readout_jacobian(X)  # (H, 6), (H, 6, d)
        dS = np.zeros((H + 2, d, n))  # d x_{t-1+k} / dV, k = 0 .. H + 1
        for h in range(H):
            dS[h + 2] = dS[h + 1] + F[h, :, :d] @ dS[h] + F[h, :, d:2 * d] @ dS[h + 1]
            dS[h + 2][:, h * r:(h + 1) * r] += F[h, :, 2 * d:]
        Jf = np.einsum("hkd,hdn->hkn", G, dS[2:]).reshape(H * 6, n)
        now, res = self._cost(R[None], V[None], corner, targets, v_prev)
        if p.grasp_node is not None:  # corner A's path: step h moves with every control up to h
            MA = np.hstack([self.M[:, :3], self.M[:, :3]]).T  # (6, r)
            Jf += np.kron(np.tril(np.ones((H, H))), MA)
        Dm = np.kron(np.eye(H) - np.eye(H, k=-1), np.eye(r))  # (V_h - V_{h-1}), V_{-1} = v_prev
        diff = Dm @ V.ravel()
        diff[:r] -= v_prev
        wt, wc, ws = o.track_sigma ** -2, o.control_sigma ** -2, o.smooth_sigma ** -2
        grad = wt * (Jf.T @ res[0].ravel()) + wc * (V - self.v_still).ravel() + ws * (Dm.T @ diff)
        hess = wt * (Jf.T @ Jf) + ws * (Dm.T @ Dm)
        hess[np.diag_indices(n)] += wc
        step = -np.linalg.solve(hess, grad).reshape(H, r)
        cands = V[None] + np.asarray(self.REFINE_STEPS)[:, None, None] * step[None]
        c = self.costs(x_prev, x_curr, corner, targets, v_prev, cands)
        best = int(np.argmin(c))
        if np.isfinite(c[best]) and c[best] < now[0]:
            return cands[best], float(c[best])
        return V, float(now[0])


class MPCController:
    """The receding-horizon controller: estimation, disturbance, one solver's decision.

    ``plant``: a :class:`ClothPlant`; ``options``: :class:`MPCOptions`; ``obs_noise``:
    the sensor noise (metres) the observations carry; ``observed: (D,)`` bool, which
    data-frame columns are observed (default all).
    """

    def __init__(self, plant: ClothPlant, options: MPCOptions, obs_noise: float = 0.0, observed=None):
        self.plant, self.options = plant, options
        self.observed = np.ones(plant.D, bool) if observed is None else np.asarray(observed, dtype=bool)
        if self.observed.shape != (plant.D,):
            raise ValueError(f"observed: expected a ({plant.D},) mask, got shape {self.observed.shape}")
        self.mask = plant.observation_mask(self.observed)
        if not self.mask.any():
            raise ValueError("observed: no modelled column is observed")
        cols = np.concatenate([np.arange(3 * n, 3 * n + 3) for n in plant.lower_nodes])
        self.lower_observed = bool(self.observed[cols].all())
        self._lower_cols = cols
        if options.solver == "graph":
            from gpfactors.control.cloth_mpc_graph import GraphPlanner

            self.planner = GraphPlanner(plant, options, obs_noise)
            self._scorer = SamplingPlanner(plant, options)  # the same cost for both solvers' plans
        else:
            self.planner = self._scorer = SamplingPlanner(plant, options)
        self.freeze_disturbance = False
        self.reset()

    def reset(self):
        self.planner.reset()
        self.Q, self.V_hist = [], []
        self.x_prev = None
        self.d = np.zeros(6)
        self.integral = np.zeros(6)
        self._wanted_now = None
        self.v_prev = self.planner.v_still.copy()
        self.costs = []

    def calibrate(self, Y, expected_lower) -> None:
        """Start the integral action at the offset of the observed lower corners (``Y: (D,)``,
        the cloth at rest) from where the model's world would hold them, ``expected_lower:
        (6,)`` (clipped at ``integral_limit``); nothing when the lower corners are not observed."""
        if self.lower_observed:
            err = np.asarray(Y, dtype=np.float64)[self._lower_cols] - np.asarray(expected_lower, dtype=np.float64)
            lim = self.options.integral_limit
            self.integral = np.clip(err, -lim, lim)

    def decide(self, Y, corners, targets) -> np.ndarray:
        """The next raw control ``(c,)`` from the observation ``Y: (D,)`` (entries outside
        ``observed`` ignored), the commanded corners ``(2, 3)`` and the lower corners
        wanted at the next H steps, ``targets: (H, 6)`` metres."""
        p, o = self.plant, self.options
        corner = np.asarray(corners, dtype=np.float64)[0]
        Y = np.where(self.observed, np.asarray(Y, dtype=np.float64), 0.0)
        q = p.normalise(Y[None], corner[None])[0]
        x_curr = p.encode(q[None], self.mask)[0]
        if self.lower_observed and not self.freeze_disturbance and o.disturbance_gain > 0:
            resid = Y[self._lower_cols] - p.readout(x_curr[None])[0] - p.corner_offsets(corner)[0]
            g = o.disturbance_gain if self.x_prev is not None else 1.0
            self.d = (1.0 - g) * self.d + g * resid
        if self.lower_observed and not self.freeze_disturbance and self._wanted_now is not None:
            err = Y[self._lower_cols] - self._wanted_now
            self.integral = np.clip(self.integral + o.integral_gain * err, -o.integral_limit, o.integral_limit)
        targets = np.asarray(targets, dtype=np.float64)
        self._wanted_now = targets[0]
        aims = targets - self.d - self.integral
        x_prev = x_curr if self.x_prev is None else self.x_prev
        if o.solver == "graph":
            self.Q.append(q)
            self.V_hist.append(self.v_prev)
            W = o.history
            Q = np.array(([self.Q[0]] * W + self.Q)[-W:])
            before = np.array(([self.V_hist[0]] * W + self.V_hist)[-W:])  # row i: the control that led to Q[i]
            Vh = np.vstack([before[1:], before[-1:]])  # row i: the control executed at Q[i]'s step
            V, X = self.planner.plan(Q, self.mask, Vh, corner, aims, self.v_prev)
            x_curr = X[W - 1]
            self.costs.append(float(self._scorer.costs(X[W - 2], X[W - 1], corner, aims, self.v_prev, V[None])[0]))
        else:
            V = self.planner.plan(x_prev, x_curr, corner, aims, self.v_prev)
            self.costs.append(self.planner.last_cost)
        self.x_prev = x_curr
        u = p.lift(V[0])
        u = _clip_corners(u, o.max_step)
        self.v_prev = p.reduce(u[None])[0]
        return u


def _clip_corners(u: np.ndarray, max_step: float) -> np.ndarray:
    u = u.copy()
    for k in range(u.size // 3):
        n = np.linalg.norm(u[3 * k:3 * k + 3])
        if n > max_step:
            u[3 * k:3 * k + 3] *= max_step / n
    return u


class SimWorld:
    """The PyBullet cloth stepped one control step at a time (use as a context manager).

    Starts from ``params``' settled cloth moved so that corner A is at ``corner_a: (3,)``
    (default: where it settles). :meth:`apply` moves both corners by ``u: (6,)`` over the
    step's substeps (linearly); :meth:`observe` returns the node positions ``(D,)`` after
    checking the mesh (:class:`~gpfactors.sim.cloth.ClothBlowUpError` on a blow-up).
    """

    def __init__(self, params: ClothParams, corner_a=None, context: str = ""):
        start = settled_positions(params)
        a = params.corner_nodes[0]
        if corner_a is not None:
            start = start + (np.asarray(corner_a, dtype=np.float64) - start[a])
        self.params = params
        self.world = ClothWorld(params, initial_positions=start)
        self.corners = self.world.corner_start.copy()
        ctx = f"{context}; {params.describe()}" if context else params.describe()
        self.monitor = StretchMonitor(self.world.rest_positions, grid_edges(params.n_side), params.max_stretch, ctx)
        self.t = 0

    def observe(self) -> np.ndarray:
        pos = self.world.positions()
        self.monitor.check(pos, f"control step {self.t}")
        return pos.ravel()

    def apply(self, u) -> None:
        u = np.asarray(u, dtype=np.float64).reshape(2, 3)
        S = self.params.substeps
        frac = (np.arange(1, S + 1) / S)[:, None, None]
        self.world.advance(self.corners[None] + frac * u[None])
        self.corners = self.corners + u
        self.t += 1

    def close(self):
        self.world.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class ModelWorld:
    """The plant's own mean prediction as a world (for the open-loop plan): latent state
    from the first observation ``Y0: (D,)``, observations its mapping mean."""

    def __init__(self, plant: ClothPlant, Y0, corners):
        self.plant = plant
        self.corners = np.asarray(corners, dtype=np.float64).copy()
        q = plant.normalise(np.asarray(Y0, dtype=np.float64)[None], self.corners[:1])[0]
        self.x_prev = self.x = plant.encode(q[None])[0]

    def observe(self) -> np.ndarray:
        return self.plant.to_world(self.x[None], self.corners[:1])[0]

    def apply(self, u) -> None:
        u = np.asarray(u, dtype=np.float64)
        v = self.plant.reduce(u[None])
        nxt = self.plant.rollout(self.x_prev[None], self.x[None], v[None])[0, 0]
        self.x_prev, self.x = self.x, nxt
        self.corners = self.corners + u.reshape(2, 3)

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass


@dataclass
class Episode:
    """One run: ``states: (T, D)`` executed node positions, ``controls: (T, 6)`` (the last
    row zero), ``step_ms: (n,)`` wall time of each decision, ``step_cpu_ms: (n,)`` the
    process CPU time of each (less sensitive to other load on the machine), ``plan_cost:
    (n,)`` the cost (module docstring) of each decision's plan under the model, the same
    formula for both solvers."""

    states: np.ndarray
    controls: np.ndarray
    step_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    step_cpu_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    plan_cost: np.ndarray = field(default_factory=lambda: np.zeros(0))


def run_episode(world, n_steps: int, controller: MPCController | None = None, reference_lower=None,
                controls=None, noise: float = 0.0, rng: np.random.Generator | None = None) -> Episode:
    """Run ``n_steps`` steps in ``world`` (SimWorld or ModelWorld).

    With ``controller``: at step t it sees the observation (plus Gaussian ``noise``,
    metres, drawn from ``rng``) and ``reference_lower[t+1 .. t+H]: (T, 6)`` (the last row
    repeated past the end). Without: the given ``controls: (T, 6)`` are executed (replay).
    """
    T = int(n_steps)
    D = None
    states, U, times, cpu = [], np.zeros((T, 6)), [], []
    rng = np.random.default_rng(0) if rng is None else rng
    for t in range(T):
        Y = world.observe()
        states.append(Y)
        D = Y.size
        if t == T - 1:
            break
        if controller is None:
            u = np.asarray(controls[t], dtype=np.float64)
        else:
            H = controller.options.horizon
            idx = np.minimum(np.arange(t + 1, t + 1 + H), T - 1)
            seen = Y + noise * rng.standard_normal(D) if noise > 0 else Y
            t0, c0 = time.perf_counter(), time.process_time()
            u = controller.decide(seen, world.corners, reference_lower[idx])
            times.append(1e3 * (time.perf_counter() - t0))
            cpu.append(1e3 * (time.process_time() - c0))
        world.apply(u)
        U[t] = u
    cost = np.array(controller.costs) if controller is not None else np.zeros(0)
    return Episode(np.array(states), U, np.array(times), np.array(cpu), cost)
