r"""The DBN of dynamic imitation (imitation paper Sec. III-V, Fig. 1) as a gtsam factor graph.

Variables, for the T slices t = 0..T-1 of a motion (keys from ``gtsam.symbol_shorthand``):

- ``A(t)``: the latent action ``a_t: (d,)`` (d = 4 by default);
- ``S(t)``, t = 0..T: the robot state ``s_t = [k_t; d_t]: (d + 6,)`` -- the latent
  kinematics ``k_t`` (same space as ``a_t``) and the sensed dynamics
  ``d_t = [g_x, g_y, p_1..p_4]`` (Eq. 2). ``S(0)`` is the state before the first action.

Factors:

- human kinematics (Eq. 1), one per slice: ``m_t = C a_t + v_m``,
  ``v_m ~ N(mu, Sigma_m + Sigma_w)`` with ``m_t`` the demonstration (a
  ``LinearGaussianFactor`` with ``measured = m_t``, ``mean = mu + joint mean``);
- action smoothness (Eq. 5): ``a_{t+1} = a_t + v_a`` (``SmoothnessFactor``) and a broad
  prior on ``a_0``;
- robot kinematics (Eq. 4): ``theta_t = C k_t + v_k`` for every slice whose joint angles
  ``theta_t`` are measured (the start state), plus the Gaussian sensor model of the
  measured ``d_t`` -- both ``LinearGaussianFactor`` s on ``S(t)``;
- the forward model ``P(s_{t+1} | s_t, a_t)`` (Sec. IV): an ``ImitationDynamicsFactor``,
  a ``GPDynamicsFactor`` on the forward GP that can also ``sample`` ``s_t`` and ``a_t``
  from the backward GPs ``P(s_t | s_{t+1}, a_t)`` and ``P(a_t | s_t, s_{t+1})`` (Sec. V:
  "rather than invert the Gaussian process we simply learn backward Gaussian processes"),
  or (``action_message="forward"``) draw the lambda-message to ``a_t`` through the forward
  GP itself (``ImitationDynamicsFactor.sample_action_forward``; the action GP learns
  little more than ``a_t = k_{t+1}``, so its messages barely carry the balance evidence);
- the balance evidence (Eq. 3, b_t = 1): ``BalancePrior`` on the ``d_t`` part of ``S(t)``,
  t = 1..T, added only for constrained trials.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import A, S

from gpfactors.factors import BalancePrior, GPDynamicsFactor, LinearGaussianFactor, SmoothnessFactor
from gpfactors.factors.base import key_name
from gpfactors.models.action_space import ActionSpace

__all__ = [
    "DYNAMICS_DIM",
    "ConcatPredictor",
    "ScaledVariancePredictor",
    "ImitationDBN",
    "ImitationDynamicsFactor",
    "ImitationNoise",
    "action_key",
    "build_imitation_graph",
    "kinematic_marginals",
    "kinematic_posterior",
    "state_key",
]

#: dimension of d_t = [g_x, g_y, p_1..p_4]
DYNAMICS_DIM = 6


def action_key(t: int) -> int:
    """gtsam key of a_t."""
    return A(int(t))


def state_key(t: int) -> int:
    """gtsam key of s_t = [k_t; d_t]."""
    return S(int(t))


# ---- noise parameters ----------------------------------------------------------------------
@dataclass(frozen=True)
class ImitationNoise:
    """The parametric variances of the DBN (set empirically, Sec. VI).

    sigma_m : mocap joint noise of Eq. 1 (rad), scalar or (D,).
    sigma_w : allowed deviation of the robot's imitation from the human (rad), scalar
        or (D,) -- the non-isotropic Sigma_w of Eq. 1.
    sigma_a : action step of Eq. 5 (latent units per slice), scalar or (d,).
    sigma_a0 : broad prior on a_0 (latent units).
    sigma_k : joint encoder noise of Eq. 4 (rad).
    sigma_d : sensor noise of a measured d_t: (6,) for [g_x, g_y, p_1..p_4].
    balance : the sigmas of Eq. 3 for [g_x, g_y, p_1..p_4] (rad/s, body weights); an
        infinite sigma leaves that component unconstrained.
    """

    sigma_m: float | tuple = 0.02
    sigma_w: float | tuple = 0.12
    sigma_a: float | tuple = 0.08
    sigma_a0: float = 3.0
    sigma_k: float = 0.02
    sigma_d: tuple = (0.02, 0.02, 0.02, 0.02, 0.02, 0.02)
    balance: tuple = (0.5, 0.5, 0.25, 0.5, 0.25, 0.25)

    def human_covariance(self, n_joints: int) -> np.ndarray:
        """Diagonal ``(D,)`` of Sigma_m + Sigma_w (rad^2)."""
        sm = np.broadcast_to(np.asarray(self.sigma_m, dtype=np.float64), (n_joints,))
        sw = np.broadcast_to(np.asarray(self.sigma_w, dtype=np.float64), (n_joints,))
        return sm**2 + sw**2

    def action_sigma(self, d: int) -> np.ndarray:
        return np.broadcast_to(np.asarray(self.sigma_a, dtype=np.float64), (d,)).copy()


# ---- predictors ----------------------------------------------------------------------------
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


# ---- the forward model factor with backward samplers ---------------------------------------
class ImitationDynamicsFactor(GPDynamicsFactor):
    r"""``P(s_{t+1} | s_t, a_t)`` by the forward GP, samplable towards every key.

    The residual, ``error`` and Jacobians are those of ``GPDynamicsFactor`` with target
    ``s_{t+1}`` and inputs ``[s_t, a_t]`` (GP input ``z = [s_t; a_t]``). For NBP messages
    against the arrows, :meth:`sample` draws

    - ``s_{t+1}`` from the forward GP given ``(s_t, a_t)``;
    - ``s_t`` from the backward GP ``P(s_t | s_{t+1}, a_t)`` (input ``[s_{t+1}; a_t]``);
    - ``a_t`` from the action GP ``P(a_t | s_t, s_{t+1})`` (input ``[s_t; s_{t+1}]``);

    so ``sample_targets`` lists all three keys whose GP is given; with ``action_proposal``
    the ``a_t`` draws come from ``sample_action_forward`` (the forward GP's lambda-message).

    Parameters
    ----------
    forward : GPPredictor, input ``n + d``, output ``n`` (n = dim of s, d = dim of a).
    next_state, state, action : keys of s_{t+1}, s_t, a_t.
    backward_state : GPPredictor, input ``n + d``, output ``n`` (optional).
    backward_action : GPPredictor, input ``2 n``, output ``d`` (optional).
    action_proposal : ``(mean (d,), cov (d, d))``, optional: draw the message to ``a_t``
        through the forward GP (``sample_action_forward``) with this proposal, instead of
        from ``backward_action``.
    message_variance_scale, newton_steps, state_draws, message_tempering : settings of ``sample_action_forward``.
    """

    def __init__(self, forward, next_state: int, state: int, action: int, *, state_dim: int, action_dim: int,
                 backward_state=None, backward_action=None, action_proposal=None, message_variance_scale: float = 1.0,
                 newton_steps: int = 3, state_draws: int = 16, message_tempering: float = 1.0):
        n, d = int(state_dim), int(action_dim)
        super().__init__(forward, next_state, [state, action], input_dims=[n, d])
        if forward.output_dim != n:
            raise ValueError(f"forward: expected output_dim {n} (the state), got {forward.output_dim}")
        if backward_state is not None and (backward_state.input_dim != n + d or backward_state.output_dim != n):
            raise ValueError(f"backward_state: expected input_dim {n + d} and output_dim {n}, got "
                             f"{backward_state.input_dim} and {backward_state.output_dim}")
        if backward_action is not None and (backward_action.input_dim != 2 * n or backward_action.output_dim != d):
            raise ValueError(f"backward_action: expected input_dim {2 * n} and output_dim {d}, got "
                             f"{backward_action.input_dim} and {backward_action.output_dim}")
        self.next_state, self.state, self.action = int(next_state), int(state), int(action)
        self.backward_state = backward_state
        self.backward_action = backward_action
        self.action_proposal = None
        if action_proposal is not None:
            pm, pc = (np.asarray(x, dtype=np.float64) for x in action_proposal)
            if pm.shape != (d,) or pc.shape != (d, d):
                raise ValueError(f"action_proposal: expected (mean ({d},), cov ({d}, {d})), got {pm.shape}, {pc.shape}")
            self.action_proposal = (pm, np.linalg.cholesky(pc), np.linalg.inv(pc))
        if not (np.isfinite(message_variance_scale) and message_variance_scale > 0):
            raise ValueError(f"message_variance_scale: expected a positive number, got {message_variance_scale}")
        if isinstance(newton_steps, bool) or int(newton_steps) != newton_steps or newton_steps < 1:
            raise ValueError(f"newton_steps: expected a positive integer, got {newton_steps!r}")
        self.message_variance_scale = float(message_variance_scale)
        if not (np.isfinite(message_tempering) and message_tempering > 0):
            raise ValueError(f"message_tempering: expected a positive number, got {message_tempering}")
        self.message_tempering = float(message_tempering)
        self.newton_steps = int(newton_steps)
        if isinstance(state_draws, bool) or int(state_draws) != state_draws or state_draws < 1:
            raise ValueError(f"state_draws: expected a positive integer, got {state_draws!r}")
        self.state_draws = int(state_draws)
        #: ESS of the last forward-weighted message to a_t (its importance weights), for diagnostics
        self.last_action_ess: float | None = None
        targets = [self.next_state]
        if backward_state is not None:
            targets.append(self.state)
        if backward_action is not None or self.action_proposal is not None:
            targets.append(self.action)
        self.sample_targets = tuple(targets)

    def sample(self, target_key, batch, rng):
        """Draw the target ``(S, dim)`` given the other two keys' ``(S, dim)`` values."""
        if target_key == self.next_state:
            return super().sample(target_key, batch, rng)
        if target_key == self.action and self.action_proposal is not None:
            return self.sample_action_forward(batch, rng)
        if target_key == self.state and self.backward_state is not None:
            b = self.check_batch(batch, [self.next_state, self.action])
            Z = np.concatenate([b[self.next_state], b[self.action]], axis=1)
            predictor = self.backward_state
        elif target_key == self.action and self.backward_action is not None:
            b = self.check_batch(batch, [self.state, self.next_state])
            Z = np.concatenate([b[self.state], b[self.next_state]], axis=1)
            predictor = self.backward_action
        else:
            raise NotImplementedError(f"{type(self).__name__} has no sampler of {key_name(target_key)}")
        mean, var = predictor.mean_var(Z)
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var > 0)):
            raise FloatingPointError(f"backward GP of {key_name(target_key)}: non-finite or non-positive prediction")
        return mean + np.sqrt(var) * rng.standard_normal(mean.shape)

    def sample_action_forward(self, batch, rng):
        r"""Draws ``(S, d)`` of the lambda-message to ``a_t`` through the *forward* GP.

        ``lambda(a) = E_{s_t}[ int N(s; mu(s_t, a), c V(s_t, a)) lambda(s_{t+1}) ds ]`` with
        ``s_t`` the batch's draws (its incoming message) and ``lambda(s_{t+1})`` the
        moment-matched Gaussian ``N(m, C)`` of the batch's ``s_{t+1}`` draws (the balance
        evidence on ``d_{t+1}`` and the messages from later slices), so the inner integral
        is ``N(mu(s_t, a); m, C + c V)`` in closed form (Rao-Blackwellised: no point
        evaluation of a 10-D density, no importance weights). For each of ``state_draws``
        draws ``s_j`` the GP mean is linearised in ``a`` (Gauss-Newton from the proposal
        mean, ``newton_steps`` steps), which makes ``lambda_j(a)`` a Gaussian in ``a``
        (its Laplace evidence as weight; directions the GP leaves free get the weak
        precision ``1e-2`` of ``action_proposal``'s); the message is their mixture and
        ``S`` draws of it are returned. ``c`` is ``message_variance_scale``; the message is
        raised to the power ``message_tempering`` (``lambda^beta``: its covariance / beta);
        ``last_action_ess`` keeps the effective number of mixture components.
        """
        b = self.check_batch(batch, [self.state, self.next_state])
        st, s1 = b[self.state], b[self.next_state]
        S, n = st.shape
        pm, _, pP = self.action_proposal
        d = pm.shape[0]
        m = s1.mean(0)
        C = np.cov(s1, rowvar=False) + 1e-9 * np.eye(n)
        J = min(self.state_draws, S)
        sj = st[rng.choice(S, size=J, replace=False)]
        ridge = 1e-2 * pP
        a = np.broadcast_to(pm, (J, d)).copy()
        for _ in range(self.newton_steps):
            mean, var, dmean, _ = self.predictor.mean_var_jacobian(np.concatenate([sj, a], axis=1))
            if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var > 0)):
                raise FloatingPointError("forward GP of the action message: non-finite or non-positive prediction")
            G = dmean[:, :, n:]                                     # (J, n, d)
            W = self.message_tempering * np.linalg.inv(C[None] + self.message_variance_scale * var[:, :, None] * np.eye(n)[None])
            r = mean - m
            H = np.einsum("jki,jkl,jlm->jim", G, W, G) + ridge
            g = np.einsum("jki,jkl,jl->ji", G, W, r) + (a - pm) @ ridge
            a = a - np.linalg.solve(H, g[..., None])[..., 0]
        mean, var = self.predictor.mean_var(np.concatenate([sj, a], axis=1))
        cov = (C[None] + self.message_variance_scale * var[:, :, None] * np.eye(n)[None]) / self.message_tempering
        r = mean - m
        quad = np.einsum("ji,ji->j", r, np.linalg.solve(cov, r[..., None])[..., 0])
        log_w = -0.5 * quad - 0.5 * np.linalg.slogdet(cov)[1] - 0.5 * np.linalg.slogdet(H)[1]
        w = np.exp(log_w - log_w.max())
        w /= w.sum()
        self.last_action_ess = float(1.0 / np.sum(w * w))
        comp = rng.choice(J, size=S, p=w)
        Lh = np.linalg.cholesky(np.linalg.inv(H))
        return a[comp] + np.einsum("sij,sj->si", Lh[comp], rng.standard_normal((S, d)))


# ---- the graph ---------------------------------------------------------------------------
@dataclass
class ImitationDBN:
    """A built DBN: the graph, initial values and the keys by role.

    graph : gtsam.NonlinearFactorGraph; initial : gtsam.Values (every variable);
    actions : keys A(0..T-1); states : keys S(0..T) (empty without a forward model);
    factor_counts : number of factors by role ("human", "smoothness", "action_prior",
    "robot_kinematics", "sensors", "dynamics", "balance").
    """

    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    actions: list[int]
    states: list[int]
    factor_counts: dict[str, int] = field(default_factory=dict)

    @property
    def ordering(self) -> list[int]:
        """Variables in time order (a_t, s_{t+1} interleaved after s_0) for NBP sweeps."""
        if not self.states:
            return list(self.actions)
        order = [self.states[0]]
        for a, s in zip(self.actions, self.states[1:]):
            order += [a, s]
        return order


def build_imitation_graph(space: ActionSpace, human_motion, noise: ImitationNoise = ImitationNoise(), *,
                          forward=None, backward_state=None, backward_action=None, start_joints=None,
                          start_dynamics=None, balance: bool = False, initial_actions=None,
                          initial_states=None, action_message: str = "backward", proposal_scale: float = 2.0,
                          message_variance_scale: float = 1.0, state_draws: int = 16,
                          message_tempering: float = 1.0) -> ImitationDBN:
    """The DBN of Fig. 1 for the T slices of ``human_motion``.

    Parameters
    ----------
    space : ActionSpace (C: (D, d), mean: (D,)).
    human_motion : (T, D) demonstration m_t (rad).
    noise : ImitationNoise.
    forward, backward_state, backward_action : GP predictors of the forward model and the
        backward samplers (see ``ImitationDynamicsFactor``); without ``forward`` the graph
        has the action variables only (the human-only beliefs of the bootstrap trials).
    start_joints : (D,) measured joint angles theta_0 of the start state (Eq. 4 factor).
    start_dynamics : (6,) measured d_0 (Gaussian sensor-model factor).
    balance : add the balance evidence P(b_t = 1 | d_t) (Eq. 3) for t = 1..T.
    initial_actions : (T, d) starting values of a_t (default: the kinematic posterior mean).
    initial_states : (T+1, n) starting values of s_t (default: zeros; k_0 from theta_0).
    action_message : how the dynamics factors' NBP messages to a_t are drawn: "backward"
        (the action GP ``P(a_t | s_t, s_{t+1})``, the paper's backward GP) or "forward"
        (``ImitationDynamicsFactor.sample_action_forward``: the forward GP's lambda-message,
        linearised from the kinematic posterior mean of a_t, whose marginal covariance
        times ``proposal_scale**2`` scales the weak ridge; predictive variance times
        ``message_variance_scale``; ``state_draws`` draws of s_t; the message to the power
        ``message_tempering``).
    """
    if action_message not in ("backward", "forward"):
        raise ValueError(f"action_message: expected 'backward' or 'forward', got {action_message!r}")
    if not (np.isfinite(proposal_scale) and proposal_scale > 0):
        raise ValueError(f"proposal_scale: expected a positive number, got {proposal_scale}")
    m = np.asarray(human_motion, dtype=np.float64)
    D, d = space.C.shape
    if m.ndim != 2 or m.shape[1] != D or m.shape[0] < 1:
        raise ValueError(f"human_motion: expected shape (T, {D}), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("human_motion: contains NaN or infinite values")
    T = m.shape[0]
    n = d + DYNAMICS_DIM
    graph = gtsam.NonlinearFactorGraph()
    counts = {"human": 0, "smoothness": 0, "action_prior": 0, "robot_kinematics": 0, "sensors": 0,
              "dynamics": 0, "balance": 0}
    cov_h = noise.human_covariance(D)
    actions = [action_key(t) for t in range(T)]
    for t in range(T):
        graph.add(LinearGaussianFactor(actions[t], space.C, cov_h, measured=m[t], mean=space.mean))
        counts["human"] += 1
    sa = noise.action_sigma(d)
    graph.add(LinearGaussianFactor(actions[0], np.eye(d), np.full(d, noise.sigma_a0**2), measured=np.zeros(d)))
    counts["action_prior"] += 1
    for t in range(T - 1):
        graph.add(SmoothnessFactor(actions[t], actions[t + 1], sa))
        counts["smoothness"] += 1
    initial = gtsam.Values()
    if initial_actions is None:
        initial_actions = kinematic_posterior(space, m, noise)[0]
    initial_actions = np.asarray(initial_actions, dtype=np.float64)
    if initial_actions.shape != (T, d):
        raise ValueError(f"initial_actions: expected shape ({T}, {d}), got {initial_actions.shape}")
    for t in range(T):
        initial.insert(actions[t], initial_actions[t])
    states: list[int] = []
    if forward is not None:
        if forward.input_dim != n + d or forward.output_dim != n:
            raise ValueError(f"forward: expected input_dim {n + d} and output_dim {n}, got "
                             f"{forward.input_dim} and {forward.output_dim}")
        states = [state_key(t) for t in range(T + 1)]
        proposals = [None] * T
        if action_message == "forward":
            pmean, pcov = kinematic_marginals(space, m, noise)
            proposals = [(pmean[t], proposal_scale**2 * pcov[t]) for t in range(T)]
        for t in range(T):
            graph.add(ImitationDynamicsFactor(forward, states[t + 1], states[t], actions[t], state_dim=n,
                                              action_dim=d, backward_state=backward_state,
                                              backward_action=backward_action, action_proposal=proposals[t],
                                              message_variance_scale=message_variance_scale,
                                              state_draws=state_draws, message_tempering=message_tempering))
            counts["dynamics"] += 1
        Ck = np.zeros((D, n))
        Ck[:, :d] = space.C
        if start_joints is not None:
            theta0 = np.asarray(start_joints, dtype=np.float64)
            graph.add(LinearGaussianFactor(states[0], Ck, np.full(D, noise.sigma_k**2), measured=theta0,
                                           mean=space.mean))
            counts["robot_kinematics"] += 1
        if start_dynamics is not None:
            Cd = np.zeros((DYNAMICS_DIM, n))
            Cd[:, d:] = np.eye(DYNAMICS_DIM)
            graph.add(LinearGaussianFactor(states[0], Cd, np.asarray(noise.sigma_d, dtype=np.float64)**2,
                                           measured=np.asarray(start_dynamics, dtype=np.float64)))
            counts["sensors"] += 1
        if balance:
            sig = np.asarray(noise.balance, dtype=np.float64)
            used = np.nonzero(np.isfinite(sig))[0]
            for t in range(1, T + 1):
                graph.add(BalancePrior(states[t], n, d + used, sig[used]))
                counts["balance"] += 1
        if initial_states is None:
            initial_states = np.zeros((T + 1, n))
            if start_joints is not None:
                initial_states[:, :d] = space.encode(np.asarray(start_joints, dtype=np.float64))
        initial_states = np.asarray(initial_states, dtype=np.float64)
        if initial_states.shape != (T + 1, n):
            raise ValueError(f"initial_states: expected shape ({T + 1}, {n}), got {initial_states.shape}")
        for t in range(T + 1):
            initial.insert(states[t], initial_states[t])
    elif balance:
        raise ValueError("balance: the balance evidence needs the forward model (forward=...)")
    return ImitationDBN(graph, initial, actions, states, counts)


def kinematic_posterior(space: ActionSpace, human_motion, noise: ImitationNoise = ImitationNoise()):
    """Exact Gaussian ``P(a_{0..T-1} | m_{0..T-1})`` of the human-only part of the DBN.

    The chain of Eq. 1 (with the joint mean), Eq. 5 and the broad prior on a_0 is
    linear-Gaussian, so its beliefs B(a_t) are the marginals of this joint Gaussian.
    Returns ``mean: (T, d)`` and the Cholesky factor ``L: (T d, T d)`` of the joint
    *precision* (``Lambda = L L^T``; draw ``a = mean + solve(L^T, eps)``).
    """
    m = np.asarray(human_motion, dtype=np.float64)
    D, d = space.C.shape
    if m.ndim != 2 or m.shape[1] != D:
        raise ValueError(f"human_motion: expected shape (T, {D}), got {m.shape}")
    T = m.shape[0]
    inv_h = 1.0 / noise.human_covariance(D)
    Ht = space.C.T @ (space.C * inv_h[:, None])            # (d, d)
    bt = ((m - space.mean) * inv_h) @ space.C               # (T, d)
    inv_a = 1.0 / noise.action_sigma(d) ** 2
    P = np.zeros((T * d, T * d))
    for t in range(T):
        sl = slice(t * d, (t + 1) * d)
        P[sl, sl] += Ht
    P[:d, :d] += np.eye(d) / noise.sigma_a0**2
    for t in range(T - 1):
        a, b = slice(t * d, (t + 1) * d), slice((t + 1) * d, (t + 2) * d)
        P[a, a] += np.diag(inv_a)
        P[b, b] += np.diag(inv_a)
        P[a, b] -= np.diag(inv_a)
        P[b, a] -= np.diag(inv_a)
    L = np.linalg.cholesky(P)
    mean = np.linalg.solve(P, bt.reshape(-1)).reshape(T, d)
    return mean, L


def kinematic_marginals(space: ActionSpace, human_motion, noise: ImitationNoise = ImitationNoise()):
    """Marginal means ``(T, d)`` and covariances ``(T, d, d)`` of ``kinematic_posterior``."""
    mean, L = kinematic_posterior(space, human_motion, noise)
    T, d = mean.shape
    Linv = np.linalg.inv(L)
    cov = Linv.T @ Linv
    blocks = np.stack([cov[t * d:(t + 1) * d, t * d:(t + 1) * d] for t in range(T)])
    return mean, 0.5 * (blocks + np.swapaxes(blocks, 1, 2))


def sample_kinematic_posterior(mean: np.ndarray, L: np.ndarray, n: int, rng: np.random.Generator,
                               scale: float = 1.0) -> np.ndarray:
    """``n`` joint draws ``(n, T, d)`` of the kinematic posterior (std multiplied by ``scale``)."""
    T, d = mean.shape
    eps = rng.standard_normal((T * d, n))
    dev = np.linalg.solve(L.T, eps).T.reshape(n, T, d)
    return mean[None] + scale * dev
