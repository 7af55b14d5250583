r"""The most probable action sequence over NBP's beliefs ``B(a_t)`` (imitation paper Sec. VI).

The paper executes ``argmax_a B(a_t)``; read as the joint maximiser, this is max-product
over the beliefs' particle sets (``rollout_viterbi``) scored by the DBN's own factors:
human kinematics (Eq. 1) and the prior on ``a_0`` per candidate, smoothness (Eq. 5) per
consecutive pair, and the balance evidence (Eq. 3) on the forward GP's prediction along
the path. Settings: ``SequenceSelection`` of ``ImitationConfig``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple, Protocol

import numpy as np

from gpfactors.models.imitation.action_sequence import rollout_viterbi
from gpfactors.models.imitation.action_space import ActionSpace
from gpfactors.models.imitation.config import ImitationConfig
from gpfactors.models.imitation.forward_models import ForwardModels
from gpfactors.models.imitation.records import TrialRecord

__all__ = ["PlanningState", "SelectedSequence", "action_candidates", "select_action_sequence"]


class PlanningState(Protocol):
    """What planning reads of the loop's state (``gpfactors.control.imitation_loop.ImitationState``).

    config : ImitationConfig; space : ActionSpace (C: (D, d));
    slice_motion : (T, D) human posture at the end of each slice; n_slices : T;
    models : the fitted ForwardModels (None before the first fit);
    start_state : (n,) measured s_0; start_joints : (D,) measured theta_0;
    trials : the TrialRecord s so far; actions : each trial's slice actions (T, d).
    """

    config: ImitationConfig
    space: ActionSpace
    slice_motion: np.ndarray
    models: ForwardModels | None
    start_state: np.ndarray | None
    start_joints: np.ndarray | None
    trials: list[TrialRecord]
    actions: list[np.ndarray]

    @property
    def n_slices(self) -> int: ...


class SelectedSequence(NamedTuple):
    """``select_action_sequence``'s answer: ``actions: (T, d)``, ``states: (T+1, n)`` the
    forward GP's mean rollout along them, ``score`` (the maximised DBN score),
    ``candidates: (T, N, d)``, ``index: (T,)`` the chosen candidate per slice."""

    actions: np.ndarray
    states: np.ndarray
    score: float
    candidates: np.ndarray
    index: np.ndarray


def action_candidates(beliefs: Sequence, n: int | None = None, n_starts: int = 32) -> np.ndarray:
    """Candidate actions ``(T, N + 1, d)`` of T beliefs ``B(a_t)`` (``GaussianMixture`` s):
    each belief's mode first, then the means of its ``n`` heaviest components (default all;
    a belief with fewer repeats its heaviest)."""
    beliefs = list(beliefs)
    if not beliefs:
        raise ValueError("beliefs: expected at least one GaussianMixture")
    n = min(b.n_components for b in beliefs) if n is None else int(n)
    if n < 1:
        raise ValueError(f"n: expected a positive integer, got {n}")
    out = []
    for b in beliefs:
        order = np.argsort(-b.weights, kind="stable")
        order = np.concatenate([order, np.full(max(0, n - order.size), order[0])])[:n]
        out.append(np.vstack([b.mode(n_starts=n_starts)[None], b.means[order]]))
    return np.stack(out)


def select_action_sequence(state: PlanningState, beliefs: Sequence, n: int | None = None, *,
                           anchors: Sequence[np.ndarray] = (), rounds: int = 1, jitter: float = 0.5,
                           rng: np.random.Generator | None = None, variance_weight: float = 1.0,
                           beam: int | None = None) -> SelectedSequence:
    r"""The most probable action sequence over the particle sets of NBP's beliefs ``B(a_t)``.

    Max-product over the candidates of ``action_candidates`` (``rollout_viterbi``) with the
    DBN's factors as scores: human kinematics (Eq. 1) and the prior on ``a_0`` per
    candidate, smoothness (Eq. 5) per consecutive pair, and the balance evidence (Eq. 3)
    on ``d_{t+1}`` of the forward GP's prediction from the path's rolled-out state ``s_t``
    and the candidate, in expectation over its predictive variance:
    ``sum_i -(mu_i^2 + V_i) / (2 sigma_i^2)``. The state is the GP's mean rollout from the
    measured start state (the motion is executed open loop: the plan's states are those
    the model predicts for it, as MAP's near-equality dynamics factors make them).

    state : the loop's state after the bootstrap (``PlanningState``: the fitted forward
        model, the measured start state, the slices' human postures, the DBN variances).
    beliefs : T ``GaussianMixture`` s over ``a_t: (d,)``.
    n : belief particles per slice (default: all).
    anchors : action sequences ``(T, d)`` added to every slice's candidates and scored
        as whole paths too (the loop passes the best executed plan so far, which MAP uses
        as its starting point): the answer never scores below them or the modes' path.
    rounds : with ``rounds > 1``, max-product particle BP rounds: after each round half
        of the belief particles are replaced by draws around the chosen path,
        ``a_t + jitter^r L_t eps`` (``L_t`` the Cholesky factor of ``B(a_t)`` 's
        covariance, r the round), and the chosen path is kept as a candidate.
    rng : Generator for those draws (required when ``rounds > 1``).
    variance_weight : weight of the predictive variance in the balance score (1: the
        expectation above; 0: the balance of the mean rollout only, as MAP's near-equality
        dynamics factors score it).
    beam : survivors extended per slice (``rollout_viterbi``; default all).
    """
    cfg = state.config
    if state.models is None or state.start_state is None:
        raise ValueError("state: the sequence selection needs the fitted forward model (run the bootstrap first)")
    if isinstance(rounds, bool) or int(rounds) != rounds or rounds < 1:
        raise ValueError(f"rounds: expected a positive integer, got {rounds!r}")
    if rounds > 1 and rng is None:
        raise ValueError("rng: expected a numpy Generator when rounds > 1")
    if not (np.isfinite(jitter) and 0 < jitter <= 1):
        raise ValueError(f"jitter: expected a scale in (0, 1], got {jitter}")
    if not (np.isfinite(variance_weight) and variance_weight >= 0):
        raise ValueError(f"variance_weight: expected >= 0, got {variance_weight}")
    beliefs = list(beliefs)
    base = action_candidates(beliefs, n)
    T, N, d = base.shape
    if T != state.n_slices or d != cfg.n_components:
        raise ValueError(f"beliefs: expected {state.n_slices} beliefs over ({cfg.n_components},), got {T} over ({d},)")
    anchors = [np.asarray(x, dtype=np.float64) for x in anchors]
    for x in anchors:
        if x.shape != (T, d):
            raise ValueError(f"anchors: expected ({T}, {d}) action sequences, got {x.shape}")
    fixed = np.concatenate([base[:, :1]] + [x[:, None] for x in anchors], axis=1)     # modes, anchors
    space, noise = state.space, cfg.noise
    D = space.C.shape[0]
    inv_h = 1.0 / noise.human_covariance(D)
    inv_a = 1.0 / noise.action_sigma(d) ** 2
    sig = np.asarray(noise.balance, dtype=np.float64)
    used = np.nonzero(np.isfinite(sig))[0]
    w_bal = 0.5 / sig[used] ** 2
    models = state.models
    first_slice = int(getattr(state, "first_slice", 0))     # the phase of a running trial's remaining slices
    chols = np.stack([np.linalg.cholesky(b.covariance() + 1e-12 * np.eye(d)) for b in beliefs])
    particles = base[:, 1:]
    cand = np.concatenate([fixed, particles], axis=1)
    refs = [np.full(T, i, dtype=np.intp) for i in range(fixed.shape[1])]
    choice = None
    for r in range(int(rounds)):
        if r > 0:
            best = cand[np.arange(T), choice.index]
            h = particles.shape[1] // 2
            eps = rng.standard_normal((T, h, d))
            moved = best[:, None] + jitter**r * np.einsum("tij,thj->thi", chols, eps)
            cand = np.concatenate([fixed, best[:, None], moved, particles[:, :particles.shape[1] - h]], axis=1)
            refs = [np.full(T, i, dtype=np.intp) for i in range(fixed.shape[1] + 1)]
        resid = state.slice_motion[:, None, :] - space.mean - np.einsum("jk,tnk->tnj", space.C, cand)
        unary = -0.5 * np.einsum("tnj,j->tn", resid * resid, inv_h)
        unary[0] += -0.5 * np.sum(cand[0] ** 2, axis=1) / noise.sigma_a0**2
        diff = cand[1:, None, :, :] - cand[:-1, :, None, :]              # (T-1, N_i, N_j, d)
        pairwise = -0.5 * np.einsum("tijk,k->tij", diff * diff, inv_a)

        def transition(t, states, idx, cand=cand):
            mean, var = models.predict(states, cand[t][idx], first_slice + t)
            dd, vv = mean[:, d + used], var[:, d + used]
            return mean, -((dd * dd + variance_weight * vv) @ w_bal)

        # the modes' path (the paper's argmax B(a_t)), the anchors and the previous round's
        # path as reference paths: the chosen sequence never scores below them
        choice = rollout_viterbi(unary, pairwise, state.start_state, transition, references=refs, beam=beam)
    actions = cand[np.arange(T), choice.index]
    return SelectedSequence(actions, choice.states, choice.score, cand, choice.index)
