"""Nonparametric belief propagation (NBP) over any ``gtsam.NonlinearFactorGraph``.

Sudderth, Ihler, Freeman & Willsky (2003/2010) on a factor graph, as the imitation
paper uses it (Sec. V, Eqs. 10-14): messages and beliefs are weighted Gaussian mixtures
(``GaussianMixture``) over single variables.

- A variable's belief, and its message to a factor, is the product of its incoming
  factor messages (all but the recipient's), drawn with ``products.product`` (exact for
  two messages, multiscale/Gibbs sampling for more), times its evidence -- unary
  factors and observed keys -- applied by ``messages.apply_evidence`` (Eq. 10, 11, 14).
- A factor's message to a variable is a Monte-Carlo integral over its other variables
  drawn from their messages (Eq. 12, 13): the factor ``sample`` s the target where it is
  a conditional density of it (a GP forward model samples its predictive
  distribution), otherwise the target comes from the factor's per-draw linearization
  with importance weights (``messages.factor_message``).

Schedules (``schedule=``):

``"forward-backward"``
    On a tree (a chain, an HMM) the two-pass schedule rooted at the last key of
    ``ordering`` (default time-major, so ``X(0..T)`` runs forward in time, then
    backward): one iteration is exact BP. On a loopy graph
    (a DBN), forward and backward sweeps over ``ordering``: a factor's message to a
    variable is updated in the forward sweep when some other key of the factor comes
    earlier, in the backward sweep when some comes later.
``"synchronous"``
    Every message recomputed from the previous iteration's messages (flooding).
``"residual"``
    Each iteration updates, in order of decreasing residual, the half of the messages
    whose inputs changed most (a message's residual is the Hellinger distance between
    its successive moment-matched Gaussians, passed on to the messages it feeds).
``"auto"``
    ``"forward-backward"``.

``damping`` in [0, 1) mixes each new message with the old one (``(1 - damping) new +
damping old``, re-estimated as a kernel density estimate of n draws).

Entry points: ``nbp(graph, initial, ...)`` -> ``Beliefs``; or ``nbp_init`` / ``nbp_step``
for a caller-driven loop.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import gtsam
import numpy as np

from gpfactors.factors.base import key_name
from gpfactors.inference.messages import (
    MESSAGE_MODES,
    FactorView,
    apply_evidence,
    evidence_belief,
    factor_message,
    linear_message,
)
from gpfactors.inference.mixture import GaussianMixture, _as_generator
from gpfactors.inference.products import DEFAULT_PRODUCT_METHOD, PRODUCT_METHODS, product

SCHEDULES = ("auto", "forward-backward", "synchronous", "residual")


# ---- diagnostics and results ---------------------------------------------------------------
class NBPDiagnostics(NamedTuple):
    """What an NBP run did.

    iterations : iterations run.
    changes : per iteration, the largest Hellinger distance (in [0, 1]) between a
        variable's moment-matched belief before and after it (inf for the first
        iteration of a loopy schedule, which has no predecessor).
    converged : True when the last change fell below ``tol`` (on a tree: after the one
        exact forward-backward iteration).
    schedule : the schedule used (``"auto"`` resolved).
    tree : whether the graph (without unary factors) is a forest.
    messages : factor-to-variable messages computed.
    seconds : wall-clock time per iteration.
    ess : per message ``(factor index, key)``, the effective sample size
        ``1 / sum_s w_s^2`` of its latest value's normalized component weights (out of
        ``n_particles``; equal weights give n). A message whose ESS is a few percent of
        n is weight-degenerate: its shape rests on a handful of draws.
    fallbacks : how many times a factor message drew one of its other keys from that
        key's fallback density (no other message and no evidence had reached it yet;
        see ``nbp``).
    """

    iterations: int
    changes: tuple[float, ...]
    converged: bool
    schedule: str
    tree: bool
    messages: int
    seconds: tuple[float, ...]
    ess: Mapping[tuple[int, int], float] = {}
    fallbacks: int = 0

    def min_ess(self) -> float:
        """The smallest message ESS (inf when no message was computed)."""
        return min(self.ess.values(), default=float("inf"))


class Beliefs(Mapping):
    """Marginal beliefs per key (``beliefs[key]`` is a ``GaussianMixture``) and diagnostics.

    Observed (evidence) keys have no belief. ``diagnostics`` is an ``NBPDiagnostics``;
    ``iterations``, ``changes`` and ``converged`` are shortcuts to it.
    """

    def __init__(self, beliefs: Mapping[int, GaussianMixture], diagnostics: NBPDiagnostics,
                 evidence: Mapping[int, np.ndarray]):
        self._beliefs = dict(beliefs)
        self.diagnostics = diagnostics
        self.evidence = dict(evidence)

    def __getitem__(self, key) -> GaussianMixture:
        key = int(key)
        if key not in self._beliefs:
            what = "an observed (evidence) key" if key in self.evidence else "not a variable of the graph"
            raise KeyError(f"no belief for key {key_name(key)}: {what}")
        return self._beliefs[key]

    def __iter__(self):
        return iter(self._beliefs)

    def __len__(self) -> int:
        return len(self._beliefs)

    @property
    def iterations(self) -> int:
        return self.diagnostics.iterations

    @property
    def changes(self) -> tuple[float, ...]:
        return self.diagnostics.changes

    @property
    def converged(self) -> bool:
        return self.diagnostics.converged

    def modes(self, n_starts: int = 32) -> gtsam.Values:
        """Max-belief estimate ``argmax_x B(x)`` of every key (mean shift), as ``gtsam.Values``."""
        out = gtsam.Values()
        for k, b in self._beliefs.items():
            out.insert(k, b.mode(n_starts=n_starts))
        return out

    def means(self) -> gtsam.Values:
        """Belief mean of every key, as ``gtsam.Values``."""
        out = gtsam.Values()
        for k, b in self._beliefs.items():
            out.insert(k, b.mean())
        return out

    def __repr__(self) -> str:
        d = self.diagnostics
        return (f"Beliefs({len(self)} keys, iterations={d.iterations}, converged={d.converged}, "
                f"schedule={d.schedule!r})")


def gaussian_hellinger(a: GaussianMixture, b: GaussianMixture) -> float:
    """Hellinger distance in [0, 1] between the moment-matched Gaussians of two mixtures."""
    m1, m2 = a.mean(), b.mean()
    s1, s2 = a.covariance(), b.covariance()
    s = 0.5 * (s1 + s2)
    try:
        l1 = np.linalg.slogdet(s1)[1]
        l2 = np.linalg.slogdet(s2)[1]
        ls = np.linalg.slogdet(s)[1]
        dm = m1 - m2
        q = dm @ np.linalg.solve(s, dm)
    except np.linalg.LinAlgError:
        return 1.0
    bc = np.exp(0.25 * l1 + 0.25 * l2 - 0.5 * ls - 0.125 * q)
    return float(np.sqrt(max(0.0, 1.0 - bc)))


# ---- state ------------------------------------------------------------------------------------
class NBPState:
    """The messages and beliefs of one NBP run (built by ``nbp_init``, advanced by ``nbp_step``)."""

    def __init__(self, graph, initial, n_particles, evidence, ordering, schedule, damping, tol,
                 product_method, message_mode, bandwidth, prior_scale, null_precision, max_newton,
                 belief_particles, max_step=3.0, integrate_kernels="linear"):
        self.n = n_particles
        self.max_step = max_step
        self.prior_scale = prior_scale
        self.integrate_kernels = integrate_kernels
        self.belief_particles = belief_particles
        self.evidence_oversample = 4
        self.damping = damping
        self.tol = tol
        self.product_method = product_method
        self.message_mode = message_mode
        self.bandwidth = bandwidth
        self.null_precision = null_precision
        self.max_newton = max_newton
        self.evidence = evidence
        dims, point = _read_initial(graph, initial, evidence)
        self.dims = dims
        self.point = point
        self.views: dict[int, FactorView] = {}
        self.unary: dict[int, list[FactorView]] = {}
        self.neighbours: dict[int, list[int]] = {}
        for i in range(graph.size()):
            f = graph.at(i)
            if f is None:
                continue
            view = FactorView(f, i, dims, evidence, {**point, **evidence})
            if not np.all(np.isfinite(view.log_potential({k: point[k][None, :] for k in view.free}))):
                raise ValueError(f"{view.name} has a non-finite error at the initial values and evidence")
            if len(view.free) == 0:
                continue
            if len(view.free) == 1:
                self.unary.setdefault(view.free[0], []).append(view)
            else:
                self.views[i] = view
                for k in view.free:
                    self.neighbours.setdefault(k, []).append(i)
        self.variables: list[int] = sorted(set(self.unary) | set(self.neighbours))
        if not self.variables:
            raise ValueError("graph has no unobserved variable to infer")
        for v in self.variables:
            self.unary.setdefault(v, [])
            self.neighbours.setdefault(v, [])
        self.edges: list[tuple[int, int]] = [(i, v) for i, view in self.views.items() for v in view.free]
        self.messages: dict[tuple[int, int], GaussianMixture | None] = {e: None for e in self.edges}
        self.edge_version = {e: 0 for e in self.edges}
        self.sent: set[tuple[int, int]] = set()
        self.ess: dict[tuple[int, int], float] = {}
        self.fallbacks = 0
        self._fallback_cache: dict[int, GaussianMixture] = {}
        self.beliefs: dict[int, GaussianMixture] = {}
        self._outgoing_cache: dict = {}
        self._evidence_cache: dict[int, GaussianMixture | None] = {}
        self.prior_prec = {v: np.eye(dims[v]) / prior_scale**2 for v in self.variables}
        self.tree = _is_forest(self.variables, self.views)
        unknown_ev = [key_name(k) for k in evidence if k not in dims]
        if unknown_ev:
            raise ValueError(f"evidence names keys that no factor of the graph involves: {unknown_ev}")
        if ordering is None:
            order = sorted(self.variables, key=_time_major)
        else:
            order = [int(k) for k in ordering]
            missing = [key_name(k) for k in self.variables if k not in set(order)]
            unknown = [key_name(k) for k in order if k not in set(self.variables)]
            if unknown:
                raise ValueError(f"ordering names keys that are not unobserved variables of the graph: {unknown}")
            if missing:
                raise ValueError(f"ordering must list every unobserved variable, missing {missing}")
        self.order = order
        self.schedule = "forward-backward" if schedule == "auto" else schedule
        self.residuals = {e: np.inf for e in self.edges}
        self.iterations = 0
        self.changes: list[float] = []
        self.seconds: list[float] = []
        self.message_count = 0
        self.converged = False

    # ---- building blocks ---------------------------------------------------------------
    def nonlinear_evidence(self, v: int) -> bool:
        return any(not view.linear_in(v) for view in self.unary[v])

    def evidence_only(self, v: int, rng) -> GaussianMixture | None:
        """The density of v's unary factors alone (computed once).

        Linear evidence: one exact Gaussian. Nonlinear evidence: importance sampling
        with ``evidence_oversample * n`` kernels, kept as a weighted mixture with one
        shared kernel, so it enters products like any message.
        """
        if v not in self._evidence_cache:
            views = self.unary[v]
            if not views:
                self._evidence_cache[v] = None
            else:
                n_prop = self.n * (self.evidence_oversample if self.nonlinear_evidence(v) else 1)
                mix = evidence_belief(views, v, self.point[v], n_prop, rng, ref_prec=self.prior_prec[v],
                                      null_precision=self.null_precision, max_iter=max(8, self.max_newton))
                if mix.n_components > 1:
                    keep = mix.weights > 1e-9 * mix.weights.max()
                    mix = mix.subset(np.flatnonzero(keep)).shared_kernel()
                self._evidence_cache[v] = mix
        return self._evidence_cache[v]

    def product_at(self, v: int, exclude: int | None, rng, n: int | None = None) -> GaussianMixture | None:
        """Product of v's incoming messages (except from ``exclude``) times its evidence,
        ``n`` components (default ``self.n``).

        Linear evidence updates each component of the product exactly (Kalman);
        nonlinear evidence enters the product as one more mixture (``evidence_only``).
        """
        n = self.n if n is None else n
        msgs = [self.messages[(g, v)] for g in self.neighbours[v] if g != exclude and self.messages[(g, v)] is not None]
        linear_views = self.unary[v]
        if self.nonlinear_evidence(v):
            msgs.append(self.evidence_only(v, rng))
            linear_views = []
        if not msgs:
            return self.evidence_only(v, rng)
        if len(msgs) == 1:
            mix = msgs[0]
        else:
            mix = product(msgs, n, rng, method=self.product_method).mixture
        return apply_evidence(mix, linear_views, v, rng, max_iter=self.max_newton)

    def belief_at(self, v: int, rng) -> GaussianMixture | None:
        """v's belief: all its messages times its evidence, ``belief_particles`` components.

        With exactly two messages and linear (or no) evidence, the belief is drawn as the
        product of v's (cached) message to one of the factors -- the other message with
        the evidence already applied exactly, n components -- and that factor's message:
        the same density as applying the evidence to the product of the two messages, but
        no Kalman update of ``belief_particles`` components and usually no new draw.
        """
        present = [g for g in self.neighbours[v] if self.messages[(g, v)] is not None]
        if len(present) == 2 and not self.nonlinear_evidence(v):
            g = present[1]
            out = self.outgoing(v, g, rng)
            return product([out, self.messages[(g, v)]], self.belief_particles, rng,
                           method=self.product_method).mixture
        return self.product_at(v, None, rng, n=self.belief_particles)

    def outgoing(self, v: int, factor: int, rng) -> GaussianMixture | None:
        """v's message to ``factor`` (its other messages times its evidence), drawn once per
        set of input messages: kept until one of the messages it uses changes."""
        sig = (self.n, tuple(self.edge_version[(g, v)] for g in self.neighbours[v] if g != factor))
        hit = self._outgoing_cache.get((v, factor))
        if hit is None or hit[0] != sig:
            hit = (sig, self.product_at(v, factor, rng))
            self._outgoing_cache[(v, factor)] = hit
        return hit[1]

    def awaiting(self, u: int, factor: int) -> bool:
        """True while some other factor of u has not computed its message to u yet."""
        return any((g, u) not in self.sent for g in self.neighbours[u] if g != factor)

    def fallback(self, u: int) -> GaussianMixture:
        """Stand-in for a variable-to-factor message that carries nothing yet.

        A key with no evidence whose other factors have not sent a message (the first
        forward sweep of a loopy DBN reaches an action before any factor has spoken
        about it) is drawn from its weak reference prior ``N(initial[u], prior_scale^2 I)``
        -- the same prior that makes unconstrained directions proper elsewhere -- rather
        than leaving the factor's message empty. Counted in ``diagnostics.fallbacks``.
        """
        if u not in self._fallback_cache:
            self._fallback_cache[u] = GaussianMixture.gaussian(self.point[u], self.prior_scale**2 * np.eye(self.dims[u]))
        self.fallbacks += 1
        return self._fallback_cache[u]

    def compute_message(self, factor: int, v: int, rng) -> GaussianMixture | None:
        view = self.views[factor]
        if self.message_mode == "auto" and view.linear and len(view.free) == 2:
            (u,) = [k for k in view.free if k != v]
            src = self.outgoing(u, factor, rng)
            if src is None:
                if not self.awaiting(u, factor):
                    return None  # u is uninformative (a free leaf): so is the message
                src = self.fallback(u)
            if src.n_components <= self.n:
                target_src = self.outgoing(v, factor, rng) or self.beliefs.get(v)
                ref = self.prior_prec[v] if target_src is None else _precision_of(target_src, self.prior_prec[v])
                msg = linear_message(view, v, u, src, ref_prec=ref, null_precision=self.null_precision)
                self.message_count += 1
                return self._damped(factor, v, msg, rng)
        others, kernels = {}, {}
        sampled = v in view.sample_targets and (self.message_mode == "sample"
                                                or (self.message_mode == "auto" and not view.linear))
        for u in view.free:
            if u == v:
                continue
            src = self.outgoing(u, factor, rng)
            if src is None:
                if not self.awaiting(u, factor):
                    return None  # u is uninformative (a free leaf): so is the message
                src = self.fallback(u)  # nothing known about u *yet*: its weak reference prior
            if (not sampled and not kernels and src.shared and view.linear_in(u)
                    and (self.integrate_kernels is True or (self.integrate_kernels == "linear" and view.linear))):
                # the residual is affine in u: integrate u over its kernels (component means)
                others[u] = src.means[src.sample_components(self.n, rng)]
                kernels[u] = src.shared_covariance
            else:
                others[u] = src.sample(self.n, rng, balanced=True)
        start_src = self.outgoing(v, factor, rng) or self.beliefs.get(v)
        if start_src is not None:
            start = start_src.sample(self.n, rng)
            ref = _precision_of(start_src, self.prior_prec[v])
        else:
            start = np.broadcast_to(self.point[v], (self.n, self.dims[v])).copy()
            ref = self.prior_prec[v]
        msg = factor_message(view, v, others, start, rng, mode=self.message_mode, ref_prec=ref,
                             null_precision=self.null_precision, bandwidth=self.bandwidth,
                             max_iter=self.max_newton, max_step=self.max_step, kernels=kernels or None)
        self.message_count += 1
        return self._damped(factor, v, msg, rng)

    def _damped(self, factor: int, v: int, msg: GaussianMixture, rng) -> GaussianMixture:
        self.ess[(factor, v)] = float(msg.effective_sample_size())
        if not msg.shared:
            msg = msg.shared_kernel()
        old = self.messages[(factor, v)]
        if self.damping > 0 and old is not None:
            msg = GaussianMixture.combine([msg, old], [1.0 - self.damping, self.damping]).reduce(self.n, rng)
        return msg

    def set_message(self, factor: int, v: int, msg) -> float:
        old = self.messages[(factor, v)]
        self.messages[(factor, v)] = msg
        self.edge_version[(factor, v)] += 1
        self.sent.add((factor, v))
        if msg is None:
            return 0.0 if old is None else 1.0
        return 1.0 if old is None else gaussian_hellinger(old, msg)

    def update(self, factor: int, v: int, rng) -> float:
        return self.set_message(factor, v, self.compute_message(factor, v, rng))

    def refresh_beliefs(self, rng) -> float:
        change = 0.0
        new = {v: self.belief_at(v, rng) for v in self.variables}
        for v in self.variables:
            b = new[v]
            if b is None:
                raise ValueError(f"variable {key_name(v)} has no informative factor (no evidence reaches it)")
            old = self.beliefs.get(v)
            change = max(change, np.inf if old is None else gaussian_hellinger(old, b))
        self.beliefs = new
        return change


def _time_major(key: int) -> tuple:
    """Sort key for the default sweep order: gtsam symbols by (index, letter), so a DBN's
    ``a_0, s_0, a_1, s_1, ...`` are swept in time order; other keys by value."""
    sym = gtsam.Symbol(key)
    if sym.chr() and sym.key() == key:
        return (0, sym.index(), sym.chr(), key)
    return (1, key)


def _precision_of(mix: GaussianMixture, fallback: np.ndarray) -> np.ndarray:
    cov = mix.covariance()
    vals, vecs = np.linalg.eigh(cov)
    if not np.all(np.isfinite(vals)) or vals.max() <= 0:
        return fallback
    vals = np.maximum(vals, 1e-12 * vals.max())
    return (vecs / vals) @ vecs.T


def _read_initial(graph, initial, evidence):
    dims, point = {}, {}
    keys_needed = []
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        for k in f.keys():
            k = int(k)
            if k not in evidence and not initial.exists(k):
                raise ValueError(
                    f"factor {i} ({type(f).__name__}) involves key {key_name(k)}, which initial does not give: "
                    "every unobserved key needs an initial vector value (its dimension and a starting point)")
            keys_needed.append(k)
    for k in dict.fromkeys(keys_needed):
        if k in evidence:
            dims[k] = evidence[k].shape[0]
            if initial.exists(k):
                try:
                    d0 = initial.atVector(k).shape[0]
                except RuntimeError:
                    d0 = None
                if d0 is not None and d0 != dims[k]:
                    raise ValueError(f"evidence[{key_name(k)}] has dimension {dims[k]}, initial has {d0}")
            continue
        try:
            vec = np.atleast_1d(np.asarray(initial.atVector(k), dtype=np.float64))
        except RuntimeError:
            raise ValueError(f"initial value of key {key_name(k)} must be a vector (NBP works on vector-valued keys)") from None
        if not np.all(np.isfinite(vec)):
            raise ValueError(f"initial value of key {key_name(k)} contains NaN or infinite values")
        dims[k] = vec.shape[0]
        point[k] = vec
    return dims, point


def _is_forest(variables, views) -> bool:
    """True when the variable-factor incidence graph (unary factors left out) has no cycle."""
    parent = {("v", v): ("v", v) for v in variables}
    for i in views:
        parent[("f", i)] = ("f", i)

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, view in views.items():
        for v in view.free:
            ra, rb = find(("f", i)), find(("v", v))
            if ra == rb:
                return False
            parent[ra] = rb
    return True


def _tree_passes(state: NBPState) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Upward (leaves to root) and downward message lists of the two-pass tree schedule."""
    pos = {v: i for i, v in enumerate(state.order)}
    seen_v, seen_f = set(), set()
    up, down = [], []
    for root in sorted(state.variables, key=lambda v: -pos[v]):
        if root in seen_v:
            continue
        seen_v.add(root)
        frontier = [root]
        bfs = []  # (factor, parent variable, children)
        while frontier:
            nxt = []
            for v in frontier:
                for f in state.neighbours[v]:
                    if f in seen_f:
                        continue
                    seen_f.add(f)
                    children = [u for u in state.views[f].free if u != v]
                    bfs.append((f, v, children))
                    for u in children:
                        seen_v.add(u)
                        nxt.append(u)
            frontier = nxt
        for f, parent, _children in reversed(bfs):
            up.append((f, parent))
        for f, _parent, children in bfs:
            for u in children:
                down.append((f, u))
    return up, down


# ---- init / step / driver ---------------------------------------------------------------------
def nbp_init(graph, initial, n_particles: int = 500, *, evidence: Mapping[int, Sequence[float]] | None = None,
             ordering: Sequence[int] | None = None, schedule: str = "auto", damping: float = 0.0,
             tol: float = 0.05, product_method: str = DEFAULT_PRODUCT_METHOD, message_mode: str = "auto",
             bandwidth="silverman", prior_scale: float = 1.0, null_precision: float = 1e-2,
             max_newton: int = 3, belief_particles: int | None = None, max_step: float | None = 3.0,
             integrate_kernels: bool | str = "linear") -> NBPState:
    """Validate the inputs and build the NBP state (see ``nbp`` for the arguments)."""
    if not isinstance(graph, gtsam.NonlinearFactorGraph):
        raise ValueError(f"graph must be a gtsam.NonlinearFactorGraph, got {type(graph).__name__}")
    if not isinstance(initial, gtsam.Values):
        raise ValueError(f"initial must be a gtsam.Values, got {type(initial).__name__}")
    if isinstance(n_particles, bool) or not isinstance(n_particles, (int, np.integer)) or n_particles < 2:
        raise ValueError(f"n_particles must be an integer >= 2, got {n_particles!r}")
    if belief_particles is None:
        belief_particles = 4 * int(n_particles)
    if isinstance(belief_particles, bool) or not isinstance(belief_particles, (int, np.integer)) or belief_particles < 2:
        raise ValueError(f"belief_particles must be an integer >= 2, got {belief_particles!r}")
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    if not (0.0 <= float(damping) < 1.0):
        raise ValueError(f"damping must be in [0, 1), got {damping}")
    if product_method not in PRODUCT_METHODS:
        raise ValueError(f"product_method must be one of {PRODUCT_METHODS}, got {product_method!r}")
    if message_mode not in MESSAGE_MODES:
        raise ValueError(f"message_mode must be one of {MESSAGE_MODES}, got {message_mode!r}")
    if not (np.isfinite(prior_scale) and prior_scale > 0):
        raise ValueError(f"prior_scale must be positive, got {prior_scale}")
    if max_step is not None and not (np.isfinite(max_step) and max_step > 0):
        raise ValueError(f"max_step must be positive or None, got {max_step}")
    if integrate_kernels not in (True, False, "linear"):
        raise ValueError(f"integrate_kernels must be True, False or 'linear', got {integrate_kernels!r}")
    ev = {}
    for k, val in (evidence or {}).items():
        arr = np.atleast_1d(np.asarray(val, dtype=np.float64))
        if arr.ndim != 1:
            raise ValueError(f"evidence[{key_name(int(k))}] must be a vector, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"evidence[{key_name(int(k))}] contains NaN or infinite values")
        ev[int(k)] = arr
    return NBPState(graph, initial, int(n_particles), ev, ordering, schedule, float(damping), float(tol),
                    product_method, message_mode, bandwidth, float(prior_scale), float(null_precision),
                    int(max_newton), int(belief_particles), None if max_step is None else float(max_step),
                    integrate_kernels)


class StepInfo(NamedTuple):
    """One NBP iteration: belief ``change`` (Hellinger), messages computed, seconds."""

    change: float
    messages: int
    seconds: float


def nbp_step(state: NBPState, rng) -> tuple[NBPState, StepInfo]:
    """Run one iteration of ``state.schedule`` and refresh the beliefs (state is updated in place)."""
    rng = _as_generator(rng)
    t0 = time.perf_counter()
    count0 = state.message_count
    if state.schedule == "forward-backward" and state.tree:
        up, down = _tree_passes(state)
        for f, v in up + down:
            state.update(f, v, rng)
    elif state.schedule == "forward-backward":
        pos = {v: i for i, v in enumerate(state.order)}
        for sweep in ("forward", "backward"):
            seq = state.order if sweep == "forward" else state.order[::-1]
            for v in seq:
                for f in state.neighbours[v]:
                    others = [pos[u] for u in state.views[f].free if u != v]
                    if (sweep == "forward" and min(others) < pos[v]) or (sweep == "backward" and max(others) > pos[v]):
                        state.update(f, v, rng)
    elif state.schedule == "synchronous":
        new = [(f, v, state.compute_message(f, v, rng)) for f, v in state.edges]
        for f, v, m in new:
            state.set_message(f, v, m)
    else:  # residual
        ranked = sorted(state.edges, key=lambda e: -state.residuals[e])
        for f, v in ranked[:max(1, (len(ranked) + 1) // 2)]:
            change = state.update(f, v, rng)
            state.residuals[(f, v)] = 0.0
            for g in state.neighbours[v]:
                if g == f:
                    continue
                for w in state.views[g].free:
                    if w != v:
                        state.residuals[(g, w)] = max(state.residuals[(g, w)], change)
    change = state.refresh_beliefs(rng)
    state.iterations += 1
    state.changes.append(change)
    dt = time.perf_counter() - t0
    state.seconds.append(dt)
    if state.schedule == "forward-backward" and state.tree:
        state.converged = True
    else:
        state.converged = bool(change < state.tol)
    return state, StepInfo(change, state.message_count - count0, dt)


def nbp(graph, initial, n_particles: int = 500, iterations: int = 10, seed=0, schedule: str = "auto", *,
        evidence: Mapping[int, Sequence[float]] | None = None, ordering: Sequence[int] | None = None,
        damping: float = 0.0, tol: float = 0.05, product_method: str = DEFAULT_PRODUCT_METHOD,
        message_mode: str = "auto", bandwidth="silverman", prior_scale: float = 1.0,
        null_precision: float = 1e-2, max_newton: int = 3, belief_particles: int | None = None,
        max_step: float | None = 3.0, integrate_kernels: bool | str = "linear") -> Beliefs:
    """Nonparametric belief propagation: marginal beliefs of every unobserved key.

    Parameters
    ----------
    graph : gtsam.NonlinearFactorGraph
        Any factors over vector-valued keys; ``BatchedFactor`` s use their batched fast
        path, other factors ``error`` / ``linearize`` (vectorized when found linear).
    initial : gtsam.Values
        A vector for every unobserved key: its dimension and a starting point (used
        for linearization starts where nothing else is known).
    n_particles : int >= 2
        Particles n per message and components per belief.
    iterations : int
        Iteration limit (a tree converges in one forward-backward iteration).
    seed : int or numpy Generator
        The only source of randomness: a fixed seed gives identical beliefs.
    schedule : one of ``SCHEDULES`` (module docstring).
    evidence : mapping key -> (dim,) array, optional
        Observed keys, clamped in every factor (they get no belief).
    ordering : sequence of keys, optional
        Order of the variables for the sweeps and the tree root (its last key); default:
        time-major (gtsam symbols by index, then letter: ``a0, s0, a1, s1, ...``).
    damping : float in [0, 1)
        Message damping (loopy schedules).
    tol : float
        Convergence threshold on the per-iteration belief change (Hellinger distance
        between moment-matched Gaussians, in [0, 1]).
    product_method : one of ``products.PRODUCT_METHODS``.
    message_mode : ``"auto"`` (linear factors: the exact linearization message; other
        factors that are conditional densities of the target: ``sample``; the rest:
        linearization proposal with importance weights), ``"sample"`` (every factor
        samples the targets it is a conditional density of) or ``"laplace"`` (always
        the linearization proposal).
    bandwidth : kernel bandwidth rule for sampled messages (``"silverman"``,
        ``"scott"``, ``"loo"`` or a float).
    prior_scale : std of the weak reference prior ``N(initial[k], prior_scale^2 I)``, used
        for directions no factor constrains (scaled by ``null_precision``) and as the
        *fallback* draw of a key whose message to a factor carries nothing yet (no
        evidence, and some other factor of the key has not sent its first message: the
        first forward sweep of a loopy DBN), so that factor still sends a message;
        counted in ``diagnostics.fallbacks``. A key with no evidence and no other
        factor at all stays uninformative (its factors' messages are empty).
    max_newton : Gauss-Newton iterations per linearization.
    max_step : bound on each nonlinear Gauss-Newton step of a message proposal, in
        standard deviations of the target's current spread (its message to the factor,
        else its belief, else the reference prior); ``None``: unbounded.
    integrate_kernels : for linearization messages, a key the factor is affine in enters at
        the centres of its message's kernels with the factor integrated over each kernel
        analytically (``messages.KernelIntegratedView``) instead of at point draws.
        ``"linear"`` (default): only for linear factors, where it is exact per component
        (a three-key linear step's messages to an action: ESS 69 -> 167 of 500);
        ``True``: also nonlinear ones (experimental: a GP factor's output; far less weight
        noise, but each component's Laplace shape changes -- on benchmarks/nbp_chain.py
        the beliefs move ~0.6 sd from the point-draw answer, RMSE 0.150 -> 0.153,
        coverage 0.866 -> 0.855, 2 seeds); ``False``: never.
    belief_particles : components of each final belief (default ``4 * n_particles``:
        beliefs are drawn once per iteration, so a finer belief is cheap and lowers
        the Monte-Carlo error of its moments and mode).

    Returns
    -------
    Beliefs mapping each unobserved key to a ``GaussianMixture`` (``mean``,
    ``covariance``, ``sample``, ``logpdf``, ``mode``), with ``.diagnostics``.
    """
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
        raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
    rng = _as_generator(seed)
    state = nbp_init(graph, initial, n_particles, evidence=evidence, ordering=ordering, schedule=schedule,
                     damping=damping, tol=tol, product_method=product_method, message_mode=message_mode,
                     bandwidth=bandwidth, prior_scale=prior_scale, null_precision=null_precision,
                     max_newton=max_newton, belief_particles=belief_particles, max_step=max_step,
                     integrate_kernels=integrate_kernels)
    for _ in range(int(iterations)):
        state, _info = nbp_step(state, rng)
        if state.converged:
            break
    return state_beliefs(state)


def state_beliefs(state: NBPState) -> Beliefs:
    """The ``Beliefs`` (with diagnostics) of an NBP state."""
    diag = NBPDiagnostics(state.iterations, tuple(state.changes), state.converged, state.schedule, state.tree,
                          state.message_count, tuple(state.seconds), dict(state.ess), state.fallbacks)
    return Beliefs(state.beliefs, diag, state.evidence)
