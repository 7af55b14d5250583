"""One NBP iteration: the immutable ``NBPState`` and ``nbp_step(problem, state, rng)``.

The state holds only what changes between iterations (messages, beliefs, counters and
the draws kept until their inputs change); the structure and the settings stay in the
``NBPProblem``. ``nbp_step`` copies what it changes and returns a new state, so a state
can be kept, compared or stepped again from the same point.

Per iteration, the schedule's messages are recomputed (``_Sweep.compute_message``):

- a variable's message to a factor is the product of its other incoming messages
  (``products.product``) times its evidence (``evidence.apply_evidence``), drawn once
  per set of input messages and kept until one of them changes;
- a factor's message to a variable is ``messages.factor_message`` (or the exact
  ``messages.linear_message`` for a linear factor with one other free key) given draws
  of its other keys from their messages;

and then every variable's belief is drawn from all its messages times its evidence.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping
from typing import NamedTuple

import numpy as np

from gpfactors.factors.base import as_generator, key_name
from gpfactors.inference.belief_propagation.evidence import apply_evidence, evidence_belief
from gpfactors.inference.belief_propagation.messages import factor_message, linear_message
from gpfactors.inference.belief_propagation.problem import EVIDENCE_OVERSAMPLE, NBPProblem
from gpfactors.inference.belief_propagation.results import gaussian_hellinger
from gpfactors.inference.belief_propagation.ring_correction import ring_corrected
from gpfactors.inference.mixture import GaussianMixture
from gpfactors.inference.products import product

Edge = tuple[int, int]  # (factor index, key): one factor-to-variable message


class ReadOnlyMap(Mapping):
    """A read-only view of a dict (picklable, unlike ``types.MappingProxyType``)."""

    def __init__(self, data: dict):
        self._data = data

    def __getitem__(self, key):
        return self._data[key]

    def __iter__(self) -> Iterator:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __repr__(self) -> str:
        return f"ReadOnlyMap({self._data!r})"


class NBPState(NamedTuple):
    """The changing data of an NBP run; ``nbp_step`` returns a new one (mappings are read-only).

    messages : (factor index, key) -> GaussianMixture, or None before the factor's first
        message (or when it carries nothing: an uninformative leaf).
    beliefs : key -> GaussianMixture of ``belief_components`` components (empty before
        the first iteration).
    iteration : iterations run.
    converged : True when the last belief change fell below ``tol`` (on a tree: after the
        one exact forward-backward iteration).
    changes : per iteration, the largest Hellinger distance between a variable's
        moment-matched belief before and after it (inf for the first).
    seconds : per iteration, wall-clock time.
    message_count : factor-to-variable messages computed in total.
    ess : (factor index, key) -> effective sample size of the message's latest value.
    fallbacks : how many times a message drew a key from its fallback density.
    versions : (factor index, key) -> how many times the message was set (0: never).
    residuals : (factor index, key) -> priority of the ``"residual"`` schedule.
    outgoing : (key, factor index) -> (versions of its inputs, the variable's message to
        the factor), kept until one of its input messages changes.
    evidence_only : key -> the density of the key's evidence alone (drawn once), or None.
    """

    messages: Mapping[Edge, GaussianMixture | None]
    beliefs: Mapping[int, GaussianMixture]
    iteration: int
    converged: bool
    changes: tuple[float, ...]
    seconds: tuple[float, ...]
    message_count: int
    ess: Mapping[Edge, float]
    fallbacks: int
    versions: Mapping[Edge, int]
    residuals: Mapping[Edge, float]
    outgoing: Mapping[tuple[int, int], tuple[tuple[int, ...], GaussianMixture | None]]
    evidence_only: Mapping[int, GaussianMixture | None]


class StepInfo(NamedTuple):
    """One NBP iteration: belief ``change`` (Hellinger), messages computed, seconds."""

    change: float
    messages: int
    seconds: float


def nbp_init(problem: NBPProblem, *args, **kwargs) -> NBPState:
    """The state before the first iteration: no message sent, no belief.

    (``nbp_init(graph, initial, n_particles, **settings)``, building the problem too, is
    deprecated: build an ``NBPProblem``.)
    """
    if not isinstance(problem, NBPProblem):
        from gpfactors.inference.belief_propagation.driver import legacy_init

        return legacy_init(problem, *args, **kwargs)
    if args or kwargs:
        raise TypeError("nbp_init(problem) takes the NBPProblem only")
    edges = problem.edges
    return NBPState(
        messages=ReadOnlyMap({e: None for e in edges}), beliefs=ReadOnlyMap({}), iteration=0,
        converged=False, changes=(), seconds=(), message_count=0, ess=ReadOnlyMap({}), fallbacks=0,
        versions=ReadOnlyMap({e: 0 for e in edges}), residuals=ReadOnlyMap({e: np.inf for e in edges}),
        outgoing=ReadOnlyMap({}), evidence_only=ReadOnlyMap({}))


def nbp_step(problem: NBPProblem, state: NBPState | None = None, rng=None) -> tuple[NBPState, StepInfo]:
    """One iteration of ``problem.schedule`` and the refreshed beliefs: ``(new state, StepInfo)``.

    ``rng``: a ``numpy.random.Generator`` (or an int seed); the same generator state gives
    the same new state. ``state`` is not changed. (``nbp_step(state, rng)`` on the
    mutable state of the deprecated ``nbp_init(graph, ...)`` still works.)
    """
    if not isinstance(problem, NBPProblem):
        from gpfactors.inference.belief_propagation.driver import legacy_step

        return legacy_step(problem, state)
    if not isinstance(state, NBPState):
        raise ValueError(f"state must be an NBPState (from nbp_init(problem)), got {type(state).__name__}")
    rng = as_generator(rng)
    t0 = time.perf_counter()
    sweep = _Sweep(problem, state)
    if problem.schedule == "forward-backward":
        for f, v in problem.sweep_messages():
            sweep.update(f, v, rng)
    elif problem.schedule == "synchronous":
        new = [(f, v, sweep.compute_message(f, v, rng)) for f, v in problem.edges]
        for f, v, m in new:
            sweep.set_message(f, v, m)
    else:  # residual
        residuals = sweep.residuals
        ranked = sorted(problem.edges, key=lambda e: -residuals[e])
        for f, v in ranked[:max(1, (len(ranked) + 1) // 2)]:
            change = sweep.update(f, v, rng)
            residuals[(f, v)] = 0.0
            for g in problem.neighbours[v]:
                if g == f:
                    continue
                for w in problem.views[g].free:
                    if w != v:
                        residuals[(g, w)] = max(residuals[(g, w)], change)
    change = sweep.refresh_beliefs(rng)
    dt = time.perf_counter() - t0
    if problem.schedule == "forward-backward" and problem.tree:
        converged = True
    else:
        converged = bool(change < problem.options.tol)
    new_state = sweep.state(iteration=state.iteration + 1, converged=converged,
                            changes=state.changes + (change,), seconds=state.seconds + (dt,))
    return new_state, StepInfo(change, new_state.message_count - state.message_count, dt)


class _Sweep:
    """The working copy of a state during one ``nbp_step`` (discarded afterwards)."""

    def __init__(self, problem: NBPProblem, state: NBPState):
        self.problem = problem
        self.options = problem.options
        self.n = problem.options.n_particles
        self.messages = dict(state.messages)
        self.versions = dict(state.versions)
        self.residuals = dict(state.residuals)
        self.ess = dict(state.ess)
        self.beliefs = dict(state.beliefs)
        self.outgoing_cache = dict(state.outgoing)
        self.evidence_cache = dict(state.evidence_only)
        self.fallbacks = state.fallbacks
        self.message_count = state.message_count

    def state(self, **fields) -> NBPState:
        return NBPState(
            messages=ReadOnlyMap(self.messages), beliefs=ReadOnlyMap(self.beliefs),
            message_count=self.message_count, ess=ReadOnlyMap(self.ess), fallbacks=self.fallbacks,
            versions=ReadOnlyMap(self.versions), residuals=ReadOnlyMap(self.residuals),
            outgoing=ReadOnlyMap(self.outgoing_cache), evidence_only=ReadOnlyMap(self.evidence_cache),
            **fields)

    # ---- variable side ----------------------------------------------------------------
    def evidence_density(self, v: int, rng) -> GaussianMixture | None:
        """The density of v's unary factors alone (drawn once).

        Linear evidence: one exact Gaussian. Nonlinear evidence: importance sampling
        with ``EVIDENCE_OVERSAMPLE * n`` kernels, kept as a weighted mixture with one
        shared kernel, so it enters products like any message.
        """
        if v not in self.evidence_cache:
            p = self.problem
            views = p.unary[v]
            if not views:
                self.evidence_cache[v] = None
            else:
                n_prop = self.n * (EVIDENCE_OVERSAMPLE if p.nonlinear_evidence(v) else 1)
                mix = evidence_belief(views, v, p.point[v], n_prop, rng, ref_prec=p.prior_prec[v],
                                      null_precision=self.options.null_precision,
                                      max_iter=max(8, self.options.max_newton))
                if mix.n_components > 1:
                    keep = mix.weights > 1e-9 * mix.weights.max()
                    mix = mix.subset(np.flatnonzero(keep)).shared_kernel()
                self.evidence_cache[v] = mix
        return self.evidence_cache[v]

    def product_at(self, v: int, exclude: int | None, rng, n: int | None = None) -> GaussianMixture | None:
        """Product of v's incoming messages (except from ``exclude``) times its evidence,
        ``n`` components (default ``n_particles``).

        Linear evidence updates each component of the product exactly (Kalman);
        nonlinear evidence enters the product as one more mixture (``evidence_density``).
        """
        p = self.problem
        n = self.n if n is None else n
        msgs = [self.messages[(g, v)] for g in p.neighbours[v] if g != exclude and self.messages[(g, v)] is not None]
        linear_views = p.unary[v]
        if p.nonlinear_evidence(v):
            msgs.append(self.evidence_density(v, rng))
            linear_views = []
        if not msgs:
            return self.evidence_density(v, rng)
        if len(msgs) == 1:
            mix = msgs[0]
        else:
            mix = product(msgs, n, rng, method=self.options.product_method).mixture
        return apply_evidence(mix, linear_views, v, rng, max_iter=self.options.max_newton)

    def belief_at(self, v: int, rng) -> GaussianMixture | None:
        """v's belief (``_belief_product``), importance-corrected through its ring messages
        where ``options.belief_correction`` asks for it (``_ring_corrected``)."""
        b = self._belief_product(v, rng)
        if b is None or self.options.belief_correction == 0:
            return b
        return self._ring_corrected(v, b, rng)

    def _ring_corrected(self, v: int, belief: GaussianMixture, rng) -> GaussianMixture:
        """``belief`` importance-corrected through v's sampled ring messages
        (``ring_correction.ring_corrected``, ``belief_correction`` draws of each factor's
        other key from its message to the factor); as is where v has no such message."""
        p, opts = self.problem, self.options
        terms = []
        for g in p.neighbours[v]:
            view, msg = p.views[g], self.messages[(g, v)]
            if msg is None or not view.ring or v not in view.sample_targets or not _sampled(view, opts.message_mode):
                continue
            (u,) = [k for k in view.free if k != v]
            src = self.outgoing(u, g, rng)
            if src is not None:
                terms.append((view, v, msg, src))
        if not terms:
            return belief
        return ring_corrected(belief, terms, opts.belief_correction, rng, what=f"belief of {key_name(v)}")

    def _belief_product(self, v: int, rng) -> GaussianMixture | None:
        """v's belief: all its messages times its evidence, ``belief_components`` components.

        With exactly two messages and linear (or no) evidence, the belief is drawn as the
        product of v's (kept) message to one of the factors -- the other message with
        the evidence already applied exactly, n components -- and that factor's message:
        the same density as applying the evidence to the product of the two messages, but
        no Kalman update of ``belief_components`` components and usually no new draw.
        """
        p = self.problem
        present = [g for g in p.neighbours[v] if self.messages[(g, v)] is not None]
        if len(present) == 2 and not p.nonlinear_evidence(v):
            g = present[1]
            out = self.outgoing(v, g, rng)
            return product([out, self.messages[(g, v)]], self.options.belief_components, rng,
                           method=self.options.product_method).mixture
        return self.product_at(v, None, rng, n=self.options.belief_components)

    def outgoing(self, v: int, factor: int, rng) -> GaussianMixture | None:
        """v's message to ``factor`` (its other messages times its evidence), drawn once per
        set of input messages: kept until one of the messages it uses changes."""
        sig = tuple(self.versions[(g, v)] for g in self.problem.neighbours[v] if g != factor)
        hit = self.outgoing_cache.get((v, factor))
        if hit is None or hit[0] != sig:
            hit = (sig, self.product_at(v, factor, rng))
            self.outgoing_cache[(v, factor)] = hit
        return hit[1]

    def awaiting(self, u: int, factor: int) -> bool:
        """True while some other factor of u has not computed its message to u yet."""
        return any(self.versions[(g, u)] == 0 for g in self.problem.neighbours[u] if g != factor)

    def fallback(self, u: int) -> GaussianMixture:
        """u's fallback density (``NBPProblem.fallback_density``), counted in ``fallbacks``."""
        self.fallbacks += 1
        return self.problem.fallback_density(u)

    # ---- factor side ------------------------------------------------------------------
    def compute_message(self, factor: int, v: int, rng) -> GaussianMixture | None:
        """The message of ``factor`` to ``v`` from the current messages (not stored)."""
        p, opts = self.problem, self.options
        view = p.views[factor]
        if opts.message_mode == "auto" and view.linear and len(view.free) == 2:
            (u,) = [k for k in view.free if k != v]
            src = self.outgoing(u, factor, rng)
            if src is None:
                if not self.awaiting(u, factor):
                    return None  # u is uninformative (a free leaf): so is the message
                src = self.fallback(u)
            if src.n_components <= self.n:
                target_src = self.outgoing(v, factor, rng) or self.beliefs.get(v)
                ref = p.prior_prec[v] if target_src is None else _precision_of(target_src, p.prior_prec[v])
                msg = linear_message(view, v, u, src, ref_prec=ref, null_precision=opts.null_precision)
                self.message_count += 1
                return self._damped(factor, v, msg, rng)
        others, kernels = {}, {}
        sampled = v in view.sample_targets and _sampled(view, opts.message_mode)
        for u in view.free:
            if u == v:
                continue
            src = self.outgoing(u, factor, rng)
            if src is None:
                if not self.awaiting(u, factor):
                    return None  # u is uninformative (a free leaf): so is the message
                src = self.fallback(u)  # nothing known about u *yet*: its weak reference prior
            if (not sampled and not kernels and src.shared and view.linear_in(u)
                    and (opts.integrate_kernels is True or (opts.integrate_kernels == "linear" and view.linear))):
                # the residual is affine in u: integrate u over its kernels (component means)
                others[u] = src.means[src.sample_components(self.n, rng)]
                kernels[u] = src.shared_covariance
            else:
                others[u] = src.sample(self.n, rng, balanced=True)
        start_src = self.outgoing(v, factor, rng) or self.beliefs.get(v)
        if start_src is not None:
            start = start_src.sample(self.n, rng)
            ref = _precision_of(start_src, p.prior_prec[v])
        else:
            start = np.broadcast_to(p.point[v], (self.n, p.dims[v])).copy()
            ref = p.prior_prec[v]
        msg = factor_message(view, v, others, start, rng, mode=opts.message_mode, ref_prec=ref,
                             null_precision=opts.null_precision, bandwidth=opts.bandwidth,
                             max_iter=opts.max_newton, max_step=opts.max_step, kernels=kernels or None)
        self.message_count += 1
        return self._damped(factor, v, msg, rng)

    def _damped(self, factor: int, v: int, msg: GaussianMixture, rng) -> GaussianMixture:
        self.ess[(factor, v)] = float(msg.effective_sample_size())
        if not msg.shared:
            msg = msg.shared_kernel()
        old = self.messages[(factor, v)]
        damping = self.options.damping
        if damping > 0 and old is not None:
            msg = GaussianMixture.combine([msg, old], [1.0 - damping, damping]).reduce(self.n, rng)
        return msg

    def set_message(self, factor: int, v: int, msg) -> float:
        """Store a message; returns its change (Hellinger distance to the old one)."""
        old = self.messages[(factor, v)]
        self.messages[(factor, v)] = msg
        self.versions[(factor, v)] += 1
        if msg is None:
            return 0.0 if old is None else 1.0
        return 1.0 if old is None else gaussian_hellinger(old, msg)

    def update(self, factor: int, v: int, rng) -> float:
        return self.set_message(factor, v, self.compute_message(factor, v, rng))

    def refresh_beliefs(self, rng) -> float:
        """Draw every variable's belief; returns the largest change."""
        change = 0.0
        variables = self.problem.variables
        new = {v: self.belief_at(v, rng) for v in variables}
        for v in variables:
            b = new[v]
            if b is None:
                raise ValueError(f"variable {key_name(v)} has no informative factor (no evidence reaches it)")
            old = self.beliefs.get(v)
            change = max(change, np.inf if old is None else gaussian_hellinger(old, b))
        self.beliefs = new
        return change


def _sampled(view, mode: str) -> bool:
    """True when ``mode`` has ``view`` send its messages to its ``sample_targets`` by sampling."""
    return mode == "sample" or (mode == "auto" and not view.linear)


def _precision_of(mix: GaussianMixture, fallback: np.ndarray) -> np.ndarray:
    """The precision ``(d, d)`` of ``mix``'s moment-matched Gaussian (eigenvalues floored), or
    ``fallback`` where its covariance is degenerate."""
    cov = mix.covariance()
    vals, vecs = np.linalg.eigh(cov)
    if not np.all(np.isfinite(vals)) or vals.max() <= 0:
        return fallback
    vals = np.maximum(vals, 1e-12 * vals.max())
    return (vecs / vals) @ vecs.T
