r"""What the imitation loop measures and keeps of each trial.

The human motion ``m_t`` is the mean of the time-normalised repetitions
(``human_motion``); one DBN slice spans ``stride`` control steps, and the joint targets
of slice actions are interpolated linearly between the slices' postures
(``slice_targets``). After a trial, the tuples ``(s_t, a_t) -> s_{t+1}`` join the data
(``TransitionData``), with ``k_t = C^T (theta_t - mean)`` (single-slice maximum likelihood
from the measured joint angles) and ``d_t`` from the sensors (``trial_states``,
``trial_transitions``).

Per-trial log (``TrialRecord``): balance duration (control steps before a fall), the
summed balance log-likelihood ``sum_t log P(b_t = 1 | d_t)`` over the T control steps of
the motion (Eq. 3 with its normaliser, ``balance_loglik``; after a fall the fallen
state's ``d`` is held for the remaining steps), the RMS joint error of the measured joint
angles to the demonstration (over the steps before the fall) and that of the commanded
targets (over the whole motion).

A trial's measurements are plain arrays (any object with ``q: (R, D)``, ``d: (R, 6)`` and
``fall_step``, such as ``gpfactors.sim.trials.TrialResult``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from gpfactors.models.imitation.action_space import ActionSpace

__all__ = ["PHASES", "TransitionData", "TrialRecord", "balance_loglik", "human_motion", "slice_targets",
           "training_subset", "trial_states", "trial_transitions"]

#: the loop's phases, in order
PHASES = ("bootstrap", "constrained")


@dataclass
class TrialRecord:
    """One trial of the loop (``index`` counts from 1 over both phases).

    inference_seconds : the plan inferred before the trial; replans : re-inferences while
    it ran (closed loop, ``gpfactors.control.closed_loop``; 0 open loop);
    replan_seconds : their median wall time (None without replans); kept_from : the index
    of the full-balance trial whose actions this trial executed again
    (``LoopSettings.keep_balanced``; None: its actions were inferred or drawn).
    """

    index: int
    phase: str
    balance_duration: int
    balance_loglik: float
    rms_joint_error: float
    rms_command_error: float
    fell: bool
    fall_cause: str | None
    inference_seconds: float
    data_points: int
    replans: int = 0
    replan_seconds: float | None = None
    kept_from: int | None = None

    def to_dict(self) -> dict:
        return asdict(self)


# ---- the human motion and the trial measurements ------------------------------------------
def human_motion(demonstrations: Sequence[np.ndarray], length: int | None = None) -> np.ndarray:
    """Mean of the repetitions, each resampled linearly to ``length`` frames (default: the
    first one's). demonstrations: sequence of ``(T_i, D)``; returns ``(length, D)``."""
    demos = [np.asarray(q, dtype=np.float64) for q in demonstrations]
    if not demos:
        raise ValueError("demonstrations: expected at least one (T, D) array")
    T = demos[0].shape[0] if length is None else int(length)
    if T < 2:
        raise ValueError(f"length: expected at least 2 frames, got {T}")
    out = []
    for q in demos:
        src = np.linspace(0.0, 1.0, q.shape[0])
        dst = np.linspace(0.0, 1.0, T)
        out.append(np.stack([np.interp(dst, src, q[:, j]) for j in range(q.shape[1])], axis=1))
    return np.mean(out, axis=0)


def balance_loglik(d: np.ndarray, sigmas, length: int) -> float:
    """``sum_{t=1..length} log N(d_t; 0, diag(sigmas^2))`` of the rows ``d: (R, 6)`` (row 0
    the start state, excluded; components with an infinite sigma left out); missing rows
    after a fall repeat the last row."""
    d = np.asarray(d, dtype=np.float64)
    sig = np.asarray(sigmas, dtype=np.float64)
    used = np.isfinite(sig)           # an infinite sigma: component not constrained
    d, sig = d[:, used], sig[used]
    rows = d[1:length + 1]
    if rows.shape[0] < length:
        rows = np.concatenate([rows, np.repeat(d[-1:], length - rows.shape[0], axis=0)])
    z = rows / sig
    return float(np.sum(-0.5 * z * z - np.log(sig) - 0.5 * math.log(2 * math.pi)))


def slice_targets(space: ActionSpace, actions: np.ndarray, start_pose: np.ndarray, stride: int) -> np.ndarray:
    """Joint targets ``(T stride, D)`` of slice actions ``(T, d)``: linear interpolation from
    the previous slice's posture (the start pose before slice 0) to ``C a_t + mean``."""
    posts = space.decode(actions)
    prev = np.vstack([start_pose[None], posts[:-1]])
    frac = (np.arange(1, stride + 1) / stride)[None, :, None]
    return (prev[:, None] + frac * (posts - prev)[:, None]).reshape(-1, posts.shape[1])


# ---- data ------------------------------------------------------------------------------------
@dataclass
class TransitionData:
    """Tuples ``(s_t, a_t, s_{t+1})``: ``S: (N, n)``, ``A: (N, d)``, ``S_next: (N, n)``, the
    trial each came from (``trial: (N,)``) and its slice t (``slice_index: (N,)``; None:
    each trial's tuples are its slices 0, 1, ... in order)."""

    S: np.ndarray
    A: np.ndarray
    S_next: np.ndarray
    trial: np.ndarray
    slice_index: np.ndarray | None = None

    def __post_init__(self):
        if self.slice_index is None:
            idx = np.zeros(len(self.trial), dtype=np.int64)
            for tr in np.unique(self.trial):
                rows = np.nonzero(self.trial == tr)[0]
                idx[rows] = np.arange(rows.size)
            self.slice_index = idx
        self.slice_index = np.asarray(self.slice_index, dtype=np.int64)
        if self.slice_index.shape != (len(self.trial),):
            raise ValueError(f"slice_index: expected shape ({len(self.trial)},), got {self.slice_index.shape}")

    @classmethod
    def empty(cls, n: int, d: int) -> "TransitionData":
        return cls(np.zeros((0, n)), np.zeros((0, d)), np.zeros((0, n)), np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return int(self.S.shape[0])

    def add(self, S, A, S_next, trial: int, slice_index=None) -> "TransitionData":
        """These tuples of ``trial`` appended (``slice_index: (M,)``, default 0..M-1)."""
        si = np.arange(len(S)) if slice_index is None else np.asarray(slice_index, dtype=np.int64)
        return TransitionData(np.vstack([self.S, S]), np.vstack([self.A, A]), np.vstack([self.S_next, S_next]),
                              np.concatenate([self.trial, np.full(len(S), trial, dtype=np.int64)]),
                              np.concatenate([self.slice_index, si]))

    def subset(self, idx) -> "TransitionData":
        return TransitionData(self.S[idx], self.A[idx], self.S_next[idx], self.trial[idx], self.slice_index[idx])


def training_subset(data: TransitionData, max_points: int, rng: np.random.Generator) -> TransitionData:
    """At most ``max_points`` tuples of ``data``: all of it if it is that small, else every
    tuple of the latest trial and a random draw (without replacement) of the others, in
    their original order."""
    if len(data) <= max_points:
        return data
    latest = np.nonzero(data.trial == data.trial.max())[0]
    rest = np.setdiff1d(np.arange(len(data)), latest)
    k = max(0, max_points - latest.size)
    pick = rng.choice(rest, size=min(k, rest.size), replace=False)
    return data.subset(np.sort(np.concatenate([pick, latest[:max_points]])))


def trial_states(space: ActionSpace, q: np.ndarray, d: np.ndarray, stride: int, average: bool = False) -> np.ndarray:
    """States ``s_t = [C^T (theta_t - mean); d_t]`` at the slice boundaries: ``(R', n)``.

    q: (R, D) measured joint angles, d: (R, 6) sensed dynamics, one row per control step.
    With ``average`` the d_t of slice boundary t >= 1 is the mean of the slice's control
    rows (a low-pass filtered reading, less bang-bang than one instant of the pressures).
    """
    rows = np.arange(0, q.shape[0], stride)
    dd = d[rows]
    if average and stride > 1:
        dd = dd.copy()
        for i, r in enumerate(rows[1:], start=1):
            dd[i] = d[r - stride + 1:r + 1].mean(0)
    return np.concatenate([space.encode(q[rows]), dd], axis=1)


def trial_transitions(space, result, actions: np.ndarray, stride: int, average: bool = False):
    """``(S, A, S_next)`` of one trial: the transitions whose end lies at or before the first
    fallen row (the transition into a fall is kept: it shows what falling looks like).

    result: the trial's measurements (``q: (R, D)``, ``d: (R, 6)``, ``fall_step``: int or
    None); actions: ``(T, d)`` its slice actions."""
    states = trial_states(space, result.q, result.d, stride, average)
    T = actions.shape[0]
    last_row = result.q.shape[0] - 1 if result.fall_step is None else result.fall_step + 1
    n_tr = min(T, states.shape[0] - 1, last_row // stride)
    return states[:n_tr], actions[:n_tr], states[1:n_tr + 1]
