"""Bayes-tree NBP (``schedule="bayes_tree"``): belief propagation over the cliques of the
graph's Bayes tree, the design of mm-iSAM (Fourie et al. 2016; Caesar.jl).

GTSAM's symbolic multifrontal elimination (COLAMD, or the given ``ordering``) groups
the free keys into cliques (``bayes_tree_structure``). One upward pass sends each
clique's message over its separator to its parent; one downward pass gives every
clique its joint belief and every frontal key its marginal. The tree has no loops,
so nothing is counted twice: one pass is the whole of it.

Inside a clique:

- *Gaussian* when all of its factors are linear-Gaussian (a factor found linear at its
  initial values: gtsam's ``PriorFactorVector`` / ``BetweenFactorVector``, a
  ``LinearGaussianFactor``, any factor whose Jacobians are constant and whose error is
  the squared whitened residual) and every child message is Gaussian: exact
  information-form algebra (``bayes_tree_gaussian``), so on a linear-Gaussian graph
  every belief equals ``gtsam.Marginals`` to rounding.
- *Particles* otherwise (``bayes_tree_particles``): importance sampling over the
  clique's variables with the factors' densities (``FactorView.log_density``; gtsam's
  ``error`` for a gtsam factor) and a Laplace mixture proposal, messages kept as kernel
  density estimates. A particle clique without particle messages whose weighted draws
  fit its Laplace approximation sends that Gaussian message and takes that Gaussian
  belief (``CliqueInfo.laplace_fit``); one more pass then relinearizes those cliques at
  the first pass's means (``BayesTreeProblem.run``). On a small-noise pose graph every
  clique fits, and the beliefs match ``gtsam.Marginals`` (BENCHMARKS.md, nbp_loopy).
- ``NBPOptions.clique_mode="laplace"`` linearizes every factor at the MAP estimate
  (gtsam's Levenberg-Marquardt from ``initial``, relative and absolute error tolerances
  1e-14) and keeps every clique Gaussian: the Laplace approximation, exact where the
  factors are linear, and ``gtsam.Marginals``' own answer for nonlinear factors
  (small-noise pose graphs).

Keys are read through ``bayes_tree_values.space_of`` (tangent offsets at each key's
linearization point). A key of ``initial`` that no factor involves gets no belief
(``beliefs[key]`` raises KeyError, as for every schedule); a key whose posterior is
improper (no prior or chain of factors fixes it) is an ``ImproperPosteriorError`` (a
ValueError) naming it; ``"auto"`` then runs ``"forward-backward"``, whose weak reference
prior (``NBPOptions.prior_scale``) holds such directions.

``"auto"`` (``choose_schedule``) runs this schedule on a graph with loops whose
particle cliques have at most ``NBPOptions.clique_dim_limit`` dimensions (Gaussian
cliques of any size), ``"forward-backward"`` otherwise; ``beliefs.diagnostics.schedule``
says which ran.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import gtsam
import numpy as np

from gpfactors.factors.base import key_name
from gpfactors.inference.belief_propagation.bayes_tree_gaussian import (
    Layout,
    add_factor_information,
    add_message_information,
    eliminate,
    extend_down,
)
from gpfactors.inference.belief_propagation.bayes_tree_particles import (
    CliqueTarget,
    ParticleClique,
    kde,
)
from gpfactors.inference.belief_propagation.bayes_tree_structure import (
    Clique,
    build_cliques,
)
from gpfactors.inference.belief_propagation.bayes_tree_values import (
    belief_of,
    chart_offset,
    rotation_index,
    space_of,
)
from gpfactors.inference.belief_propagation.factor_view import FactorView
from gpfactors.inference.belief_propagation.options import NBPOptions
from gpfactors.inference.belief_propagation.problem import _check_evidence, checked_arguments
from gpfactors.inference.belief_propagation.results import Beliefs, NBPDiagnostics
from gpfactors.inference.mixture import GaussianMixture


class CliqueInfo(NamedTuple):
    """One clique of a Bayes-tree run: its keys, dimension, kind (``"gaussian"`` or
    ``"particles"``) and, for particle cliques, the effective sample size of the upward
    weights (out of ``4 n_particles`` draws), how many distinct upward draws started the
    downward chains (out of ``n_particles``) and their Metropolis acceptance rate;
    ``laplace_fit`` when its weighted draws fit its Laplace approximation, which then gives
    its message and its joint belief (no downward chains: ``distinct`` 0)."""

    frontals: tuple[int, ...]
    separator: tuple[int, ...]
    dim: int
    kind: str
    ess_up: float = float("nan")
    distinct: int = 0
    acceptance: float = float("nan")
    laplace_fit: bool = False


def factor_free_keys(graph, evidence: Mapping[int, np.ndarray]) -> dict[int, list[int]]:
    """Factor index -> its keys that are not evidence (factors with none left out)."""
    out = {}
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        free = [int(k) for k in f.keys() if int(k) not in evidence]
        if free:
            out[i] = free
    return out


def is_loopy(factor_keys: Mapping[int, Sequence[int]]) -> bool:
    """True when the factor-variable graph (unary factors left out) has a cycle."""
    parent: dict = {}

    def find(a):
        parent.setdefault(a, a)
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, keys in factor_keys.items():
        if len(keys) < 2:
            continue
        for k in keys:
            ra, rb = find(("f", i)), find(("v", k))
            if ra == rb:
                return True
            parent[ra] = rb
    return False


class BayesTreeProblem:
    """The graph seen by Bayes-tree NBP: key spaces, factor kinds, cliques (built once).

    Parameters as ``nbp``; ``ordering`` is the elimination ordering (default COLAMD).

    Attributes
    ----------
    spaces, dims, base : per free key its ``ValueSpace``, tangent dimension and
        linearization point (the initial value, or the MAP estimate with
        ``clique_mode="laplace"``).
    linear : factor index -> ``({key: A (m, d)}, b (m,))`` of each factor treated as
        linear-Gaussian, ``-0.5 ||sum_k A_k delta_k - b||^2``.
    nonlinear : factor index -> its ``ViewTerm`` for particle cliques.
    cliques : the ``Clique`` s, post-order; ``particle[i]`` whether clique i is sampled.
    loopy : whether the graph (unary factors left out) has a cycle.
    """

    def __init__(self, graph, initial, options: NBPOptions | None = None, *,
                 evidence: Mapping[int, Sequence[float]] | None = None, ordering: Sequence[int] | None = None):
        options = checked_arguments(graph, initial, options)
        self.options = options
        self._args = (graph, evidence, ordering)
        self.evidence, self.evidence_charts = _check_evidence(evidence)
        self.factor_keys = factor_free_keys(graph, self.evidence)
        self.variables = sorted({k for keys in self.factor_keys.values() for k in keys})
        if not self.variables:
            raise ValueError("graph has no unobserved variable to infer")
        self.spaces, self.dims, self.base = {}, {}, {}
        for k in self.variables:
            if not initial.exists(k):
                raise ValueError(f"a factor involves key {key_name(k)}, which initial does not give: every "
                                 "unobserved key needs an initial value")
            space = space_of(initial, k)
            self.spaces[k], self.dims[k] = space, int(space.dim)
            self.base[k] = space.read(initial, k)
        all_keys = {int(k) for i in range(graph.size()) if graph.at(i) is not None for k in graph.at(i).keys()}
        unknown_ev = [key_name(k) for k in self.evidence if k not in all_keys]
        if unknown_ev:
            raise ValueError(f"evidence names keys that no factor of the graph involves: {unknown_ev}")
        self.loopy = is_loopy(self.factor_keys)
        if options.clique_mode == "laplace":
            self._laplace_point(graph, initial)
        self.values = self._values()
        self.linear: dict[int, tuple[dict[int, np.ndarray], np.ndarray]] = {}
        self.nonlinear: dict[int, object] = {}
        for i in self.factor_keys:
            f = graph.at(i)
            view = None if options.clique_mode == "laplace" else self._view(f, i)
            if view is None or view.linear:
                self.linear[i] = self._linearized(f, i)
            else:
                self.nonlinear[i] = ViewTerm(view, {k: chart_offset(self.spaces[k], self.base[k]) for k in view.free})
        self.cliques: list[Clique] = build_cliques(self.factor_keys, self.variables, ordering)
        self.particle = []
        for c in self.cliques:
            self.particle.append(any(i in self.nonlinear for i in c.factors)
                                 or any(self.particle[ch] for ch in c.children))

    def clique_dim(self, c: Clique) -> int:
        return sum(self.dims[k] for k in c.keys)

    def max_particle_dim(self) -> int:
        """The largest dimension of a particle clique (0 when every clique is Gaussian)."""
        return max((self.clique_dim(c) for c in self.cliques if self.particle[c.index]), default=0)

    def __repr__(self) -> str:
        return (f"BayesTreeProblem({len(self.variables)} variables, {len(self.cliques)} cliques, "
                f"{sum(self.particle)} particle cliques, loopy={self.loopy})")

    # ---- setup --------------------------------------------------------------------------
    def _values(self) -> gtsam.Values:
        vals = gtsam.Values()
        for k in self.variables:
            self.spaces[k].insert(vals, k, self.base[k])
        for k, v in self.evidence.items():
            if k in self.evidence_charts:
                space, value = self.evidence_charts[k]
                space.insert(vals, k, value)
            else:
                vals.insert(k, v)
        return vals

    def _view(self, f, i: int) -> FactorView:
        """The factor seen by particle cliques: a Pose key in the chart at its base."""
        dims = {**{k: v.shape[0] for k, v in self.evidence.items()}, **self.dims}
        charts = dict(self.evidence_charts)
        point = dict(self.evidence)
        for k in self.factor_keys[i]:
            space = self.spaces[k]
            point[k] = chart_offset(space, self.base[k])
            if not space.is_vector:
                charts[k] = (space, self.base[k])
        return FactorView(f, i, dims, self.evidence, point, charts=charts)

    def _linearized(self, f, i: int) -> tuple[dict[int, np.ndarray], np.ndarray]:
        """``({free key: A (m, d)}, b (m,))`` of ``f`` linearized at ``values`` (whitened)."""
        A, b = f.linearize(self.values).jacobian()
        blocks, col = {}, 0
        for k in f.keys():
            k = int(k)
            d = self.dims[k] if k in self.dims else self.evidence[k].shape[0]
            if k not in self.evidence:
                blocks[k] = np.array(A[:, col:col + d])
            col += d
        return blocks, np.array(b)

    def _laplace_point(self, graph, initial) -> None:
        if self.evidence:
            raise ValueError("clique_mode='laplace' takes no evidence: put the observed values in the graph as "
                             "priors or use clique_mode='auto'")
        start = gtsam.Values()
        for k in self.variables:
            self.spaces[k].insert(start, k, self.base[k])
        params = gtsam.LevenbergMarquardtParams()
        params.setRelativeErrorTol(1e-14)
        params.setAbsoluteErrorTol(1e-14)
        params.setMaxIterations(200)
        result = gtsam.LevenbergMarquardtOptimizer(graph, start, params).optimize()
        for k in self.variables:
            self.base[k] = self.spaces[k].read(result, k)

    def _ridge(self, layout: Layout, scale: float) -> np.ndarray:
        """The weak ``(D, D)`` precision of a particle clique's proposal where nothing constrains a direction."""
        return _ridge_of(self, layout, scale)

    # ---- the two passes -------------------------------------------------------------------
    def run(self, rng, relinearize: bool = True) -> Beliefs:
        """One upward and one downward pass: ``Beliefs`` of every free key.

        When some particle clique fits its Laplace approximation (``CliqueInfo.laplace_fit``),
        those cliques were linearized at their own modes, which for a clique that nothing
        below anchors (a stretch of a pose graph) is its keys' initial values. Then one more
        pass runs with the keys of such cliques at the first pass's belief means (the others
        keep their linearization points), and its beliefs are returned.
        """
        t0 = time.perf_counter()
        beliefs, fitted = self._pass(rng)
        if not (relinearize and fitted):
            return beliefs
        graph, evidence, ordering = self._args
        moved = gtsam.Values()
        for k in self.variables:
            self.spaces[k].insert(moved, k, beliefs[k].mean() if k in fitted else self.base[k])
        again = BayesTreeProblem(graph, moved, self.options, evidence=evidence, ordering=ordering)
        out = again.run(rng, relinearize=False)
        d = out.diagnostics
        out.diagnostics = d._replace(seconds=(time.perf_counter() - t0,))
        return out

    def _pass(self, rng) -> tuple[Beliefs, set]:
        """The two passes: beliefs, and the keys of the particle cliques that fit their Laplace approximation."""
        t0 = time.perf_counter()
        opts = self.options
        ridge_scale = opts.null_precision / opts.prior_scale**2
        up, conds, samplers = {}, {}, {}
        for c in self.cliques:
            layout = Layout(c.keys, self.dims)
            msgs = [up[ch] for ch in c.children if up[ch] is not None]
            if not self.particle[c.index]:
                info, eta = np.zeros((layout.size, layout.size)), np.zeros(layout.size)
                for i in c.factors:
                    add_factor_information(layout, info, eta, *self.linear[i])
                for m in msgs:
                    add_message_information(layout, info, eta, m)
                conds[c.index], up[c.index] = eliminate(layout, c.frontals, c.separator, info, eta)
            else:
                target = CliqueTarget(layout, [self.linear[i] for i in c.factors if i in self.linear],
                                      [self.nonlinear[i] for i in c.factors if i in self.nonlinear], msgs,
                                      rotations={k: rotation_index(self.spaces[k]) for k in c.keys})
                pc = ParticleClique(target, c.frontals, c.separator, opts.n_particles,
                                    self._ridge(layout, ridge_scale), opts.max_newton)
                samplers[c.index] = pc
                up[c.index] = pc.upward(rng)
        joints = {}
        for c in reversed(self.cliques):
            sep = None if c.parent is None else joints[c.parent].marginal(c.separator)
            if c.index in conds:
                joints[c.index] = extend_down(Layout(c.keys, self.dims), conds[c.index], sep)
            else:
                joints[c.index] = samplers[c.index].downward(sep, rng)
        beliefs = {}
        for c in self.cliques:
            for k in c.frontals:
                m = joints[c.index].marginal([k])
                if m.particles is not None:  # a particle clique: each key's own KDE of its draws
                    tangent = kde(m.particles)
                else:
                    tangent = GaussianMixture(m.means, m.covs, log_weights=m.log_weights)
                beliefs[k] = belief_of(self.spaces[k], self.base[k], tangent)
        infos = []
        for c in self.cliques:
            pc = samplers.get(c.index)
            infos.append(CliqueInfo(c.frontals, c.separator, self.clique_dim(c),
                                    "particles" if pc is not None else "gaussian",
                                    *((pc.ess_up, pc.distinct, pc.acceptance, pc.gaussian) if pc is not None else ())))
        dt = time.perf_counter() - t0
        n_messages = sum(1 for c in self.cliques if c.parent is not None)
        diag = NBPDiagnostics(1, (0.0,), True, "bayes_tree", not self.loopy, n_messages, (dt,), {}, 0,
                              cliques=tuple(infos))
        fitted = {k for c in self.cliques if c.index in samplers and samplers[c.index].gaussian for k in c.keys}
        return Beliefs({k: beliefs[k] for k in self.variables}, diag, self.evidence), fitted


#: a particle clique's proposal holds a Pose key that nothing below fixes within this
#: many radians (rotation) and metres (translation) of its linearization point (sd): the
#: chart's densities repeat beyond pi, and in the chart the relative constraints of a pose
#: graph bend with a common rotation and translation
ROTATION_SD = 0.05
TRANSLATION_SD = 0.5


def _ridge_of(problem, layout: Layout, scale: float) -> np.ndarray:
    diag = np.full(layout.size, scale)
    for k in layout.keys:
        space = problem.spaces[k]
        if space.is_vector:
            continue
        block = layout.slice(k)
        diag[block] = max(scale, TRANSLATION_SD**-2)
        diag[block.start + rotation_index(space)] = max(scale, ROTATION_SD**-2)
    return np.diag(diag)


class ViewTerm:
    """A factor that is not linear-Gaussian as a particle-clique term: its ``FactorView`` at
    the keys' offsets ``delta`` (coordinates ``offset + delta``, see ``chart_offset``)."""

    def __init__(self, view: FactorView, offsets: Mapping[int, np.ndarray]):
        self.view = view
        self.keys = list(view.free)
        self.offsets = dict(offsets)

    def log_density(self, batch: Mapping[int, np.ndarray]) -> np.ndarray:
        return self.view.log_density({k: self.offsets[k] + batch[k] for k in self.keys})

    def residual_jacobian(self, point: Mapping[int, np.ndarray]):
        r, jac = self.view.residual({k: (self.offsets[k] + point[k])[None, :] for k in self.keys}, jacobians=True)
        return r[0], {k: jac[k][0] for k in self.keys}


def choose_schedule(graph, initial, options: NBPOptions, evidence=None, ordering=None):
    """The schedule ``"auto"`` runs, and the ``BayesTreeProblem`` when it is ``"bayes_tree"``.

    A graph without loops: ``"forward-backward"`` (exact BP on a tree). A graph with
    loops: ``"bayes_tree"`` when its particle cliques have at most
    ``options.clique_dim_limit`` dimensions, else ``"forward-backward"``.
    """
    if not isinstance(graph, gtsam.NonlinearFactorGraph) or not isinstance(initial, gtsam.Values):
        return "forward-backward", None  # NBPProblem names the bad argument
    ev, _ = _check_evidence(evidence)
    if not is_loopy(factor_free_keys(graph, ev)):
        return "forward-backward", None
    problem = BayesTreeProblem(graph, initial, options, evidence=evidence, ordering=ordering)
    if problem.max_particle_dim() <= options.clique_dim_limit:
        return "bayes_tree", problem
    return "forward-backward", None


__all__ = ["BayesTreeProblem", "CliqueInfo", "choose_schedule", "is_loopy"]
