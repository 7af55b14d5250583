"""Levenberg-Marquardt MAP driven from Python on GTSAM's linearization and solvers.

GTSAM's C++ optimizers hand every Python factor callback (``gtsam.CustomFactor``) a
*copy* of the whole ``Values`` (pybind11 copies a C++-owned argument), so one iteration
costs O(N^2) for a graph of N Python factors. Driving the same steps from Python passes
Python-owned ``Values`` to ``graph.linearize`` / ``graph.error``, which reach the
callbacks without a copy: the cost per iteration stays linear in the graph size.

gpfactors factors that share one residual function (equal stacking signature, see
``gpfactors.factors.base``) are further evaluated *together*, one vectorised call per
stack instead of one Python callback per factor; every other factor goes through
``graph.linearize`` / ``graph.error`` as usual.

The algorithm follows ``gtsam.LevenbergMarquardtOptimizer`` with its default
parameters: damping ``lambda * I`` added as one prior ``JacobianFactor`` per variable,
a fixed ``lambda_factor``, the model-fidelity test, and GTSAM's stopping rules. Its
settings are one ``OptimizeOptions`` object, as gtsam's are one
``LevenbergMarquardtParams``; ``optimize`` returns the ``gtsam.Values``,
``optimize_with_info`` the ``Values`` and an ``OptimizeInfo`` with the diagnostics.

A graph without any Python factor (no ``gtsam.CustomFactor``, so no gpfactors factor:
only gtsam's C++ factors, as in a g2o pose graph) gains nothing from the Python-driven
loop, whose per-iteration bookkeeping then only adds time: ``optimize`` hands such a
graph to ``gtsam.LevenbergMarquardtOptimizer`` itself, with the same parameters
(``OptimizeOptions.engine``, ``OptimizeInfo.engine``).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import gtsam
import numpy as np

from gpfactors.inference.graph_evaluator import GraphEvaluator, check_graph_inputs

#: the loops ``optimize`` can run (``OptimizeOptions.engine``)
ENGINES = ("auto", "python", "gtsam")

#: gtsam.LevenbergMarquardtParams' minModelFidelity (fixed: no Python setter)
_GTSAM_MIN_MODEL_FIDELITY = 1e-3


class OptimizeInfo(NamedTuple):
    """Diagnostics of one :func:`optimize` run.

    ``errors[0]`` is the initial error and ``errors[i]`` the error after outer
    iteration ``i``; ``lambdas[i]`` the damping at the start of iteration ``i + 1``
    (``lambdas[0]`` is ``lambda_initial``); ``inner_solves`` the number of damped
    linear solves in total; ``iteration_seconds`` the wall time of each iteration.
    """

    iterations: int
    errors: tuple[float, ...]
    lambdas: tuple[float, ...]
    inner_solves: int
    iteration_seconds: tuple[float, ...]
    converged: bool
    reason: str
    #: which loop ran: "python" (driven from Python) or "gtsam" (gtsam's own optimizer)
    engine: str = "python"


class _Damping:
    """The prior factors ``sqrt(lambda) I delta_j = 0``, one per variable, cached per lambda."""

    def __init__(self, dims: dict[int, int]):
        self.dims = dims
        self._eye = {d: np.eye(d) for d in set(dims.values())}
        self._zero = {d: np.zeros(d) for d in set(dims.values())}
        self._cache: dict[float, gtsam.GaussianFactorGraph] = {}

    def graph(self, lam: float) -> gtsam.GaussianFactorGraph:
        damping = self._cache.get(lam)
        if damping is None:
            damping = gtsam.GaussianFactorGraph()
            models = {d: gtsam.noiseModel.Isotropic.Sigma(d, 1.0 / np.sqrt(lam)) for d in self._eye}
            for key, d in self.dims.items():
                damping.push_back(gtsam.JacobianFactor(key, self._eye[d], self._zero[d], models[d]))
            if len(self._cache) > 32:
                self._cache.clear()
            self._cache[lam] = damping
        return damping


@dataclass(frozen=True)
class OptimizeOptions:
    """Settings of :func:`optimize`; the defaults equal ``gtsam.LevenbergMarquardtParams()``'s.

    Attributes
    ----------
    max_iterations : int >= 0
        Outer iterations at most.
    relative_error_tol, absolute_error_tol, error_tol : float >= 0
        Stop when the error decrease is below ``relative_error_tol * error`` or
        ``absolute_error_tol``, or the error is at most ``error_tol``.
    lambda_initial, lambda_factor, lambda_upper_bound, lambda_lower_bound : float
        Damping schedule: lambda starts at ``lambda_initial`` (> 0); after an accepted
        step it is divided by ``lambda_factor`` (> 1, not below ``lambda_lower_bound``),
        otherwise multiplied by it; the search gives up at ``lambda_upper_bound``
        (>= ``lambda_initial``).
    min_model_fidelity : float
        A step is accepted when (actual / predicted) cost decrease exceeds it.
    stack_factors : bool
        Evaluate gpfactors factors of equal stacking signature together (one vectorised
        call per stack, see :class:`GraphEvaluator`); False: one gtsam callback per factor.
    engine : "auto", "python" or "gtsam"
        "auto": a graph without Python factors (no ``gtsam.CustomFactor``) goes to
        ``gtsam.LevenbergMarquardtOptimizer`` with these settings (unless
        ``min_model_fidelity`` differs from gtsam's fixed 1e-3, which gtsam's Python
        parameters cannot set), every other graph to the Python-driven loop; "python":
        always the Python-driven loop; "gtsam": always gtsam's optimizer (Python
        factors then pay gtsam's copy of the whole ``Values`` per callback).
    """

    max_iterations: int = 100
    relative_error_tol: float = 1e-5
    absolute_error_tol: float = 1e-5
    error_tol: float = 0.0
    lambda_initial: float = 1e-5
    lambda_factor: float = 10.0
    lambda_upper_bound: float = 1e5
    lambda_lower_bound: float = 0.0
    min_model_fidelity: float = 1e-3
    stack_factors: bool = True
    engine: str = "auto"

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        it = self.max_iterations
        if isinstance(it, (bool, np.bool_)) or not isinstance(it, (int, np.integer)) or it < 0:
            raise ValueError(f"max_iterations must be an integer >= 0, got {it!r}")
        put("max_iterations", int(it))
        for name in ("relative_error_tol", "absolute_error_tol", "error_tol", "lambda_initial", "lambda_factor",
                     "lambda_upper_bound", "lambda_lower_bound", "min_model_fidelity"):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if math.isnan(value):
                raise ValueError(f"{name} must not be NaN")
            put(name, float(value))
        for name in ("relative_error_tol", "absolute_error_tol", "error_tol", "lambda_lower_bound"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.lambda_initial <= 0 or self.lambda_factor <= 1 or self.lambda_upper_bound < self.lambda_initial:
            raise ValueError(
                "need lambda_initial > 0, lambda_factor > 1 and lambda_upper_bound >= lambda_initial, got "
                f"{self.lambda_initial}, {self.lambda_factor}, {self.lambda_upper_bound}"
            )
        put("stack_factors", bool(self.stack_factors))
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {self.engine!r}")
        if self.engine == "gtsam" and self.min_model_fidelity != _GTSAM_MIN_MODEL_FIDELITY:
            raise ValueError("engine='gtsam' needs min_model_fidelity=1e-3 (gtsam's Python parameters cannot set "
                             f"it), got {self.min_model_fidelity}")

    def replace(self, **changes) -> OptimizeOptions:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)


_SETTINGS = tuple(f.name for f in dataclasses.fields(OptimizeOptions))
_UNSET = object()


def _resolve(options, settings, caller) -> OptimizeOptions:
    if options is None:
        options = OptimizeOptions()
    elif not isinstance(options, OptimizeOptions):
        raise ValueError(f"options must be an OptimizeOptions, got {type(options).__name__}")
    unknown = [k for k in settings if k not in _SETTINGS]
    if unknown:
        raise TypeError(f"{caller}() got an unexpected keyword argument {unknown[0]!r}")
    if settings:
        names = ", ".join(f"{k}=" for k in settings)
        warnings.warn(f"{caller}({names}...) is deprecated: pass OptimizeOptions({names}...) instead",
                      DeprecationWarning, stacklevel=3)
        options = dataclasses.replace(options, **settings)
    return options


def optimize(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, options: OptimizeOptions | None = None, *,
             ordering: gtsam.Ordering | None = None, return_info=_UNSET, **settings) -> gtsam.Values:
    """MAP estimate of ``graph`` by Levenberg-Marquardt, starting from ``initial``.

    Works for any gtsam factors (built-ins, gpfactors factors, users'
    ``gtsam.CustomFactor``) and any value types; the result can be passed to
    ``gtsam.Marginals(graph, result)``. The fill-reducing ``ordering`` is computed
    once by COLAMD unless given. Each iteration costs one linearization, one sparse
    multifrontal solve (Cholesky) and one error evaluation per damped trial, all
    linear in the graph size for chain-like graphs.

    Parameters
    ----------
    graph : gtsam.NonlinearFactorGraph
    initial : gtsam.Values
        Must hold every key of ``graph`` (extra keys are passed through unchanged).
    options : OptimizeOptions, optional
        The settings (default ``OptimizeOptions()``, gtsam's defaults). The settings'
        own keywords (``max_iterations=``, ...) still work here but are deprecated.
    ordering : gtsam.Ordering, optional
        Elimination ordering (default COLAMD of ``graph``).

    Returns
    -------
    gtsam.Values; :func:`optimize_with_info` also returns the diagnostics.
    (``return_info=True`` is deprecated: it returns ``(Values, OptimizeInfo)``.)
    """
    options = _resolve(options, settings, "optimize")
    values, info = _levenberg_marquardt(graph, initial, options, ordering)
    if return_info is not _UNSET:
        warnings.warn("optimize(..., return_info=...) is deprecated: use optimize_with_info(...) for "
                      "(Values, OptimizeInfo)", DeprecationWarning, stacklevel=2)
        if return_info:
            return values, info
    return values


def optimize_with_info(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values,
                       options: OptimizeOptions | None = None, *,
                       ordering: gtsam.Ordering | None = None) -> tuple[gtsam.Values, OptimizeInfo]:
    """:func:`optimize` with its diagnostics: ``(gtsam.Values, OptimizeInfo)``."""
    options = _resolve(options, {}, "optimize_with_info")
    return _levenberg_marquardt(graph, initial, options, ordering)


def has_python_factors(graph: gtsam.NonlinearFactorGraph) -> bool:
    """True when some factor of ``graph`` is a ``gtsam.CustomFactor`` (a Python callback)."""
    return any(isinstance(graph.at(i), gtsam.CustomFactor) for i in range(graph.size()))


def _engine(graph, options: OptimizeOptions) -> str:
    if options.engine != "auto":
        return options.engine
    if options.min_model_fidelity != _GTSAM_MIN_MODEL_FIDELITY or has_python_factors(graph):
        return "python"
    return "gtsam"


def _levenberg_marquardt(graph, initial, options: OptimizeOptions, ordering) -> tuple[gtsam.Values, OptimizeInfo]:
    dims, graph_keys = check_graph_inputs(graph, initial)
    if graph.size() and dims and _engine(graph, options) == "gtsam":
        return _gtsam_levenberg_marquardt(graph, initial, options, ordering, dims, graph_keys)
    max_iterations = options.max_iterations
    relative_error_tol, absolute_error_tol = options.relative_error_tol, options.absolute_error_tol
    error_tol, lambda_factor = options.error_tol, options.lambda_factor
    lambda_upper_bound, lambda_lower_bound = options.lambda_upper_bound, options.lambda_lower_bound
    min_model_fidelity = options.min_model_fidelity
    values = gtsam.Values(initial)
    evaluator = GraphEvaluator(graph, stack=options.stack_factors)
    error = evaluator.error(values)
    errors, lambdas, seconds = [error], [options.lambda_initial], []
    solves, iterations, converged, reason = 0, 0, False, "max_iterations"

    def finish():
        return values, OptimizeInfo(iterations, tuple(errors), tuple(lambdas), solves, tuple(seconds), converged,
                                    reason)

    if not np.isfinite(error):
        raise ValueError(f"graph error at initial is not finite ({error})")
    if graph.size() == 0 or not dims:
        converged, reason = True, "empty graph"
        return finish()
    if error <= error_tol:
        converged, reason = True, "error_tol"
        return finish()
    if ordering is None:
        ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    keys_in_graph = set(graph_keys)
    if len(keys_in_graph) < len(dims):  # damping on every variable keeps the extras fixed
        ordering = gtsam.Ordering(ordering)
        for key in dims:
            if key not in keys_in_graph:
                ordering.push_back(key)
    damping = _Damping(dims)
    lam = options.lambda_initial

    while iterations < max_iterations:
        start = time.perf_counter()
        linear = evaluator.linearize(values)
        iterations += 1
        new_values, new_error, accepted, stop = None, error, False, False
        while True:
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(linear)
            damped.push_back(damping.graph(lam))
            solves += 1
            try:
                delta = damped.optimize(ordering)
                solved = True
            except RuntimeError:  # indeterminant system: damp more
                solved = False
            fidelity = 0.0
            if solved:
                old_linear = linear.error(gtsam.VectorValues.Zero(delta))
                linear_change = old_linear - linear.error(delta)
                if linear_change >= 0:
                    trial = values.retract(delta)
                    trial_error = evaluator.error(trial)
                    change = error - trial_error
                    if linear_change > np.finfo(float).eps * old_linear:
                        fidelity = change / linear_change
                        accepted = fidelity > min_model_fidelity
                    else:
                        accepted = True
                    if abs(change) < relative_error_tol * error:
                        stop = True
                    if accepted:
                        new_values, new_error = trial, trial_error
            if accepted:
                lam = max(lam / lambda_factor, lambda_lower_bound)
                break
            if stop:
                break
            lam *= lambda_factor
            if lam >= lambda_upper_bound:
                stop = True
                break
        seconds.append(time.perf_counter() - start)
        lambdas.append(lam)
        if accepted:
            values = new_values
        previous, error = error, new_error
        errors.append(error)
        if not accepted and lam >= lambda_upper_bound:
            reason = "lambda_upper_bound"
            break
        decrease = previous - error
        if error <= error_tol:
            converged, reason = True, "error_tol"
            break
        if decrease <= absolute_error_tol or decrease <= relative_error_tol * previous:
            converged, reason = True, "converged"
            break
        if not np.isfinite(error):
            reason = "non-finite error"
            break
    return finish()


def _gtsam_levenberg_marquardt(graph, initial, options: OptimizeOptions, ordering, dims: dict[int, int],
                               graph_keys: list[int]) -> tuple[gtsam.Values, OptimizeInfo]:
    """``gtsam.LevenbergMarquardtOptimizer`` with ``options``; the same diagnostics."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(options.max_iterations)
    params.setRelativeErrorTol(options.relative_error_tol)
    params.setAbsoluteErrorTol(options.absolute_error_tol)
    params.setErrorTol(options.error_tol)
    params.setlambdaInitial(options.lambda_initial)
    params.setlambdaFactor(options.lambda_factor)
    params.setlambdaUpperBound(options.lambda_upper_bound)
    params.setlambdaLowerBound(options.lambda_lower_bound)
    if ordering is not None:
        params.setOrdering(ordering)
    lambdas, stamps = [options.lambda_initial], []
    holder = {}

    def hook(iteration, before, after):
        stamps.append(time.perf_counter())
        holder["errors"].append(float(after))
        lambdas.append(float(holder["optimizer"].lambda_()))

    params.iterationHook = hook
    # keys of initial that no factor uses are passed through (gtsam would carry them unchanged)
    used = set(graph_keys) if len(graph_keys) < len(dims) else None
    extras = [] if used is None else [k for k in dims if k not in used]
    start_values = initial
    if extras:
        start_values = gtsam.Values(initial)
        for k in extras:
            start_values.erase(k)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, start_values, params)  # computes the initial error
    error = float(optimizer.error())
    if not np.isfinite(error):
        raise ValueError(f"graph error at initial is not finite ({error})")
    errors = holder["errors"] = [error]
    holder["optimizer"] = optimizer
    start = time.perf_counter()
    values = optimizer.optimize()
    if extras:
        rest = gtsam.Values(initial)
        for k in used:
            rest.erase(k)
        values.insert(rest)
    iterations = int(optimizer.iterations())
    if iterations == 0 and error <= options.error_tol:
        return values, OptimizeInfo(0, (error,), tuple(lambdas), 0, (), True, "error_tol", "gtsam")
    seconds = tuple(np.diff([start, *stamps]).tolist())
    reason, converged = "max_iterations", False
    if len(errors) > 1:
        previous, last = errors[-2], errors[-1]
        decrease = previous - last
        if last <= options.error_tol:
            reason, converged = "error_tol", True
        elif decrease == 0.0 and lambdas[-1] >= options.lambda_upper_bound:
            reason = "lambda_upper_bound"
        elif decrease <= options.absolute_error_tol or decrease <= options.relative_error_tol * previous:
            reason, converged = "converged", True
        elif not np.isfinite(last):
            reason = "non-finite error"
    return values, OptimizeInfo(iterations, tuple(errors), tuple(lambdas), -1, seconds, converged, reason, "gtsam")
