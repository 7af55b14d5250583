"""The fixed part of an NBP run: the graph's structure, evidence, ordering and options.

``NBPProblem`` is built once (``nbp`` builds it from its arguments); ``nbp_step`` then
only reads it. It sees every factor through a ``FactorView``, splits the factors into
evidence (one free key) and message-passing factors (two or more), and fixes the sweep
order of the schedule.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import gtsam
import numpy as np

from gpfactors.factors.base import key_name
from gpfactors.inference.belief_propagation.factor_view import FactorView
from gpfactors.inference.belief_propagation.options import NBPOptions
from gpfactors.inference.manifold import ValueSpace, space_of
from gpfactors.inference.mixture import GaussianMixture

#: evidence-only densities of variables with nonlinear evidence use this many times n kernels
EVIDENCE_OVERSAMPLE = 4


def checked_arguments(graph, initial, options: NBPOptions | None) -> NBPOptions:
    """The options to use (``NBPOptions()`` for None); ValueError naming ``options``,
    ``graph`` or ``initial`` where one is not of its type. Shared by every NBP problem."""
    options = NBPOptions() if options is None else options
    if not isinstance(options, NBPOptions):
        raise ValueError(f"options must be an NBPOptions, got {type(options).__name__}")
    if not isinstance(graph, gtsam.NonlinearFactorGraph):
        raise ValueError(f"graph must be a gtsam.NonlinearFactorGraph, got {type(graph).__name__}")
    if not isinstance(initial, gtsam.Values):
        raise ValueError(f"initial must be a gtsam.Values, got {type(initial).__name__}")
    return options


class NBPProblem:
    """The graph seen by NBP, with its evidence, sweep order and options (built once).

    Parameters
    ----------
    graph : gtsam.NonlinearFactorGraph
        Any factors over vector, ``Point2``/``Point3`` and ``Pose2``/``Pose3`` keys;
        ``BatchedFactor`` s use their batched fast path, other factors ``error`` /
        ``linearize`` (vectorized when found linear).
    initial : gtsam.Values
        A value for every unobserved key: its type and dimension and a starting point
        (used for linearization starts where nothing else is known). A Pose key is
        inferred in the chart ``xi -> retract(initial[k], xi)`` (gtsam's retract and
        localCoordinates); any other type than those above is a ValueError naming the
        key and its type.
    options : NBPOptions, optional
        The algorithm settings (default ``NBPOptions()``).
    evidence : mapping key -> (dim,) array (a Pose key: its gtsam value), optional
        Observed keys, clamped in every factor (they get no belief).
    ordering : sequence of keys, optional
        Order of the variables for the sweeps and the tree root (its last key); default:
        time-major (gtsam symbols by index, then letter: ``a0, s0, a1, s1, ...``).

    Attributes
    ----------
    options : NBPOptions
    evidence : dict key -> (dim,) observed value
    dims : dict key -> dimension (tangent dimension), every key of the graph
    point : dict key -> (dim,) initial value, every unobserved key (a Pose key: its chart
        coordinates, zero)
    spaces : dict key -> ``ValueSpace`` of every key
    charts : dict key -> ``(ValueSpace, base)``, the Pose keys: the key's value is
        ``space.retract(base, xi)`` for its coordinates ``xi`` (messages and beliefs are
        mixtures over ``xi``)
    views : dict factor index -> FactorView, the factors with two or more free keys
    unary : dict variable -> list of FactorView, its evidence (factors with it as only free key)
    neighbours : dict variable -> indices of the ``views`` it belongs to
    variables : sorted list of the unobserved keys
    edges : list of ``(factor index, key)``, one per factor-to-variable message
    order : list of the variables in sweep order
    schedule : the schedule (``"auto"`` resolved)
    tree : whether the graph without its unary factors is a forest
    prior_prec : dict variable -> ``(d, d)`` precision of the weak reference prior
    """

    def __init__(self, graph, initial, options: NBPOptions | None = None, *,
                 evidence: Mapping[int, Sequence[float]] | None = None, ordering: Sequence[int] | None = None):
        options = checked_arguments(graph, initial, options)
        if options.schedule == "bayes_tree":
            raise ValueError("schedule='bayes_tree' runs in one pass through nbp(...) (or "
                             "BayesTreeProblem(...).run(rng)), not through NBPProblem and nbp_step")
        self.options = options
        self.evidence, self.charts = _check_evidence(evidence)
        self.dims, self.point, self.spaces = _read_initial(graph, initial, self.evidence, self.charts)
        self.views: dict[int, FactorView] = {}
        self.unary: dict[int, list[FactorView]] = {}
        self.neighbours: dict[int, list[int]] = {}
        dims, point, evidence = self.dims, self.point, self.evidence
        for i in range(graph.size()):
            f = graph.at(i)
            if f is None:
                continue
            view = FactorView(f, i, dims, evidence, {**point, **evidence}, charts=self.charts)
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
        self.prior_prec = {v: np.eye(dims[v]) / options.prior_scale**2 for v in self.variables}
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
        self.schedule = "forward-backward" if options.schedule == "auto" else options.schedule
        self._nonlinear_evidence = {v: any(not view.linear_in(v) for view in self.unary[v]) for v in self.variables}
        self._fallback: dict[int, GaussianMixture] = {}
        self._sweeps: list[tuple[int, int]] | None = None

    def __repr__(self) -> str:
        return (f"NBPProblem({len(self.variables)} variables, {len(self.edges)} messages, "
                f"schedule={self.schedule!r}, tree={self.tree})")

    def nonlinear_evidence(self, v: int) -> bool:
        """True when some evidence factor of ``v`` is not affine in it."""
        return self._nonlinear_evidence[v]

    def fallback_density(self, u: int) -> GaussianMixture:
        """The weak reference prior ``N(initial[u], prior_scale^2 I)`` of variable ``u``.

        The stand-in for a variable-to-factor message that carries nothing yet: a key
        with no evidence whose other factors have not sent a message (the first forward
        sweep of a loopy DBN reaches an action before any factor has spoken about it) is
        drawn from it rather than leaving the factor's message empty.
        """
        if u not in self._fallback:
            self._fallback[u] = GaussianMixture.gaussian(self.point[u],
                                                         self.options.prior_scale**2 * np.eye(self.dims[u]))
        return self._fallback[u]

    def sweep_messages(self) -> list[tuple[int, int]]:
        """The ``(factor, key)`` messages of one ``"forward-backward"`` iteration, in order.

        On a tree, the two-pass schedule rooted at the last key of ``order`` (leaves to
        root, then back). On a loopy graph, a forward and a backward sweep over
        ``order``: a factor's message to a variable is updated in the forward sweep when
        some other key of the factor comes earlier, in the backward sweep when some
        comes later.
        """
        if self._sweeps is None:
            if self.tree:
                up, down = _tree_passes(self)
                self._sweeps = up + down
            else:
                pos = {v: i for i, v in enumerate(self.order)}
                seq = []
                for sweep in ("forward", "backward"):
                    for v in (self.order if sweep == "forward" else self.order[::-1]):
                        for f in self.neighbours[v]:
                            others = [pos[u] for u in self.views[f].free if u != v]
                            if ((sweep == "forward" and min(others) < pos[v])
                                    or (sweep == "backward" and max(others) > pos[v])):
                                seq.append((f, v))
                self._sweeps = seq
        return list(self._sweeps)


def _check_evidence(evidence) -> tuple[dict[int, np.ndarray], dict[int, tuple[ValueSpace, object]]]:
    ev, charts = {}, {}
    for k, val in (evidence or {}).items():
        if isinstance(val, (gtsam.Pose2, gtsam.Pose3)):
            space = ValueSpace(type(val).__name__, 3 if isinstance(val, gtsam.Pose2) else 6)
            charts[int(k)] = (space, val)
            ev[int(k)] = np.zeros(space.dim)
            continue
        arr = np.atleast_1d(np.asarray(val, dtype=np.float64))
        if arr.ndim != 1:
            raise ValueError(f"evidence[{key_name(int(k))}] must be a vector, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"evidence[{key_name(int(k))}] contains NaN or infinite values")
        ev[int(k)] = arr
    return ev, charts


def _time_major(key: int) -> tuple:
    """Sort key for the default sweep order: gtsam symbols by (index, letter), so a DBN's
    ``a_0, s_0, a_1, s_1, ...`` are swept in time order; other keys by value."""
    sym = gtsam.Symbol(key)
    if sym.chr() and sym.key() == key:
        return (0, sym.index(), sym.chr(), key)
    return (1, key)


def _read_initial(graph, initial, evidence, charts):
    """Dimensions, starting points and spaces of the graph's keys; fills ``charts`` with the
    Pose keys (base: the initial value)."""
    dims, point, spaces = {}, {}, {}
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
                    "every unobserved key needs an initial value (its type, dimension and a starting point)")
            keys_needed.append(k)
    for k in dict.fromkeys(keys_needed):
        if k in evidence:
            dims[k] = evidence[k].shape[0]
            if k in charts:
                spaces[k] = charts[k][0]
                if initial.exists(k) and space_of(initial, k) != spaces[k]:
                    raise ValueError(f"evidence[{key_name(k)}] is a {spaces[k].name}, initial holds a "
                                     f"{space_of(initial, k).name}")
                continue
            spaces[k] = ValueSpace("vector", dims[k])
            if initial.exists(k):
                try:
                    d0 = initial.atVector(k).shape[0]
                except RuntimeError:
                    d0 = None
                if d0 is not None and d0 != dims[k]:
                    raise ValueError(f"evidence[{key_name(k)}] has dimension {dims[k]}, initial has {d0}")
            continue
        space = space_of(initial, k)
        value = space.read(initial, k)
        if space.is_vector:
            vec = value
            if not np.all(np.isfinite(vec)):
                raise ValueError(f"initial value of key {key_name(k)} contains NaN or infinite values")
        else:
            vec = np.zeros(space.dim)
            charts[k] = (space, value)
        dims[k] = vec.shape[0]
        point[k] = vec
        spaces[k] = space
    return dims, point, spaces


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


def _tree_passes(state: "NBPProblem") -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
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
