"""Levenberg-Marquardt MAP driven from Python on GTSAM's linearization and solvers.

GTSAM's C++ optimizers hand every Python factor callback (``gtsam.CustomFactor``) a
*copy* of the whole ``Values`` (pybind11 copies a C++-owned argument), so one iteration
costs O(N^2) for a graph of N Python factors. Driving the same steps from Python passes
Python-owned ``Values`` to ``graph.linearize`` / ``graph.error``, which reach the
callbacks without a copy: the cost per iteration stays linear in the graph size.

The algorithm follows ``gtsam.LevenbergMarquardtOptimizer`` with its default
parameters: damping ``lambda * I`` added as one prior ``JacobianFactor`` per variable,
a fixed ``lambda_factor``, the model-fidelity test, and GTSAM's stopping rules.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import gtsam
import numpy as np

from gpfactors.factors.base import key_name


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


def _check_inputs(graph, initial) -> dict[int, int]:
    if not isinstance(graph, gtsam.NonlinearFactorGraph):
        raise ValueError(f"graph must be a gtsam.NonlinearFactorGraph, got {type(graph).__name__}")
    if not isinstance(initial, gtsam.Values):
        raise ValueError(f"initial must be a gtsam.Values, got {type(initial).__name__}")
    missing = [k for k in graph.keyVector() if not initial.exists(k)]
    if missing:
        names = ", ".join(key_name(k) for k in missing[:10])
        more = f" (and {len(missing) - 10} more)" if len(missing) > 10 else ""
        raise ValueError(f"initial has no value for key(s) {names}{more} used by graph")
    return dict(initial.dims())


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


def optimize(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    *,
    max_iterations: int = 100,
    relative_error_tol: float = 1e-5,
    absolute_error_tol: float = 1e-5,
    error_tol: float = 0.0,
    lambda_initial: float = 1e-5,
    lambda_factor: float = 10.0,
    lambda_upper_bound: float = 1e5,
    lambda_lower_bound: float = 0.0,
    min_model_fidelity: float = 1e-3,
    ordering: gtsam.Ordering | None = None,
    return_info: bool = False,
):
    """MAP estimate of ``graph`` by Levenberg-Marquardt, starting from ``initial``.

    Works for any gtsam factors (built-ins, gpfactors factors, users'
    ``gtsam.CustomFactor``) and any value types; the result can be passed to
    ``gtsam.Marginals(graph, result)``. Defaults equal those of
    ``gtsam.LevenbergMarquardtParams()``; the fill-reducing ``ordering`` is computed
    once by COLAMD unless given. Each iteration costs one ``graph.linearize``, one
    sparse multifrontal solve (Cholesky) and one ``graph.error`` per damped trial,
    all linear in the graph size for chain-like graphs.

    Parameters
    ----------
    graph : gtsam.NonlinearFactorGraph
    initial : gtsam.Values
        Must hold every key of ``graph`` (extra keys are passed through unchanged).
    max_iterations, relative_error_tol, absolute_error_tol, error_tol :
        Stop after ``max_iterations`` outer iterations, or when the error decrease is
        below ``relative_error_tol * error`` or ``absolute_error_tol``, or the error
        is at most ``error_tol``.
    lambda_initial, lambda_factor, lambda_upper_bound, lambda_lower_bound, min_model_fidelity :
        Damping schedule: a step is accepted when (actual / predicted) cost decrease
        exceeds ``min_model_fidelity``; lambda is then divided by ``lambda_factor``
        (not below ``lambda_lower_bound``), otherwise multiplied by it; the search
        gives up at ``lambda_upper_bound``.
    ordering : gtsam.Ordering, optional
        Elimination ordering (default COLAMD of ``graph``).
    return_info : bool
        Also return an :class:`OptimizeInfo` with the diagnostics.

    Returns
    -------
    gtsam.Values, or ``(gtsam.Values, OptimizeInfo)`` when ``return_info``.
    """
    dims = _check_inputs(graph, initial)
    if int(max_iterations) < 0:
        raise ValueError(f"max_iterations must be >= 0, got {max_iterations}")
    if lambda_initial <= 0 or lambda_factor <= 1 or lambda_upper_bound < lambda_initial:
        raise ValueError(
            "need lambda_initial > 0, lambda_factor > 1 and lambda_upper_bound >= lambda_initial, got "
            f"{lambda_initial}, {lambda_factor}, {lambda_upper_bound}"
        )
    values = gtsam.Values(initial)
    error = float(graph.error(values))
    errors, lambdas, seconds = [error], [float(lambda_initial)], []
    solves, iterations, converged, reason = 0, 0, False, "max_iterations"

    def finish():
        info = OptimizeInfo(iterations, tuple(errors), tuple(lambdas), solves, tuple(seconds), converged, reason)
        return (values, info) if return_info else values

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
    keys_in_graph = set(graph.keyVector())
    if len(keys_in_graph) < len(dims):  # damping on every variable keeps the extras fixed
        ordering = gtsam.Ordering(ordering)
        for key in dims:
            if key not in keys_in_graph:
                ordering.push_back(key)
    damping = _Damping(dims)
    lam = float(lambda_initial)

    while iterations < max_iterations:
        start = time.perf_counter()
        linear = graph.linearize(values)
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
                    trial_error = float(graph.error(trial))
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
