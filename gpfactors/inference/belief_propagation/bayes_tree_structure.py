"""The cliques of a factor graph's Bayes tree, from GTSAM's symbolic multifrontal elimination.

``build_cliques(factor_keys, variables, ordering)`` eliminates the symbolic graph (one
``gtsam.SymbolicFactor`` per factor, over its free keys) with COLAMD or a given
elimination ordering and returns the cliques leaves first (post-order), each with its
frontal keys, its separator (the parent's keys it is conditioned on), its parent and
children, and the factors assigned to it: a factor belongs to the clique of its
earliest-eliminated key, so all of its keys are among that clique's frontals and
separator.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import gtsam

from gpfactors.factors.base import key_name


@dataclass
class Clique:
    """One clique of the Bayes tree.

    index : position in the post-order list (children before parents).
    frontals : keys eliminated in this clique.
    separator : keys of the parent the frontals are conditioned on (empty at a root).
    parent : index of the parent clique, or None at a root.
    children : indices of the child cliques.
    factors : indices of the factors assigned to the clique.
    """

    index: int
    frontals: tuple[int, ...]
    separator: tuple[int, ...]
    parent: int | None = None
    children: list[int] = field(default_factory=list)
    factors: list[int] = field(default_factory=list)

    @property
    def keys(self) -> tuple[int, ...]:
        """Frontals then separator: the clique's variables in the order of its vector."""
        return self.frontals + self.separator


def elimination_ordering(factor_keys: Mapping[int, Sequence[int]], variables: Sequence[int],
                         ordering: Sequence[int] | None) -> list[int]:
    """The elimination order: ``ordering`` when given (checked), else COLAMD on the symbolic graph."""
    if ordering is not None:
        order = [int(k) for k in ordering]
        known = set(variables)
        unknown = [key_name(k) for k in order if k not in known]
        if unknown:
            raise ValueError(f"ordering names keys that are not unobserved variables of the graph: {unknown}")
        missing = [key_name(k) for k in variables if k not in set(order)]
        if missing:
            raise ValueError(f"ordering must list every unobserved variable, missing {missing}")
        if len(set(order)) != len(order):
            raise ValueError("ordering lists a key twice")
        return order
    graph = _symbolic(factor_keys)
    colamd = gtsam.Ordering.ColamdSymbolicFactorGraph(graph)
    return [int(colamd.at(i)) for i in range(colamd.size())]


def build_cliques(factor_keys: Mapping[int, Sequence[int]], variables: Sequence[int],
                  ordering: Sequence[int] | None = None) -> list[Clique]:
    """The Bayes tree's cliques, post-order (every child before its parent).

    ``factor_keys`` maps a factor index to its free keys (one or more); ``variables``
    lists every free key, each in some factor.
    """
    order = elimination_ordering(factor_keys, variables, ordering)
    graph = _symbolic(factor_keys)
    gorder = gtsam.Ordering()
    for k in order:
        gorder.push_back(k)
    tree = graph.eliminateMultifrontal(gorder)
    by_first: dict[int, Clique] = {}
    parent_first: dict[int, int | None] = {}
    for k in order:
        gclique = tree[k]
        cond = gclique.conditional()
        first = int(cond.firstFrontalKey())
        if first in by_first:
            continue
        keys = [int(x) for x in cond.keys()]
        nf = int(cond.nrFrontals())
        by_first[first] = Clique(-1, tuple(keys[:nf]), tuple(keys[nf:]))
        parent = gclique.parent()
        parent_first[first] = None if parent is None else int(parent.conditional().firstFrontalKey())
    children: dict[int | None, list[int]] = {}
    for first, pf in parent_first.items():
        children.setdefault(pf, []).append(first)
    post: list[int] = []

    def visit(first: int) -> None:
        stack = [(first, False)]
        while stack:
            node, done = stack.pop()
            if done:
                post.append(node)
                continue
            stack.append((node, True))
            for ch in reversed(children.get(node, [])):
                stack.append((ch, False))

    roots = sorted(children.get(None, []), key=lambda f: order.index(f))
    for r in roots:
        visit(r)
    index = {first: i for i, first in enumerate(post)}
    cliques = []
    for i, first in enumerate(post):
        c = by_first[first]
        c.index = i
        pf = parent_first[first]
        c.parent = None if pf is None else index[pf]
        c.children = [index[ch] for ch in children.get(first, [])]
        cliques.append(c)
    home = {}
    for c in cliques:
        for k in c.frontals:
            home[k] = c.index
    position = {k: i for i, k in enumerate(order)}
    for fi, keys in factor_keys.items():
        first = min(keys, key=lambda k: position[k])
        cliques[home[first]].factors.append(fi)
    return cliques


def _symbolic(factor_keys: Mapping[int, Sequence[int]]) -> gtsam.SymbolicFactorGraph:
    graph = gtsam.SymbolicFactorGraph()
    for keys in factor_keys.values():
        graph.push_back(gtsam.SymbolicFactor.FromKeys(gtsam.KeyVector([int(k) for k in keys])))
    return graph
