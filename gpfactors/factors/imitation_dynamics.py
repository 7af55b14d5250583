r"""The forward-model factor of the imitation DBN: ``P(s_{t+1} | s_t, a_t)``, samplable towards every key.

A :class:`GPDynamicsFactor` whose NBP messages against the arrows (to ``s_t`` and ``a_t``)
come from backward GPs or from the forward GP's own lambda-message; see
:mod:`gpfactors.models.imitation.dbn` for the graph it lives in.
"""

from __future__ import annotations

import numpy as np

from gpfactors.errors import NumericalError
from gpfactors.factors.base import as_generator, key_name
from gpfactors.factors.gp_dynamics import GPDynamicsFactor

__all__ = ["ImitationDynamicsFactor"]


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
    forward : GPPredictor, input ``n + d`` (plus the control's), output ``n`` (n = dim of s, d = dim of a).
    next_state, state, action : keys of s_{t+1}, s_t, a_t.
    backward_state : GPPredictor, input ``n + d``, output ``n`` (optional).
    backward_action : GPPredictor, input ``2 n``, output ``d`` (optional).
    action_proposal : ``(mean (d,), cov (d, d))``, optional: draw the message to ``a_t``
        through the forward GP (``sample_action_forward``) with this proposal, instead of
        from ``backward_action``.
    message_variance_scale, newton_steps, state_draws, message_tempering : settings of ``sample_action_forward``.
    control : ``(u,)`` fixed last inputs of the forward GP (``z = [s_t; a_t; control]``, e.g. the
        slice's phase), as ``GPDynamicsFactor``'s: factors that differ only in it stack.
    """

    def __init__(self, forward, next_state: int, state: int, action: int, *, state_dim: int, action_dim: int,
                 backward_state=None, backward_action=None, action_proposal=None, message_variance_scale: float = 1.0,
                 newton_steps: int = 3, state_draws: int = 16, message_tempering: float = 1.0, control=None):
        n, d = int(state_dim), int(action_dim)
        super().__init__(forward, next_state, [state, action], input_dims=[n, d], control=control)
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

    def _forward_inputs(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The forward GP's inputs ``[s_t, a_t, control]`` of ``states: (S, n)``, ``actions: (S, d)``."""
        return self.gp_inputs({self.state: states, self.action: actions})

    def sample(self, target_key, batch, rng):
        """Draw the target ``(S, dim)`` given the other two keys' ``(S, dim)`` values.

        ``rng``: a ``numpy.random.Generator`` or an int seed.
        """
        rng = as_generator(rng)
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
            raise NumericalError(f"backward GP of {key_name(target_key)}: non-finite or non-positive prediction")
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
        ``rng``: a ``numpy.random.Generator`` or an int seed.
        """
        rng = as_generator(rng)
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
            mean, var, dmean, _ = self.predictor.mean_var_jacobian(self._forward_inputs(sj, a))
            if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var > 0)):
                raise NumericalError("forward GP of the action message: non-finite or non-positive prediction")
            G = dmean[:, :, n:n + d]                                # (J, n, d)
            W = self.message_tempering * np.linalg.inv(C[None] + self.message_variance_scale * var[:, :, None] * np.eye(n)[None])
            r = mean - m
            H = np.einsum("jki,jkl,jlm->jim", G, W, G) + ridge
            g = np.einsum("jki,jkl,jl->ji", G, W, r) + (a - pm) @ ridge
            a = a - np.linalg.solve(H, g[..., None])[..., 0]
        mean, var = self.predictor.mean_var(self._forward_inputs(sj, a))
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
