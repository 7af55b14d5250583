"""The settings of nonparametric belief propagation, validated once: ``NBPOptions``."""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from gpfactors.inference.belief_propagation.messages import MESSAGE_MODES
from gpfactors.inference.kernel_density import BANDWIDTH_RULES
from gpfactors.inference.products import DEFAULT_PRODUCT_METHOD, PRODUCT_METHODS

SCHEDULES = ("auto", "forward-backward", "synchronous", "residual", "bayes_tree")
#: how ``schedule="bayes_tree"`` treats a clique with a factor that is not linear-Gaussian
CLIQUE_MODES = ("auto", "laplace")


def _integer(name: str, value, minimum: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _real(name: str, value) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class NBPOptions:
    """The algorithm settings of ``nbp``, checked when built (ValueError naming the field).

    ``dataclasses.replace(options, n_particles=1000)`` (or :meth:`replace`) gives a
    variant, validated again.

    Attributes
    ----------
    n_particles : int >= 2
        Particles n per message and components per message mixture.
    iterations : int >= 1
        Iteration limit (a tree converges in one forward-backward iteration).
    schedule : one of ``SCHEDULES`` (see ``gpfactors.inference.belief_propagation``).
    damping : float in [0, 1)
        Message damping (loopy schedules): ``(1 - damping) new + damping old``,
        re-estimated as a kernel density estimate of n draws.
    tol : float >= 0
        Convergence threshold on the per-iteration belief change (Hellinger distance
        between moment-matched Gaussians, in [0, 1]).
    product_method : one of ``gpfactors.inference.products.PRODUCT_METHODS``.
    message_mode : ``"auto"`` (linear factors: the exact linearization message; other
        factors that are conditional densities of the target: ``sample``; the rest:
        linearization proposal with importance weights), ``"sample"`` (every factor
        samples the targets it is a conditional density of) or ``"laplace"`` (always
        the linearization proposal).
    bandwidth : kernel bandwidth of sampled messages: a rule of
        ``gpfactors.inference.kernel_density`` (``"silverman"``, ``"scott"``, ``"loo"``)
        or a positive relative bandwidth h.
    prior_scale : float > 0
        Std of the weak reference prior ``N(initial[k], prior_scale^2 I)``, used for
        directions no factor constrains (scaled by ``null_precision``) and as the
        *fallback* draw of a key whose message to a factor carries nothing yet (no
        evidence, and some other factor of the key has not sent its first message: the
        first forward sweep of a loopy DBN), so that factor still sends a message;
        counted in ``NBPDiagnostics.fallbacks``. A key with no evidence and no other
        factor at all stays uninformative (its factors' messages are empty).
    null_precision : float >= 0
        Scale of that weak ridge relative to the target's reference precision.
    max_newton : int >= 0
        Gauss-Newton iterations per linearization.
    belief_particles : int >= 2 or None
        Components of each final belief (None: ``4 * n_particles``; beliefs are drawn
        once per iteration, so a finer belief is cheap and lowers the Monte-Carlo
        error of its moments and mode). :attr:`belief_components` resolves it.
    max_step : float > 0 or None
        Bound on each nonlinear Gauss-Newton step of a message proposal, in standard
        deviations of the target's current spread (its message to the factor, else its
        belief, else the reference prior); None: unbounded.
    integrate_kernels : ``"linear"``, True or False
        For linearization messages, a key the factor is affine in enters at the centres
        of its message's kernels with the factor integrated over each kernel
        analytically (``KernelIntegratedView``) instead of at point draws.
        ``"linear"``: only for linear factors, where it is exact per component and
        removes the kernels' share of the weight noise; True: also nonlinear ones (a
        GP factor's output: less weight noise, but each component's Laplace shape
        changes, so the beliefs move from the point-draw answer; see BENCHMARKS.md,
        section nbp_chain); False: never.
    clique_mode : ``"auto"`` or ``"laplace"`` (``schedule="bayes_tree"``): ``"auto"``
        keeps a clique Gaussian (exact) where all its factors are linear-Gaussian and
        samples it with particles otherwise; ``"laplace"`` linearizes every factor at
        the MAP estimate (gtsam's Levenberg-Marquardt from ``initial``) and keeps every
        clique Gaussian (``gtsam.Marginals``' approximation; no evidence).
    clique_dim_limit : int >= 1
        ``schedule="auto"`` runs ``"bayes_tree"`` on a graph with loops when its
        particle cliques have at most this many dimensions (Gaussian cliques: any).
    belief_correction : int >= 0
        Source draws M per sampled range-factor message in the importance correction
        of the beliefs (loopy and forward-backward schedules; 0: off). A belief is
        drawn from the product of its messages as usual, then each draw is weighted by
        ``prod_g m_g(x) / m^_g(x)`` over its incoming messages from gtsam range factors
        that ``sample`` it on a ring: ``m_g`` the ring density averaged over M fresh
        draws of the other key (``FactorView.ring_log_message``), ``m^_g`` the kernel
        density estimate the message holds. The widening and lumpiness of the ring
        messages' kernels leave the belief, which keeps the product's kernel scaled by
        leave-one-out likelihood; the messages themselves are unchanged (with
        ``damping``, ``m_g`` is the undamped ring of the current draws). Module
        ``belief_propagation.ring_correction``; BENCHMARKS.md, section nbp_loopy (two
        beacons).
    """

    n_particles: int = 500
    iterations: int = 10
    schedule: str = "auto"
    damping: float = 0.0
    tol: float = 0.05
    product_method: str = DEFAULT_PRODUCT_METHOD
    message_mode: str = "auto"
    bandwidth: str | float = "silverman"
    prior_scale: float = 1.0
    null_precision: float = 1e-2
    max_newton: int = 3
    belief_particles: int | None = None
    max_step: float | None = 3.0
    integrate_kernels: bool | str = "linear"
    clique_mode: str = "auto"
    clique_dim_limit: int = 4
    belief_correction: int = 0

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        put("n_particles", _integer("n_particles", self.n_particles, 2))
        put("iterations", _integer("iterations", self.iterations, 1))
        if self.belief_particles is not None:
            put("belief_particles", _integer("belief_particles", self.belief_particles, 2))
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        damping = _real("damping", self.damping)
        if not (0.0 <= damping < 1.0):
            raise ValueError(f"damping must be in [0, 1), got {self.damping}")
        put("damping", damping)
        tol = _real("tol", self.tol)
        if not tol >= 0.0:
            raise ValueError(f"tol must be >= 0, got {self.tol}")
        put("tol", tol)
        if self.product_method not in PRODUCT_METHODS:
            raise ValueError(f"product_method must be one of {PRODUCT_METHODS}, got {self.product_method!r}")
        if self.message_mode not in MESSAGE_MODES:
            raise ValueError(f"message_mode must be one of {MESSAGE_MODES}, got {self.message_mode!r}")
        if isinstance(self.bandwidth, str):
            if self.bandwidth not in BANDWIDTH_RULES:
                raise ValueError(f"bandwidth must be one of {BANDWIDTH_RULES} or a positive number, "
                                 f"got {self.bandwidth!r}")
        else:
            h = _real("bandwidth", self.bandwidth)
            if not (math.isfinite(h) and h > 0):
                raise ValueError(f"bandwidth must be one of {BANDWIDTH_RULES} or a positive number, got {h}")
            put("bandwidth", h)
        prior_scale = _real("prior_scale", self.prior_scale)
        if not (math.isfinite(prior_scale) and prior_scale > 0):
            raise ValueError(f"prior_scale must be positive, got {self.prior_scale}")
        put("prior_scale", prior_scale)
        null_precision = _real("null_precision", self.null_precision)
        if not (math.isfinite(null_precision) and null_precision >= 0):
            raise ValueError(f"null_precision must be finite and >= 0, got {self.null_precision}")
        put("null_precision", null_precision)
        put("max_newton", _integer("max_newton", self.max_newton, 0))
        if self.max_step is not None:
            max_step = _real("max_step", self.max_step)
            if not (math.isfinite(max_step) and max_step > 0):
                raise ValueError(f"max_step must be positive or None, got {self.max_step}")
            put("max_step", max_step)
        if isinstance(self.integrate_kernels, str):
            if self.integrate_kernels != "linear":
                raise ValueError(f"integrate_kernels must be True, False or 'linear', got {self.integrate_kernels!r}")
        elif isinstance(self.integrate_kernels, (bool, np.bool_)):
            put("integrate_kernels", bool(self.integrate_kernels))
        else:
            raise ValueError(f"integrate_kernels must be True, False or 'linear', got {self.integrate_kernels!r}")

        if self.clique_mode not in CLIQUE_MODES:
            raise ValueError(f"clique_mode must be one of {CLIQUE_MODES}, got {self.clique_mode!r}")
        put("clique_dim_limit", _integer("clique_dim_limit", self.clique_dim_limit, 1))
        put("belief_correction", _integer("belief_correction", self.belief_correction, 0))

    @property
    def belief_components(self) -> int:
        """Components of each final belief: ``belief_particles``, else ``4 * n_particles``."""
        return 4 * self.n_particles if self.belief_particles is None else self.belief_particles

    def replace(self, **changes) -> NBPOptions:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)


#: the settings ``nbp`` and the deprecated ``nbp_init`` still take as keywords
SETTING_KEYWORDS = tuple(f.name for f in dataclasses.fields(NBPOptions)
                         if f.name not in ("n_particles", "iterations", "schedule"))


def resolve_options(options: NBPOptions | None, explicit: Mapping, settings: Mapping, caller: str) -> NBPOptions:
    """``options`` (default ``NBPOptions()``) with the ``explicit`` keywords that are not None
    and the deprecated per-setting keywords ``settings`` applied.

    ``settings`` naming no field of ``NBPOptions`` is a TypeError, as for any unexpected
    keyword; any other setting warns (DeprecationWarning, pointing to the caller's caller).
    """
    if options is None:
        options = NBPOptions()
    elif not isinstance(options, NBPOptions):
        raise ValueError(f"options must be an NBPOptions, got {type(options).__name__}")
    unknown = [k for k in settings if k not in SETTING_KEYWORDS]
    if unknown:
        raise TypeError(f"{caller}() got an unexpected keyword argument {unknown[0]!r}")
    if settings:
        names = ", ".join(f"{k}=" for k in settings)
        warnings.warn(f"{caller}({names}...) is deprecated: pass options=NBPOptions({names}...) instead",
                      DeprecationWarning, stacklevel=3)
    changes = {k: v for k, v in explicit.items() if v is not None}
    changes.update(settings)
    return dataclasses.replace(options, **changes) if changes else options
