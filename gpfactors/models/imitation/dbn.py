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
  t = 1..T, added only for constrained trials; with ``expected_balance`` also its cost in
  expectation over the forward model's predictive variance, ``ExpectedBalanceFactor`` on
  ``(S(t), A(t))`` (not in the paper: its MAP reading drops that term).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import A, S

from gpfactors.factors import (BalancePrior, ExpectedBalanceFactor, ImitationDynamicsFactor, LinearGaussianFactor,
                               SmoothnessFactor)
from gpfactors.models.imitation.action_space import ActionSpace
from gpfactors.models.imitation.predictors import ConcatPredictor, ScaledVariancePredictor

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
    "kinematic_probes",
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
                          message_tempering: float = 1.0, previous_action=None, expected_balance: float = 0.0,
                          balance_forward=None, forward_controls=None) -> ImitationDBN:
    """The DBN of Fig. 1 for the T slices of ``human_motion``.

    Parameters
    ----------
    space : ActionSpace (C: (D, d), mean: (D,)).
    human_motion : (T, D) demonstration m_t (rad).
    noise : ImitationNoise.
    forward, backward_state, backward_action : GP predictors of the forward model and the
        backward samplers (see ``ImitationDynamicsFactor``), one for every slice or a
        sequence of T, one per slice (a forward model with a phase input,
        ``ForwardModels.at``); without ``forward`` the graph has the action variables only
        (the human-only beliefs of the bootstrap trials).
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
    previous_action : (d,) the action executed just before slice 0 (a DBN of the remaining
        slices of a running trial): the prior on ``a_0`` is then the smoothness step of
        Eq. 5 from it, ``a_0 = previous_action + v_a``, instead of the broad prior.
    expected_balance : with ``balance``, the weight of an ``ExpectedBalanceFactor`` on every
        slice's ``(s_t, a_t)`` (0: none): the balance cost of the forward model's predictive
        variance, from ``balance_forward`` (default ``forward``; one predictor or T, give
        the unscaled ones where ``forward`` has its variance scaled for MAP).
    forward_controls : ``(T, u)`` fixed last inputs of the forward predictors per slice
        (``z_t = [s_t; a_t; forward_controls[t]]``, the phase input), for the dynamics and the
        expected-balance factors; with one forward predictor for every slice their factors
        then stack (one batched GP call). The backward predictors take ``[s_{t+1}; a_t]`` and
        ``[s_t; s_{t+1}]`` as they are.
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
    if previous_action is None:
        graph.add(LinearGaussianFactor(actions[0], np.eye(d), np.full(d, noise.sigma_a0**2), measured=np.zeros(d)))
    else:
        prev = np.asarray(previous_action, dtype=np.float64)
        if prev.shape != (d,) or not np.all(np.isfinite(prev)):
            raise ValueError(f"previous_action: expected a finite ({d},) action, got shape {prev.shape}")
        graph.add(LinearGaussianFactor(actions[0], np.eye(d), sa**2, measured=prev))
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
        forwards = _per_slice("forward", forward, T)
        backward_states = _per_slice("backward_state", backward_state, T)
        backward_actions = _per_slice("backward_action", backward_action, T)
        controls = [None] * T
        u = 0
        if forward_controls is not None:
            fc = np.asarray(forward_controls, dtype=np.float64)
            if fc.ndim != 2 or fc.shape[0] != T or not np.all(np.isfinite(fc)):
                raise ValueError(f"forward_controls: expected a finite ({T}, u) array, got shape {fc.shape}")
            controls, u = list(fc), fc.shape[1]
        for f in forwards:
            if f.input_dim != n + d + u or f.output_dim != n:
                raise ValueError(f"forward: expected input_dim {n + d + u} and output_dim {n}, got "
                                 f"{f.input_dim} and {f.output_dim}")
        states = [state_key(t) for t in range(T + 1)]
        proposals = [None] * T
        if action_message == "forward":
            pmean, pcov = kinematic_marginals(space, m, noise)
            proposals = [(pmean[t], proposal_scale**2 * pcov[t]) for t in range(T)]
        for t in range(T):
            graph.add(ImitationDynamicsFactor(forwards[t], states[t + 1], states[t], actions[t], state_dim=n,
                                              action_dim=d, backward_state=backward_states[t],
                                              backward_action=backward_actions[t], action_proposal=proposals[t],
                                              message_variance_scale=message_variance_scale,
                                              state_draws=state_draws, message_tempering=message_tempering,
                                              control=controls[t]))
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
            if expected_balance > 0:
                risk = _per_slice("balance_forward", forward if balance_forward is None else balance_forward, T)
                for t in range(T):
                    graph.add(ExpectedBalanceFactor(risk[t], states[t], actions[t], state_dim=n, action_dim=d,
                                                    indices=d + used, sigmas=sig[used], weight=expected_balance,
                                                    control=controls[t]))
                counts["expected_balance"] = T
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


def _per_slice(name: str, predictor, T: int) -> list:
    """``predictor`` for each of the T slices: one predictor repeated, or a sequence of T."""
    if predictor is None or hasattr(predictor, "mean_var"):
        return [predictor] * T
    out = list(predictor)
    if len(out) != T:
        raise ValueError(f"{name}: expected one predictor or a sequence of {T} (one per slice), got {len(out)}")
    return out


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


def kinematic_probes(mean: np.ndarray, L: np.ndarray, amplitude: float) -> np.ndarray:
    """The ``2 d`` action sequences ``(2 d, T, d)`` of a star design around the kinematic
    posterior's mean ``mean: (T, d)``: sequence ``2 k`` is the mean plus ``amplitude``
    standard deviations of component k at every slice, sequence ``2 k + 1`` the mean minus
    them (a constant offset). The standard deviation of component k is the median over the
    slices of its marginal one (``L``: the Cholesky factor of the joint precision, as
    ``kinematic_posterior`` returns)."""
    mean = np.asarray(mean, dtype=np.float64)
    T, d = mean.shape
    if not (np.isfinite(amplitude) and amplitude > 0):
        raise ValueError(f"amplitude: expected a positive number, got {amplitude!r}")
    L_inv = np.linalg.solve(L, np.eye(T * d))          # Lambda^-1 = L^-T L^-1
    sd = np.median(np.sqrt((L_inv ** 2).sum(0)).reshape(T, d), axis=0)
    out = np.repeat(mean[None], 2 * d, axis=0)
    for k in range(d):
        out[2 * k, :, k] += amplitude * sd[k]
        out[2 * k + 1, :, k] -= amplitude * sd[k]
    return out


def sample_kinematic_posterior(mean: np.ndarray, L: np.ndarray, n: int, rng: np.random.Generator,
                               scale: float = 1.0) -> np.ndarray:
    """``n`` joint draws ``(n, T, d)`` of the kinematic posterior (std multiplied by ``scale``)."""
    T, d = mean.shape
    eps = rng.standard_normal((T * d, n))
    dev = np.linalg.solve(L.T, eps).T.reshape(n, T, d)
    return mean[None] + scale * dev
