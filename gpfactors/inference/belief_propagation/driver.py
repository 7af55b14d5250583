"""The NBP driver: ``nbp(graph, initial, ...)`` and ``nbp_run(problem, rng)``.

Also the deprecated forms: per-setting keywords of ``nbp``,
``nbp_init(graph, initial, n_particles, **settings)`` returning a mutable run that
``nbp_step(run, rng)`` advances in place, and ``state_beliefs(run)``.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence

from gpfactors.factors.base import as_generator
from gpfactors.inference.belief_propagation.options import NBPOptions, resolve_options
from gpfactors.inference.belief_propagation.problem import NBPProblem
from gpfactors.inference.belief_propagation.results import Beliefs, NBPDiagnostics
from gpfactors.inference.belief_propagation.step import NBPState, StepInfo, nbp_init, nbp_step
from gpfactors.inference.manifold import ManifoldBelief


def nbp_beliefs(problem: NBPProblem, state: NBPState) -> Beliefs:
    """The ``Beliefs`` of ``state`` with its ``NBPDiagnostics`` (a Pose key's belief as a
    ``ManifoldBelief`` over its chart)."""
    diag = NBPDiagnostics(state.iteration, tuple(state.changes), state.converged, problem.schedule, problem.tree,
                          state.message_count, tuple(state.seconds), dict(state.ess), state.fallbacks)
    beliefs = {k: ManifoldBelief(*problem.charts[k], b) if k in problem.charts else b
               for k, b in state.beliefs.items()}
    return Beliefs(beliefs, diag, problem.evidence)


def nbp_run(problem: NBPProblem, rng) -> Beliefs:
    """The driver loop: ``nbp_step`` from ``nbp_init(problem)`` until ``options.iterations``
    or convergence. ``rng``: a ``numpy.random.Generator`` or an int seed, the only source
    of randomness."""
    if not isinstance(problem, NBPProblem):
        raise ValueError(f"problem must be an NBPProblem, got {type(problem).__name__}")
    rng = as_generator(rng)
    state = nbp_init(problem)
    for _ in range(problem.options.iterations):
        state, _info = nbp_step(problem, state, rng)
        if state.converged:
            break
    return nbp_beliefs(problem, state)


def nbp(graph, initial, n_particles: int | None = None, iterations: int | None = None, seed=0,
        schedule: str | None = None, *, evidence: Mapping[int, Sequence[float]] | None = None,
        ordering: Sequence[int] | None = None, options: NBPOptions | None = None, **settings) -> Beliefs:
    """Nonparametric belief propagation: marginal beliefs of every unobserved key.

    Parameters
    ----------
    graph : gtsam.NonlinearFactorGraph
        Any factors over vector, ``Point2``/``Point3`` and ``Pose2``/``Pose3`` keys
        (gtsam's own factors and ``CustomFactor`` s through ``error`` / ``linearize``,
        vectorized when found linear; ``BatchedFactor`` s through their batched fast
        path, vector keys only).
    initial : gtsam.Values
        A value for every unobserved key: its type and dimension and a starting point
        (used for linearization starts where nothing else is known). A Pose key is
        inferred in the chart ``xi -> retract(initial[k], xi)``; another type than
        those is a ValueError naming the key and its type.
    n_particles, iterations, schedule : optional
        Override these fields of ``options`` (see ``NBPOptions``).
    seed : int or numpy Generator
        The only source of randomness: a fixed seed gives identical beliefs.
    evidence : mapping key -> (dim,) array, optional
        Observed keys, clamped in every factor (they get no belief).
    ordering : sequence of keys, optional
        Order of the variables for the sweeps and the tree root (its last key); default:
        time-major (gtsam symbols by index, then letter: ``a0, s0, a1, s1, ...``). For
        ``schedule="bayes_tree"``: the elimination ordering (default COLAMD).
    options : NBPOptions, optional
        Every algorithm setting (default ``NBPOptions()``). The settings' own keywords
        (``damping=``, ``message_mode=``, ...) still work here but are deprecated.

    Returns
    -------
    Beliefs mapping each unobserved key to a ``GaussianMixture`` (``mean``,
    ``covariance``, ``sample``, ``logpdf``, ``mode``), with ``.diagnostics``; a Pose
    key to a ``gpfactors.inference.manifold.ManifoldBelief`` (``mean()`` the gtsam
    type, ``sample(n, rng)`` a list of them, ``covariance()`` in the tangent space at
    the mean, as ``gtsam.Marginals.marginalCovariance`` reports it).

    ``nbp`` is ``nbp_run(NBPProblem(graph, initial, options, evidence=..., ordering=...),
    seed)``; build the problem yourself to drive ``nbp_init`` / ``nbp_step``.
    """
    options = resolve_options(options, dict(n_particles=n_particles, iterations=iterations, schedule=schedule),
                              settings, "nbp")
    rng = as_generator(seed)
    if options.schedule in ("auto", "bayes_tree"):
        from gpfactors.inference.belief_propagation.bayes_tree import BayesTreeProblem, choose_schedule
        from gpfactors.inference.belief_propagation.bayes_tree_gaussian import ImproperPosteriorError

        if options.schedule == "bayes_tree":
            return BayesTreeProblem(graph, initial, options, evidence=evidence, ordering=ordering).run(rng)
        chosen, tree_problem = choose_schedule(graph, initial, options, evidence=evidence, ordering=ordering)
        if chosen == "bayes_tree":
            try:
                return tree_problem.run(rng)
            except ImproperPosteriorError:  # a free direction: the loopy schedule's weak reference prior
                rng = as_generator(seed)
    return nbp_run(NBPProblem(graph, initial, options, evidence=evidence, ordering=ordering), rng)


# ---- deprecated ------------------------------------------------------------------------------
class _LegacyRun:
    """A problem and its current state in one mutable object, for the deprecated
    ``nbp_init(graph, ...)`` / ``nbp_step(run, rng)`` / ``state_beliefs(run)``.

    Attribute reads go to the state, then to the problem (``run.beliefs``, ``run.edges``,
    ``run.tree``, ...); ``iterations`` is the state's ``iteration``.
    """

    def __init__(self, problem: NBPProblem, state: NBPState):
        self.problem = problem
        self.state = state

    def __getattr__(self, name):
        if name in ("problem", "state"):
            raise AttributeError(name)
        if name == "iterations":
            return self.state.iteration
        if name in NBPState._fields:
            return getattr(self.state, name)
        return getattr(self.problem, name)


def legacy_init(graph, initial, n_particles: int | None = None, *, evidence=None, ordering=None,
                schedule: str | None = None, **settings) -> _LegacyRun:
    warnings.warn("nbp_init(graph, initial, ...) is deprecated: build problem = NBPProblem(graph, initial, "
                  "NBPOptions(...)), then state = nbp_init(problem) and nbp_step(problem, state, rng)",
                  DeprecationWarning, stacklevel=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        options = resolve_options(None, dict(n_particles=n_particles, schedule=schedule), settings, "nbp_init")
    problem = NBPProblem(graph, initial, options, evidence=evidence, ordering=ordering)
    return _LegacyRun(problem, nbp_init(problem))


def legacy_step(run, rng) -> tuple[_LegacyRun, StepInfo]:
    if not isinstance(run, _LegacyRun):
        raise ValueError(f"problem must be an NBPProblem, got {type(run).__name__}")
    warnings.warn("nbp_step(state, rng) is deprecated: use nbp_step(problem, state, rng), which returns a new state",
                  DeprecationWarning, stacklevel=3)
    run.state, info = nbp_step(run.problem, run.state, rng)
    return run, info


def state_beliefs(run) -> Beliefs:
    """Deprecated: ``nbp_beliefs(problem, state)``."""
    warnings.warn("state_beliefs(state) is deprecated: use nbp_beliefs(problem, state)", DeprecationWarning,
                  stacklevel=2)
    if not isinstance(run, _LegacyRun):
        raise ValueError(f"state_beliefs takes the run of the deprecated nbp_init(graph, ...), got {type(run).__name__}")
    return nbp_beliefs(run.problem, run.state)
