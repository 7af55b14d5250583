"""A graph's ``error`` and ``linearize`` with stackable gpfactors factors evaluated in stacks.

``GraphEvaluator`` is what :func:`gpfactors.inference.optimize` linearizes with: factors
that share one residual function (equal stacking signature, see
``gpfactors.factors.base``) are evaluated together, one vectorised call per stack, and
turned into whitened ``gtsam.JacobianFactor`` s from Python; every other factor goes
through ``graph.linearize`` / ``graph.error``.
"""

from __future__ import annotations

import gtsam
import numpy as np

from gpfactors.factors.base import StackedFactors, key_name, stack_factors

#: gtsam.JacobianFactor's Python constructors take at most this many keys
MAX_STACKED_KEYS = 3


def check_graph_inputs(graph, initial) -> tuple[dict[int, int], list[int]]:
    """``initial``'s key -> dimension and the graph's keys; ValueError on bad input."""
    if not isinstance(graph, gtsam.NonlinearFactorGraph):
        raise ValueError(f"graph must be a gtsam.NonlinearFactorGraph, got {type(graph).__name__}")
    if not isinstance(initial, gtsam.Values):
        raise ValueError(f"initial must be a gtsam.Values, got {type(initial).__name__}")
    graph_keys = list(graph.keyVector())
    missing = [k for k in graph_keys if not initial.exists(k)]
    if missing:
        names = ", ".join(key_name(k) for k in missing[:10])
        more = f" (and {len(missing) - 10} more)" if len(missing) > 10 else ""
        raise ValueError(f"initial has no value for key(s) {names}{more} used by graph")
    return dict(initial.dims()), graph_keys


class GraphEvaluator:
    """``error`` and ``linearize`` of a graph, with stackable gpfactors factors evaluated in stacks.

    Equal to ``graph.error(values)`` and ``graph.linearize(values)`` (up to round-off and
    the order of the linear factors). Stacks need vector-valued keys; factors with more
    than three keys or stacks of a single factor go through gtsam unchanged.
    """

    def __init__(self, graph: gtsam.NonlinearFactorGraph, stack: bool = True):
        factors = [graph.at(i) for i in range(graph.size())]
        factors = [f for f in factors if f is not None]
        if stack:
            stacks, rest = stack_factors(f for f in factors if len(f.keys()) <= MAX_STACKED_KEYS)
            rest += [f for f in factors if len(f.keys()) > MAX_STACKED_KEYS]
            singles = [s for s in stacks if len(s.factors) < 2]
            self.stacks: list[StackedFactors] = [s for s in stacks if len(s.factors) >= 2]
            rest += [f for s in singles for f in s.factors]
        else:
            self.stacks, rest = [], factors
        if self.stacks:
            self.rest = gtsam.NonlinearFactorGraph()
            for f in rest:
                self.rest.add(f)
        else:
            self.rest = graph
        # the stacked factors' keys, grouped by dimension: key -> row of a (n_d, d) array
        by_dim: dict[int, list[int]] = {}
        for st in self.stacks:
            for slot, d in enumerate(st.dims):
                by_dim.setdefault(d, []).extend(st.keys[:, slot].tolist())
        self._keys_by_dim = {d: list(dict.fromkeys(keys)) for d, keys in by_dim.items()}
        row = {d: {k: i for i, k in enumerate(keys)} for d, keys in self._keys_by_dim.items()}
        self._slot_rows = [
            [np.array([row[d][k] for k in st.keys[:, slot]], dtype=np.intp) for slot, d in enumerate(st.dims)]
            for st in self.stacks
        ]
        self._unit = {}
        for st in self.stacks:
            m = st.representative.residual_dim
            self._unit.setdefault(m, gtsam.noiseModel.Unit.Create(m))

    @property
    def stacked_factor_count(self) -> int:
        """How many factors are evaluated in stacks."""
        return sum(len(st.factors) for st in self.stacks)

    def _slots(self, values: gtsam.Values):
        arrays = {}
        for d, keys in self._keys_by_dim.items():
            out = np.empty((len(keys), d))
            for i, k in enumerate(keys):
                try:
                    out[i] = values.atVector(k)
                except RuntimeError as err:
                    raise ValueError(f"values has no vector entry for key {key_name(k)}: {err}") from None
            arrays[d] = out
        for st, rows in zip(self.stacks, self._slot_rows):
            yield st, [arrays[d][r] for d, r in zip(st.dims, rows)]

    @staticmethod
    def _check(st: StackedFactors, r: np.ndarray) -> None:
        if not np.isfinite(r).all():
            bad = int(np.flatnonzero(~np.isfinite(r).all(axis=1))[0])
            f = st.factors[bad]
            names = [key_name(k) for k in f.key_list]
            own = getattr(f, "name", None)
            what = type(f).__name__ if own is None else f"{type(f).__name__} {own!r}"
            raise ValueError(f"{what} on keys {names} has a non-finite residual")

    def error(self, values: gtsam.Values) -> float:
        """``graph.error(values)``."""
        total = float(self.rest.error(values))
        for st, slots in self._slots(values):
            r, _ = st.residual(slots)
            self._check(st, r)
            total += 0.5 * float(np.einsum("fm,fm->", r, r))
        return total

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        """``graph.linearize(values)``: whitened JacobianFactors, stacked ones built from Python."""
        linear = self.rest.linearize(values)
        if not self.stacks:
            return linear
        for st, slots in self._slots(values):
            r, jac = st.residual(slots, jacobians=True)
            self._check(st, r)
            b = -r
            model = self._unit[r.shape[1]]
            keys = st.keys.tolist()
            if len(jac) == 1:
                (J0,) = jac
                for i, k in enumerate(keys):
                    linear.push_back(gtsam.JacobianFactor(k[0], J0[i], b[i], model))
            elif len(jac) == 2:
                J0, J1 = jac
                for i, k in enumerate(keys):
                    linear.push_back(gtsam.JacobianFactor(k[0], J0[i], k[1], J1[i], b[i], model))
            else:
                J0, J1, J2 = jac
                for i, k in enumerate(keys):
                    linear.push_back(gtsam.JacobianFactor(k[0], J0[i], k[1], J1[i], k[2], J2[i], b[i], model))
        return linear
