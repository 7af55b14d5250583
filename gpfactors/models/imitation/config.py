"""Settings of the imitation learning loop, grouped by concern.

``ImitationConfig`` holds the DBN's structure (``n_components``, ``stride``, ``noise``), the
inference method (``inference``) and one small frozen dataclass per concern::

    ImitationConfig(
        n_components=4, stride=3, inference="map", noise=ImitationNoise(),
        trials=TrialSettings(bootstrap=20, constrained=20, exploration_scale=1.0,
                             sensor_noise=1.0, workers=None),
        forward_model=ForwardModelSettings(max_points=300, reoptimize_every=5, gp_iterations=60,
                                           average_sensors=False, separate_dynamics_gps=False,
                                           phase_input=False, local_linear_width=None,
                                           local_linear_ridge=10.0),
        map=MAPSettings(variance_scale=0.01, max_iterations=50),
        nbp=NBPSettings(particles=100, iterations=1, action_message="forward", tempering=4.0,
                        state_draws=16, selection="sequence"),
        sequence=SequenceSelection(candidates=100, anchor=True, rounds=3, variance_weight=4.0,
                                   beam=None),
        loop=LoopSettings(mode="closed", replan_every=1, max_iterations=8, horizon=None,
                          plan_sigma=None, keep_balanced=True, bootstrap_mean=True,
                          replan_gate=None, bootstrap_probes=3.0),
    )

Every group checks its fields on construction (``ValueError`` naming the field), so a
configuration that exists is valid. Flat keywords (``ImitationConfig(nbp_iterations=2,
bootstrap_trials=5)``, the names of ``FLAT_NAMES``) are deprecated: they are accepted, and
read as attributes, with a ``DeprecationWarning``; ``from_flat`` builds from stored flat
settings without one.
"""

from __future__ import annotations

import inspect
import math
import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from gpfactors.models.imitation.dbn import ImitationNoise

__all__ = ["FLAT_NAMES", "LOOP_MODES", "ForwardModelSettings", "ImitationConfig", "LoopSettings", "MAPSettings",
           "NBPSettings", "SequenceSelection", "TrialSettings", "motion_preset"]

#: how a constrained trial is executed (``LoopSettings.mode``)
LOOP_MODES = ("closed", "open")


def _int(name: str, v, minimum: int) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
        kind = "positive" if minimum == 1 else "non-negative"
        raise ValueError(f"{name}: expected a {kind} integer, got {v!r}")


def _positive(name: str, v, allow_zero: bool = False) -> None:
    ok = isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) and np.isfinite(v)
    if not ok or not (v >= 0 if allow_zero else v > 0):
        raise ValueError(f"{name}: expected {'>= 0' if allow_zero else '> 0'}, got {v!r}")


def _choice(name: str, v, options: tuple) -> None:
    if v not in options:
        raise ValueError(f"{name}: expected one of {options}, got {v!r}")


@dataclass(frozen=True)
class TrialSettings:
    """The trials and their execution on the humanoid.

    bootstrap : trials drawn from the beliefs given the human motion only (run at once).
    constrained : trials inferred with the balance evidence (one per step).
    exploration_scale : std multiplier of the bootstrap draws (> 0).
    sensor_noise : scale of the humanoid's sensor noise (>= 0; 0: noise-free).
    workers : processes for the parallel bootstrap trials (None: all CPUs; 0 or 1: this
        process). The trial results do not depend on it.
    """

    bootstrap: int = 20
    constrained: int = 20
    exploration_scale: float = 1.0
    sensor_noise: float = 1.0
    workers: int | None = None

    def __post_init__(self):
        _int("bootstrap", self.bootstrap, 0)
        _int("constrained", self.constrained, 0)
        if self.bootstrap < 1 and self.constrained > 0:
            raise ValueError("bootstrap: the constrained trials need at least one bootstrap trial")
        _positive("exploration_scale", self.exploration_scale)
        _positive("sensor_noise", self.sensor_noise, allow_zero=True)
        if self.workers is not None:
            _int("workers", self.workers, 0)

    @property
    def total(self) -> int:
        """bootstrap + constrained."""
        return self.bootstrap + self.constrained


@dataclass(frozen=True)
class ForwardModelSettings:
    """The GP forward and backward models fitted to the trials' transitions.

    max_points : training subset size once the data exceed it (a random subset that
        always keeps the latest trial).
    reoptimize_every : fits between hyperparameter optimisations (the others keep the
        previous hyperparameters).
    gp_iterations : L-BFGS iterations per hyperparameter optimisation (0: none).
    average_sensors : d_t of the data as the mean over the slice's control steps instead
        of the reading at the slice boundary.
    separate_dynamics_gps : one forward GP per component of d_{t+1} (own lengthscales)
        instead of one GP with shared lengthscales for all six.
    phase_input : every GP gets the phase ``t / T`` of the tuple's slice t as one more
        input (its own ARD lengthscale): the trials run the same slices in order, and
        ``d_{t+1}`` depends on where in the motion the robot is (``ForwardModels.at``).
    local_linear_width : None (none), or the forward model's mean is a time-varying linear
        model: for each slice t a ridge regression of ``s_{t+1}`` on ``[s_t; a_t]`` over the
        tuples weighted by ``exp(-(t' - t)^2 / (2 width^2))`` (t' their slice), the forward
        GPs fitted to its residuals (``gpfactors.models.imitation.local_linear``); > 0, in
        slices.
    local_linear_ridge : the ridge penalty of those regressions on the standardised inputs (> 0).
    """

    max_points: int = 300
    reoptimize_every: int = 5
    gp_iterations: int = 60
    average_sensors: bool = False
    separate_dynamics_gps: bool = False
    phase_input: bool = False
    local_linear_width: float | None = None
    local_linear_ridge: float = 10.0

    def __post_init__(self):
        _int("max_points", self.max_points, 1)
        if not isinstance(self.phase_input, (bool, np.bool_)):
            raise ValueError(f"phase_input: expected True or False, got {self.phase_input!r}")
        if self.local_linear_width is not None:
            _positive("local_linear_width", self.local_linear_width)
        _positive("local_linear_ridge", self.local_linear_ridge)
        _int("reoptimize_every", self.reoptimize_every, 1)
        _int("gp_iterations", self.gp_iterations, 0)


@dataclass(frozen=True)
class MAPSettings:
    """MAP inference (``gpfactors.inference.optimize`` on the DBN, the joint posterior's mode).

    variance_scale : the forward model's predictive variance is multiplied by this (0.01:
        the dynamics factors become near-equality constraints, so the balance evidence
        moves the actions instead of a free ``d_{t+1}``; 1: plain MAP).
    max_iterations : Levenberg-Marquardt iterations.
    expected_balance : weight of the balance prior's cost in expectation over the forward
        model's predictive variance (``ExpectedBalanceFactor`` on every slice; 0 leaves it
        out, 1 is the expectation itself): keeps the plan where the forward model knows
        the outcome. MAP only (in the plan and in every closed-loop re-inference); off by
        default (BENCHMARKS.md, section imitation: with every constrained trial inferred,
        ``LoopSettings(keep_balanced=False)``, weight 1 balances the squat in 128 of 160
        constrained trials on 8 seeds against 114, the one-legged balance in 13 of 120
        against 27).
    """

    variance_scale: float = 0.01
    max_iterations: int = 50
    expected_balance: float = 0.0

    def __post_init__(self):
        _positive("variance_scale", self.variance_scale)
        if not (isinstance(self.expected_balance, (int, float)) and np.isfinite(self.expected_balance)
                and self.expected_balance >= 0):
            raise ValueError(f"expected_balance: expected a number >= 0, got {self.expected_balance!r}")
        _int("max_iterations", self.max_iterations, 1)


@dataclass(frozen=True)
class NBPSettings:
    """NBP inference (the paper's nonparametric BP, ``gpfactors.inference.nbp``).

    particles : particles per message.
    iterations : forward-backward iterations.
    action_message : how the dynamics factors' messages to a_t are drawn, "forward" (the
        forward GP's lambda-message, linearised per s_t draw:
        ``ImitationDynamicsFactor.sample_action_forward``) or "backward" (the action GP
        ``P(a_t | s_t, s_{t+1})``, the paper's backward GP; its messages are much broader
        than the human evidence and barely steer, see BENCHMARKS.md, section imitation).
    tempering : those messages to a_t raised to this power (the NBP analogue of
        ``MAPSettings.variance_scale``: the balance evidence weighed against the human
        kinematics).
    state_draws : draws of s_t per forward message to a_t.
    selection : which actions are executed. "marginal": each belief's mode
        ``argmax_a B(a_t)`` on its own (the paper's wording); "sequence": the most probable
        *sequence* over the beliefs' particle sets (``select_action_sequence``, settings
        in ``SequenceSelection``) -- a reading of "argmax B(a_t)" as the joint maximiser,
        since the per-slice modes of marginals need not form a coherent motion.
    """

    particles: int = 100
    iterations: int = 1
    action_message: str = "forward"
    tempering: float = 4.0
    state_draws: int = 16
    selection: str = "sequence"

    def __post_init__(self):
        _int("particles", self.particles, 1)
        _int("iterations", self.iterations, 1)
        _choice("action_message", self.action_message, ("forward", "backward"))
        _positive("tempering", self.tempering)
        _int("state_draws", self.state_draws, 1)
        _choice("selection", self.selection, ("marginal", "sequence"))


@dataclass(frozen=True)
class SequenceSelection:
    """The most probable action sequence over NBP's particle sets (``select_action_sequence``).

    candidates : particles of each B(a_t) among the candidates.
    anchor : the best executed plan so far joins the candidates (the plan MAP starts
        from); the selection then never scores below it under the model.
    rounds : max-product particle BP rounds (> 1: particles redrawn around the chosen path).
    variance_weight : weight of the forward GP's predictive variance in the balance score
        (1: the expected Eq. 3 log-likelihood under the GP's prediction). The default 4 is
        uncertainty-averse, a deviation from the plain expectation: the plan stays where
        the GP has data (see BENCHMARKS.md, section imitation).
    beam : survivors extended per slice (None: all).
    """

    candidates: int = 100
    anchor: bool = True
    rounds: int = 3
    variance_weight: float = 4.0
    beam: int | None = None

    def __post_init__(self):
        _int("candidates", self.candidates, 1)
        _int("rounds", self.rounds, 1)
        _positive("variance_weight", self.variance_weight, allow_zero=True)
        if self.beam is not None:
            _int("beam", self.beam, 1)


@dataclass(frozen=True)
class LoopSettings:
    """How a constrained trial's plan is executed: open loop (the paper's) or re-inferred
    from the measured state while it runs (receding horizon,
    ``gpfactors.control.closed_loop``).

    mode : "closed" (the default) or "open". "open": the plan inferred before the trial
        is executed as it is. "closed": every ``replan_every`` slices the measured state
        (joint angles, gyro, foot pressures) conditions the DBN's remaining slices and
        their actions are inferred again (MAP warm-started from the current plan; NBP
        with ``ImitationConfig.inference="nbp"``) before the next slice is executed.
    replan_every : slices executed between two re-inferences (>= 1).
    max_iterations : Levenberg-Marquardt iterations of one MAP re-inference (>= 1).
    horizon : slices planned by one re-inference (None: all remaining slices; else at
        most this many, the plan beyond them kept).
    plan_sigma : MAP re-inference: sd (latent units) of a Gaussian factor pulling each
        remaining action towards the current plan (None: none), so that a re-inference
        corrects the plan where the measured state asks for it instead of re-deciding it.
    keep_balanced : closed loop: once a trial has balanced for the whole motion, every
        later constrained trial executes again the actions of the full-balance trial with
        the smallest RMS joint error (no inference, no re-inference; the data join the
        data set, the GP fits leave them out: ``imitation_loop.fit_data``); inference
        plans the trials until one balances. A balanced action sequence balances again
        under other sensor-noise seeds, while inferring the next trial afresh moves it out
        of the narrow set of sequences that balance (BENCHMARKS.md, section imitation).
        False: every constrained trial is inferred. The open loop (the paper's) always
        infers.
    replan_gate : closed loop: None (re-infer at every ``replan_every``-th slice), or a
        tail probability ``p`` in (0, 1): re-infer at such a slice only where the measured
        state is unlikely under the forward model's one-step prediction from the previous
        slice's measured state and executed action -- its normalized innovation squared
        ``sum_i (s_i - mu_i)^2 / var_i`` exceeds the chi-square quantile ``1 - p`` with
        ``n`` degrees of freedom -- and otherwise keep executing the plan. With ``1e-3``
        a balanced final motion under pushes keeps the open loop's balance (re-inferring
        at every slice moves it out of balance); the loop's balanced trials do not rise
        (one-legged balance, seeds 0-23: 416 against 426 of 480; kick, seeds 0-10: 164
        against 193 of 220; BENCHMARKS.md, section imitation), so it is off by default.
    bootstrap_mean : closed loop: the first bootstrap trial executes the beliefs' mean,
        the mode of the distribution the other bootstrap trials are drawn from (the human
        motion as the action space and the smoothness prior represent it), instead of a
        draw. On the squat it balances for the whole motion on 23 of seeds 0-23 (the
        squat's bootstrap draws: 3 of 160 on 8 seeds); on the one-legged balance and the
        clips it falls (BENCHMARKS.md, section imitation). False: every bootstrap trial is a draw, as the
        open loop (the paper's) always draws them.
    bootstrap_probes : closed loop: an amplitude ``a`` > 0 (default 3): the ``2 d``
        bootstrap trials after the beliefs' mean (as many as there are) execute the mean
        offset by ``+a`` and ``-a`` marginal standard deviations along each action
        component in turn, the same offset at every slice (``dbn.kinematic_probes``), and
        the rest are draws; None: every one a draw. A draw deviates from the mean by a
        different amount at every slice and seldom far along one direction for the whole
        motion, which is what the one-legged balance needs to stay up: with the probes the
        loop balances it in at least 18 of 20 constrained trials on each of seeds 0-23,
        without them on 16-18 of the 24 (by machine); the squat stays at 20 on every seed
        and the kick clip's counts move both ways from seed to seed (BENCHMARKS.md, section
        imitation).
    """

    mode: str = "closed"
    replan_every: int = 1
    max_iterations: int = 8
    horizon: int | None = None
    plan_sigma: float | None = None
    keep_balanced: bool = True
    bootstrap_mean: bool = True
    replan_gate: float | None = None
    bootstrap_probes: float | None = 3.0

    def __post_init__(self):
        _choice("mode", self.mode, LOOP_MODES)
        _int("replan_every", self.replan_every, 1)
        _int("max_iterations", self.max_iterations, 1)
        if self.horizon is not None:
            _int("horizon", self.horizon, 1)
        if self.plan_sigma is not None:
            _positive("plan_sigma", self.plan_sigma)
        if not isinstance(self.keep_balanced, (bool, np.bool_)):
            raise ValueError(f"keep_balanced: expected True or False, got {self.keep_balanced!r}")
        if not isinstance(self.bootstrap_mean, (bool, np.bool_)):
            raise ValueError(f"bootstrap_mean: expected True or False, got {self.bootstrap_mean!r}")
        if self.replan_gate is not None and (isinstance(self.replan_gate, bool) or not isinstance(
                self.replan_gate, (int, float)) or not 0.0 < self.replan_gate < 1.0):
            raise ValueError(f"replan_gate: expected None or a probability in (0, 1), got {self.replan_gate!r}")
        if self.bootstrap_probes is not None:
            _positive("bootstrap_probes", self.bootstrap_probes)


#: deprecated flat keyword -> (group, field) of ``ImitationConfig``
FLAT_NAMES = {
    "bootstrap_trials": ("trials", "bootstrap"),
    "constrained_trials": ("trials", "constrained"),
    "exploration_scale": ("trials", "exploration_scale"),
    "sensor_noise": ("trials", "sensor_noise"),
    "workers": ("trials", "workers"),
    "max_points": ("forward_model", "max_points"),
    "reoptimize_every": ("forward_model", "reoptimize_every"),
    "gp_iterations": ("forward_model", "gp_iterations"),
    "average_sensors": ("forward_model", "average_sensors"),
    "separate_dynamics_gps": ("forward_model", "separate_dynamics_gps"),
    "planning_variance_scale": ("map", "variance_scale"),
    "particles": ("nbp", "particles"),
    "nbp_iterations": ("nbp", "iterations"),
    "nbp_action_message": ("nbp", "action_message"),
    "nbp_tempering": ("nbp", "tempering"),
    "nbp_state_draws": ("nbp", "state_draws"),
    "nbp_selection": ("nbp", "selection"),
    "nbp_sequence_candidates": ("sequence", "candidates"),
    "nbp_sequence_anchor": ("sequence", "anchor"),
    "nbp_sequence_rounds": ("sequence", "rounds"),
    "nbp_sequence_variance_weight": ("sequence", "variance_weight"),
    "nbp_sequence_beam": ("sequence", "beam"),
}

_GROUPS = {"trials": TrialSettings, "forward_model": ForwardModelSettings, "map": MAPSettings,
           "nbp": NBPSettings, "sequence": SequenceSelection, "loop": LoopSettings}


@dataclass(frozen=True, kw_only=True)
class ImitationConfig:
    """Settings of the imitation loop (defaults: the paper's 4-D action space, 20 bootstrap
    and 20 constrained trials).

    n_components : d of the latent action space.
    stride : control steps per DBN slice.
    inference : "map" (the default: ``MAPSettings``) or "nbp" (the paper's NBP,
        ``NBPSettings``; the executed actions chosen by ``NBPSettings.selection``). MAP
        balances more trials over the squat and one-leg seeds and is much faster per
        inference (see BENCHMARKS.md, section imitation), so it is the default.
    noise : ``ImitationNoise``, the DBN's parametric variances (the balance evidence's
        sigmas among them; ``motion_preset`` gives a motion's).
    trials, forward_model, map, nbp, sequence, loop : the groups ``TrialSettings``,
        ``ForwardModelSettings``, ``MAPSettings``, ``NBPSettings``, ``SequenceSelection``,
        ``LoopSettings`` (closed loop by default).

    Keyword arguments only.
    """

    n_components: int = 4
    stride: int = 3
    inference: str = "map"
    noise: ImitationNoise = field(default_factory=ImitationNoise)
    trials: TrialSettings = field(default_factory=TrialSettings)
    forward_model: ForwardModelSettings = field(default_factory=ForwardModelSettings)
    map: MAPSettings = field(default_factory=MAPSettings)
    nbp: NBPSettings = field(default_factory=NBPSettings)
    sequence: SequenceSelection = field(default_factory=SequenceSelection)
    loop: LoopSettings = field(default_factory=LoopSettings)

    def __post_init__(self):
        _int("n_components", self.n_components, 1)
        _int("stride", self.stride, 1)
        _choice("inference", self.inference, ("map", "nbp"))
        if not isinstance(self.noise, ImitationNoise):
            raise ValueError(f"noise: expected an ImitationNoise, got {type(self.noise).__name__}")
        for name, cls in _GROUPS.items():
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"{name}: expected a {cls.__name__}, got {type(getattr(self, name)).__name__}")

    def validate(self) -> "ImitationConfig":
        """The configuration itself: it is checked on construction."""
        return self

    @classmethod
    def from_flat(cls, **settings) -> "ImitationConfig":
        """The configuration from flat keywords: ``n_components``, ``stride``, ``inference``,
        ``noise``, the group names, and the names of ``FLAT_NAMES`` (``nbp_iterations=2``)."""
        return cls(**_nest(settings))

    def __getattr__(self, name):
        # only reached for names that are no field: the flat names, read through their group
        if name in FLAT_NAMES:
            group, attr = FLAT_NAMES[name]
            warnings.warn(f"ImitationConfig.{name} is deprecated; use .{group}.{attr}", DeprecationWarning,
                          stacklevel=2)
            return getattr(object.__getattribute__(self, group), attr)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")


def _nest(settings: dict) -> dict:
    """Keywords of ``ImitationConfig`` with the flat names folded into their groups (a
    group passed as well is the base the flat names replace fields of)."""
    out = {k: v for k, v in settings.items() if k not in FLAT_NAMES}
    per_group: dict[str, dict] = {}
    for name, value in settings.items():
        if name in FLAT_NAMES:
            group, attr = FLAT_NAMES[name]
            per_group.setdefault(group, {})[attr] = value
    for group, values in per_group.items():
        base = out.get(group)
        out[group] = _GROUPS[group](**values) if base is None else replace(base, **values)
    return out


_dataclass_init = ImitationConfig.__init__


def _init(self, **kwargs):
    flat = [k for k in kwargs if k in FLAT_NAMES]
    if flat:
        moved = ", ".join(f"{k} -> {'.'.join(FLAT_NAMES[k])}" for k in flat)
        warnings.warn(f"ImitationConfig: flat keywords are deprecated, pass them in their groups ({moved})",
                      DeprecationWarning, stacklevel=2)
        kwargs = _nest(kwargs)
    _dataclass_init(self, **kwargs)


_init.__doc__ = _dataclass_init.__doc__
_init.__qualname__ = "ImitationConfig.__init__"
_init.__signature__ = inspect.signature(_dataclass_init)
ImitationConfig.__init__ = _init


def motion_preset(motion: str) -> ImitationNoise:
    """The DBN variances for a motion: the one-legged balance stands on one foot by design,
    so its left-right foot feature p_2 (about +1 while the leg is up) is left out of the
    balance evidence (a central Gaussian on it would ask the robot to put the foot down)."""
    if motion == "one-leg":
        return ImitationNoise(balance=(0.5, 0.5, 0.25, math.inf, 0.25, 0.25))
    return ImitationNoise()
