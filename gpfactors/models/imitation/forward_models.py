r"""The GP models of the imitation DBN (imitation paper Sec. IV-V), fitted to trial data.

Forward ``P(s_{t+1} | s_t, a_t)``: the k part as a change of ``k_t``, the d part absolute
(one GP for all six components of ``d_{t+1}``, or one per component). Backward
``P(s_t | s_{t+1}, a_t)`` (k part as a change of ``k_{t+1}``) and action
``P(a_t | s_t, s_{t+1})`` (as a change of ``k_{t+1}``): "rather than invert the Gaussian
process we simply learn backward Gaussian processes" (Sec. V).

With ``phase_slices`` (``ForwardModelSettings.phase_input``) every GP has one input more,
the phase ``tau_t = t / T`` of the tuple's slice t (of T): every trial runs the same
slices in order, and the dynamics depend on where in the motion the robot is.
With ``local_linear`` (``ForwardModelSettings.local_linear_width``) the forward model's
mean is a time-varying linear model of the slices near t (``local_linear``), the forward
GPs fitted to its residuals. ``ForwardModels.at(t)`` gives the predictors of slice t (phase
fixed, local mean added), of the same inputs as without either.

Each GP has an RBF (ARD, lengthscales started at twice the inputs' spread) plus linear
kernel. A refit keeps the previous hyperparameters unless it re-optimises them; a fit
whose optimisation fails outright keeps the ones it started from and is reported. Where a
fitted GP's kernel matrix is not positive definite (near-duplicate inputs with a noise
variance fitted close to 0, as trials that execute the same actions again give), its noise
variance is raised tenfold until it is, at most to 1 (``_predictor``), and that is reported too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gpfactors.errors import NumericalError
from gpfactors.models.gp.kernels import LinearKernel, RBFKernel, SumKernel, softplus_inverse
from gpfactors.models.gp.regression import GPRegression
from gpfactors.models.imitation.dbn import DYNAMICS_DIM
from gpfactors.models.imitation.local_linear import TimeVaryingLinear
from gpfactors.models.imitation.predictors import ConcatPredictor, FixedInputPredictor
from gpfactors.models.imitation.records import TransitionData

__all__ = ["ForwardModels", "fit_gp", "k_slice_errors"]


def _kernel(q: int, X: np.ndarray) -> SumKernel:
    ell = np.maximum(2.0 * X.std(0), 0.05)
    return SumKernel(RBFKernel(q, lengthscale=ell, variance=1.0, train_variance=True),
                     LinearKernel(q, variances=0.01, bias_variance=0.01))


#: the largest noise variance ``_predictor`` raises a GP's to (the outputs are scaled to unit variance)
MAX_RAISED_NOISE = 1.0


def _predictor(gp: GPRegression, failures: list | None = None):
    """``gp.predictor()``; where its kernel matrix is not positive definite, the GP's noise
    variance raised tenfold (at most to ``MAX_RAISED_NOISE``) until it is, reported in
    ``failures`` as ``"name: noise variance raised from a to b (message)"``. NumericalError
    where even that does not help."""
    try:
        return gp.predictor()
    except NumericalError as err:
        first, message = float(gp.noise_var.detach()), str(err)
        if first >= MAX_RAISED_NOISE:
            raise
    noise = first
    while True:
        noise = min(10.0 * max(noise, 1e-12), MAX_RAISED_NOISE)
        with torch.no_grad():
            gp.raw_noise.copy_(torch.as_tensor(softplus_inverse(np.float64(noise)), dtype=gp.raw_noise.dtype))
        try:
            pred = gp.predictor()
        except NumericalError:
            if noise >= MAX_RAISED_NOISE:
                raise
            continue
        if failures is not None:
            failures.append(f"{gp.name}: noise variance raised from {first:.3g} to {noise:.3g} ({message})")
        return pred


def fit_gp(X, Y, previous: GPRegression | None, optimise: bool, iterations: int, name: str,
           failures: list | None = None) -> GPRegression:
    """A GP on ``X: (N, q)``, ``Y: (N, D)``: with ``previous``' hyperparameters (else the
    initial kernel, noise variance 0.05), optimised for ``iterations`` L-BFGS steps when
    ``optimise``. A fit that raises ``NumericalError`` keeps the starting hyperparameters
    and appends ``"name: message"`` to ``failures``."""
    def build():
        if previous is None:
            return GPRegression(X, Y, _kernel(X.shape[1], X), noise_var=0.05, name=name)
        state = previous.to_state()
        state["X"], state["Y"] = X, Y
        return GPRegression.from_state(state)

    gp = build()
    if optimise and iterations > 0:
        try:
            gp.fit(max_iter=iterations, num_threads=1)
        except NumericalError as err:
            # GPRegression.fit keeps its best state on a NumericalError it can recover
            # from; one that escapes leaves the hyperparameters it started from, as a
            # refit without re-optimisation does
            if failures is not None:
                failures.append(f"{name}: {err}")
            gp = build()
    return gp


@dataclass
class ForwardModels:
    """The fitted GPs (by name: "forward_k", "forward_d" or "forward_d0".."forward_d5",
    "backward_k", "backward_d", "action") and their predictors.

    forward : ``P(s_{t+1} | s_t, a_t)``, input ``[s_t; a_t]: (n + d,)``, output ``(n,)``.
    backward_state : ``P(s_t | s_{t+1}, a_t)``, input ``[s_{t+1}; a_t]``, output ``(n,)``.
    backward_action : ``P(a_t | s_t, s_{t+1})``, input ``[s_t; s_{t+1}]``, output ``(d,)``.
    phase_slices : None, or T of the phase input: then each predictor's input ends with
        ``tau_t = t / T`` (one more input), and ``at(t)`` gives those of slice t.
    local_linear : None, or the ``TimeVaryingLinear`` mean of the forward model: then
        ``forward`` is the GP of what it leaves (no identity skip), and ``at(t)`` /
        ``predict`` add slice t's mean.
    """

    gps: dict[str, GPRegression]
    forward: ConcatPredictor
    backward_state: ConcatPredictor
    backward_action: ConcatPredictor
    phase_slices: int | None = None
    local_linear: TimeVaryingLinear | None = None

    @classmethod
    def fit(cls, data: TransitionData, d: int, previous: "ForwardModels | None", optimise: bool,
            iterations: int, separate_dynamics: bool = False, failures: list | None = None,
            n_slices: int | None = None, phase: bool = False,
            local_linear: tuple[float, float] | None = None) -> "ForwardModels":
        """Fit every GP to ``data`` (d: latent action dimension). A GP that ``previous`` has
        starts from its hyperparameters and is re-optimised only with ``optimise``; a new
        one is always optimised. ``failures`` collects the fits that failed (``fit_gp``).
        ``n_slices``: the motion's T, needed by ``phase`` (the phase input
        ``data.slice_index / T``) and ``local_linear = (width, ridge)`` (the forward model's
        ``TimeVaryingLinear`` mean, the forward GPs fitted to its residuals)."""
        if (phase or local_linear is not None) and (
                isinstance(n_slices, bool) or not isinstance(n_slices, (int, np.integer)) or n_slices < 1):
            raise ValueError(f"n_slices: expected a positive integer with phase or local_linear, got {n_slices!r}")
        if local_linear is not None and len(local_linear) != 2:
            raise ValueError(f"local_linear: expected (width, ridge), got {local_linear!r}")
        phase_slices = int(n_slices) if phase else None
        if previous is not None and (previous.phase_slices != phase_slices
                                     or (previous.local_linear is None) != (local_linear is None)):
            previous = None         # other inputs or targets: the previous hyperparameters do not fit
        n = d + DYNAMICS_DIM
        extra = [] if phase_slices is None else [(data.slice_index / phase_slices)[:, None]]
        Zf = np.hstack([data.S, data.A, *extra])
        Zb = np.hstack([data.S_next, data.A, *extra])
        Za = np.hstack([data.S, data.S_next, *extra])
        tv = None
        forward_target = data.S_next.copy()
        forward_target[:, :d] -= data.S[:, :d]
        if local_linear is not None:
            width, ridge = local_linear
            Z = np.hstack([data.S, data.A])
            tv = TimeVaryingLinear.fit(Z, data.S_next, data.slice_index, int(n_slices), width, ridge, skip=d)
            forward_target = data.S_next - tv.mean(Z, data.slice_index)
        targets = {
            "forward_k": (Zf, forward_target[:, :d]),
            "backward_k": (Zb, data.S[:, :d] - data.S_next[:, :d]),
            "backward_d": (Zb, data.S[:, d:]),
            "action": (Za, data.A - data.S_next[:, :d]),
        }
        # the forward d_{t+1}: one GP for all 6 components, or one per component (own lengthscales)
        d_names = [f"forward_d{i}" for i in range(DYNAMICS_DIM)] if separate_dynamics else ["forward_d"]
        for i, name in enumerate(d_names):
            cols = slice(d + i, d + i + 1) if separate_dynamics else slice(d, n)
            targets[name] = (Zf, forward_target[:, cols])
        prev = previous.gps if previous is not None else {}
        gps = {name: fit_gp(X, Y, prev.get(name), optimise or name not in prev, iterations, name, failures)
               for name, (X, Y) in targets.items()}
        P = {name: _predictor(gp, failures) for name, gp in gps.items()}
        skip_k = list(range(d)) + [-1] * DYNAMICS_DIM
        forward = ConcatPredictor([P["forward_k"], *[P[name] for name in d_names]],
                                  skip=skip_k if tv is None else None)
        backward_state = ConcatPredictor([P["backward_k"], P["backward_d"]], skip=skip_k)
        backward_action = ConcatPredictor([P["action"]], skip=[n + i for i in range(d)])
        return cls(gps, forward, backward_state, backward_action, phase_slices, tv)

    def phase(self, t) -> np.ndarray:
        """The phase input ``(1,)`` of slice ``t`` (``t / phase_slices``); needs the phase input."""
        if self.phase_slices is None:
            raise ValueError("phase_slices: these models have no phase input")
        return np.array([float(t) / self.phase_slices])

    def at(self, t: int):
        """``(forward, backward_state, backward_action)`` of slice ``t``, of inputs
        ``[s_t; a_t]``, ``[s_{t+1}; a_t]``, ``[s_t; s_{t+1}]``: the phase input fixed to slice
        t's, the forward GP plus slice t's local linear mean (the predictors themselves
        without either)."""
        fwd, bs, ba = self.forward, self.backward_state, self.backward_action
        if self.phase_slices is not None:
            c = self.phase(t)
            fwd, bs, ba = FixedInputPredictor(fwd, c), FixedInputPredictor(bs, c), FixedInputPredictor(ba, c)
        if self.local_linear is not None:
            fwd = self.local_linear.predictor(t, fwd)
        return fwd, bs, ba

    def predict(self, states: np.ndarray, actions: np.ndarray, slices) -> tuple[np.ndarray, np.ndarray]:
        """Forward mean and variance ``(S, n)`` at ``states: (S, n)``, ``actions: (S, d)`` of
        slices ``slices`` (an int or ``(S,)``; unused without the phase input and the local
        linear mean)."""
        Z = np.hstack([np.asarray(states, dtype=np.float64), np.asarray(actions, dtype=np.float64)])
        Zin = Z
        if self.phase_slices is not None:
            tau = np.broadcast_to(np.asarray(slices, dtype=np.float64), (Z.shape[0],)) / self.phase_slices
            Zin = np.hstack([Z, tau[:, None]])
        mean, var = self.forward.mean_var(Zin)
        if self.local_linear is not None:
            mean = mean + self.local_linear.mean(Z, slices)
        return mean, var

    def rollout(self, s0: np.ndarray, actions: np.ndarray, start: int = 0) -> np.ndarray:
        """Mean rollout ``(T+1, n)`` of the forward model from ``s0: (n,)`` under ``actions: (T, d)``,
        the first action that of slice ``start``."""
        out = [np.asarray(s0, dtype=np.float64)]
        for i, a in enumerate(actions):
            m, _ = self.predict(out[-1][None], np.asarray(a)[None], start + i)
            out.append(m[0])
        return np.stack(out)


def k_slice_errors(models: ForwardModels, data: TransitionData, trials, ks=(1, 5, 10)) -> dict[str, float | None]:
    """RMS error of the forward model's k-slice mean prediction on the trials ``trials``.

    For every held-out trial (its tuples of ``data``, in order: states ``s_0..s_n`` and the
    executed actions ``a_0..a_{n-1}``) and every start slice j with ``j + k <= n``: the mean
    rollout of k slices from the measured ``s_j`` under ``a_j..a_{j+k-1}`` against the
    measured ``s_{j+k}``. The RMS is over all state components (latent kinematics and
    ``d_t``, in the state's units) and all such (trial, j). Returns ``{str(k): rms}``
    (None where no trial is k slices long).
    """
    seqs = []
    for tr in trials:
        idx = np.nonzero(data.trial == tr)[0]
        if idx.size:
            seqs.append((data.S[idx], data.A[idx], data.S_next[idx], data.slice_index[idx]))
    out: dict[str, float | None] = {}
    for k in ks:
        k = int(k)
        if k < 1:
            raise ValueError(f"ks: expected positive slice counts, got {k}")
        starts, acts, ends, first = [], [], [], []
        for S, A, S1, J in seqs:
            n = S.shape[0]
            for j in range(n - k + 1):
                starts.append(S[j])
                acts.append(A[j:j + k])
                ends.append(S1[j + k - 1])
                first.append(J[j])
        if not starts:
            out[str(k)] = None
            continue
        s = np.stack(starts)
        A = np.stack(acts)
        first = np.asarray(first)
        for i in range(k):
            s, _ = models.predict(s, A[:, i], first + i)
        err = s - np.stack(ends)
        if not np.all(np.isfinite(err)):
            raise NumericalError(f"k_slice_errors: the {k}-slice prediction is not finite")
        out[str(k)] = float(np.sqrt(np.mean(err ** 2)))
    return out
