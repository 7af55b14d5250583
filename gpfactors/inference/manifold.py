"""The value types NBP handles, as manifolds: ``space_of(values, key) -> ValueSpace``.

A ``ValueSpace`` is what inference needs of a key's type: its tangent dimension,
reading and writing it in a ``gtsam.Values``, and gtsam's own chart,
``retract(base, xi)`` / ``local(base, value)`` (``localCoordinates``). Supported:

``"vector"``
    A dynamic ``gtsam`` vector (what ``Values.insert(key, ndarray)`` stores):
    ``retract(base, xi) = base + xi``, ``local(base, x) = x - base``.
``"Point2"``, ``"Point3"``
    gtsam's point types (numpy arrays in Python; ``Values.insertPoint3`` stores a
    ``Point3``); the chart is the same as for vectors.
``"Pose2"``, ``"Pose3"``
    ``retract(base, xi) = base * Exp(xi)`` (gtsam's ``retract``), ``local(base, p) =
    Log(base^-1 p)``; tangent order is gtsam's (Pose2: ``x, y, theta``; Pose3:
    rotation then translation).

``ManifoldBelief`` is a belief over a Pose key: a ``GaussianMixture`` in the chart
``xi -> retract(base, xi)`` at a fixed ``base``, with ``mean()`` the gtsam type,
``sample(n, rng)`` a list of them and ``covariance()`` in the tangent space at the
mean (the convention of ``gtsam.Marginals.marginalCovariance``).
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np

from gpfactors.inference.mixture import GaussianMixture

__all__ = ["SPACE_NAMES", "ManifoldBelief", "ValueSpace", "space_named", "space_of"]

SPACE_NAMES = ("vector", "Point2", "Point3", "Pose2", "Pose3")


def _as_vector(x) -> np.ndarray:
    return np.atleast_1d(np.asarray(x, dtype=np.float64))


class ValueSpace:
    """One value type as a manifold: chart, reading and writing (see the module docstring).

    Attributes
    ----------
    name : one of ``SPACE_NAMES``.
    dim : tangent dimension (for ``"vector"``, the length of the vector it was read from).
    is_vector : True for ``"vector"``, ``"Point2"``, ``"Point3"`` (values are ``(dim,)``
        arrays and the chart is addition).
    """

    def __init__(self, name: str, dim: int):
        if name not in SPACE_NAMES:
            raise ValueError(f"name must be one of {SPACE_NAMES}, got {name!r}")
        self.name = name
        self.dim = int(dim)
        self.is_vector = name in ("vector", "Point2", "Point3")
        self._type = {"Pose2": gtsam.Pose2, "Pose3": gtsam.Pose3}.get(name)

    def __repr__(self) -> str:
        return f"ValueSpace({self.name!r}, dim={self.dim})"

    def __eq__(self, other) -> bool:
        return isinstance(other, ValueSpace) and (self.name, self.dim) == (other.name, other.dim)

    def __hash__(self) -> int:
        return hash((self.name, self.dim))

    # ---- gtsam.Values ---------------------------------------------------------------
    def read(self, values: gtsam.Values, key: int):
        """The value of ``key``: ``(dim,)`` array for vector types, else the gtsam object."""
        key = int(key)
        if self.name == "vector":
            return _as_vector(values.atVector(key))
        if self.name == "Point2":
            return _as_vector(values.atPoint2(key))
        if self.name == "Point3":
            return _as_vector(values.atPoint3(key))
        return getattr(values, f"at{self.name}")(key)

    def check(self, value, what: str = "value"):
        """``value`` as this space's type (ValueError naming ``what`` otherwise)."""
        if self.is_vector:
            arr = _as_vector(value)
            if arr.shape != (self.dim,):
                raise ValueError(f"{what} must be a {self.name} of dimension {self.dim}, got shape {arr.shape}")
            return arr
        if not isinstance(value, self._type):
            raise ValueError(f"{what} must be a gtsam.{self.name}, got {type(value).__name__}")
        return value

    def insert(self, values: gtsam.Values, key: int, value) -> None:
        """Insert ``value`` at ``key`` (``Point3`` via ``insertPoint3``; ``Point2`` as a vector,
        which gtsam reads back as a ``Point2``)."""
        value = self.check(value)
        if self.name == "Point3":
            values.insertPoint3(int(key), value)
        else:
            values.insert(int(key), value)

    def update(self, values: gtsam.Values, key: int, value) -> None:
        """Overwrite the value at ``key`` (same type)."""
        values.update(int(key), value)

    # ---- chart -----------------------------------------------------------------------
    def local(self, base, value) -> np.ndarray:
        """gtsam ``localCoordinates``: ``(dim,)`` tangent vector at ``base`` towards ``value``."""
        if self.is_vector:
            return _as_vector(value) - _as_vector(base)
        return np.asarray(base.localCoordinates(value), dtype=np.float64)

    def retract(self, base, xi):
        """gtsam ``retract``: the value ``xi: (dim,)`` away from ``base`` in its tangent space."""
        xi = _as_vector(xi)
        if self.is_vector:
            return _as_vector(base) + xi
        return base.retract(xi)

    def local_many(self, base, values: Sequence) -> np.ndarray:
        """``local(base, v)`` for each of n values: ``(n, dim)``."""
        if self.is_vector:
            return np.asarray(values, dtype=np.float64).reshape(-1, self.dim) - _as_vector(base)
        out = np.empty((len(values), self.dim))
        for i, v in enumerate(values):
            out[i] = base.localCoordinates(v)
        return out

    def retract_many(self, base, xi: np.ndarray) -> list:
        """``retract(base, xi_i)`` for ``xi: (n, dim)``: a list of n values."""
        xi = np.asarray(xi, dtype=np.float64).reshape(-1, self.dim)
        if self.is_vector:
            return list(_as_vector(base) + xi)
        return [base.retract(row) for row in xi]

    def chart_jacobian(self, base, xi: np.ndarray) -> np.ndarray:
        """``d local(p, retract(base, xi + d)) / dd`` at ``d = 0``, ``p = retract(base, xi)``:
        ``(n, dim, dim)`` for ``xi: (n, dim)`` (identity for vector types; gtsam's
        ``ExpmapDerivative(xi)`` for poses, whose retract is ``base * Exp(xi)``).

        A factor's Jacobian from ``linearize`` (in the tangent space at p) times it is the
        Jacobian in the chart at ``base``.
        """
        xi = np.asarray(xi, dtype=np.float64).reshape(-1, self.dim)
        if self.is_vector:
            return np.broadcast_to(np.eye(self.dim), (xi.shape[0], self.dim, self.dim))
        return np.array([self._type.ExpmapDerivative(row) for row in xi])

    def mean(self, values: Sequence, weights: np.ndarray | None = None, start=None, iterations: int = 20,
             tol: float = 1e-10):
        """Weighted tangent-space (Karcher) mean of n values by iterated retract:
        ``m <- retract(m, sum_i w_i local(m, v_i))`` from ``start`` (default the first value)
        until the step is below ``tol``. Vector types: the weighted average."""
        n = len(values)
        w = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, dtype=np.float64) / np.sum(weights)
        if self.is_vector:
            return w @ np.asarray(values, dtype=np.float64).reshape(n, self.dim)
        m = values[int(np.argmax(w))] if start is None else start
        for _ in range(iterations):
            step = w @ self.local_many(m, values)
            m = m.retract(step)
            if np.linalg.norm(step) < tol:
                break
        return m


def space_named(name: str, dim: int | None = None) -> ValueSpace:
    """The space called ``name`` (``dim`` needed for ``"vector"`` only)."""
    fixed = {"Point2": 2, "Point3": 3, "Pose2": 3, "Pose3": 6}
    if name == "vector":
        if dim is None:
            raise ValueError("a vector space needs its dimension")
        return ValueSpace("vector", dim)
    if name not in fixed:
        raise ValueError(f"name must be one of {SPACE_NAMES}, got {name!r}")
    return ValueSpace(name, fixed[name])


def _type_name(values: gtsam.Values, key: int) -> str:
    """The gtsam type stored at ``key`` (found by trying ``Values.at*``), or ``"unknown type"``."""
    for attr in sorted(a for a in dir(values) if a.startswith("at") and a != "atVector"):
        try:
            getattr(values, attr)(key)
        except (RuntimeError, TypeError, ValueError):
            continue
        return attr[2:]
    return "unknown type"


def space_of(values: gtsam.Values, key) -> ValueSpace:
    """The ``ValueSpace`` of ``values[key]``.

    A dynamic vector (``Values.insert(key, ndarray)``) is ``"vector"`` (the ``Point2`` /
    ``Point3`` factors of gtsam read it as a point); a stored ``Point3`` (``insertPoint3``)
    ``"Point3"``, a stored ``Point2`` ``"Point2"``; ``Pose2``, ``Pose3`` themselves.
    ValueError naming the key and its type for any other type; KeyError when ``values``
    has no ``key``.
    """
    key = int(key)
    name = gtsam.DefaultKeyFormatter(key)
    if not values.exists(key):
        raise KeyError(f"values has no key {name}")
    for pose in ("Pose2", "Pose3"):
        try:
            getattr(values, f"at{pose}")(key)
        except RuntimeError:
            continue
        return space_named(pose)
    try:
        vec = _as_vector(values.atVector(key))
    except RuntimeError:
        vec = None
    if vec is not None:
        return ValueSpace("vector", vec.shape[0])
    for point in ("Point3", "Point2"):
        try:
            getattr(values, f"at{point}")(key)
        except RuntimeError:
            continue
        return space_named(point)
    raise ValueError(f"key {name} holds a {_type_name(values, key)}, an unsupported value type: supported are "
                     f"vectors, Point2, Point3, Pose2 and Pose3")


class ManifoldBelief:
    """A belief over a Pose key: ``chart``, a ``GaussianMixture`` over ``xi`` with the value
    ``retract(base, xi)``.

    Parameters
    ----------
    space : ValueSpace (``"Pose2"`` or ``"Pose3"``).
    base : the chart's base value (gtsam type).
    chart : GaussianMixture of dimension ``space.dim``.
    """

    def __init__(self, space: ValueSpace, base, chart: GaussianMixture):
        if chart.dim != space.dim:
            raise ValueError(f"chart has dimension {chart.dim}, {space.name} has {space.dim}")
        self.space, self.base, self.chart = space, base, chart
        self._mean = None

    def __repr__(self) -> str:
        return f"ManifoldBelief({self.space.name}, {self.chart.n_components} components)"

    @property
    def dim(self) -> int:
        return self.space.dim

    @property
    def n_components(self) -> int:
        return self.chart.n_components

    def mean(self):
        """The weighted tangent-space mean of the component centres (gtsam type)."""
        if self._mean is None:
            c = self.chart
            start = self.space.retract(self.base, c.mean())
            centres = self.space.retract_many(self.base, c.means)
            self._mean = self.space.mean(centres, c.weights, start=start)
        return self._mean

    def covariance(self) -> np.ndarray:
        """``(dim, dim)`` covariance in the tangent space at ``mean()``: the spread of the
        component centres there plus their kernels carried over by the chart's Jacobian."""
        m = self.mean()
        c = self.chart
        d = self.space.local_many(m, self.space.retract_many(self.base, c.means))
        w = c.weights
        spread = (d * w[:, None]).T @ d
        # d local(m, retract(base, xi)) / dxi at xi = local(base, m) carries the chart's kernels
        xm = self.space.local(self.base, m)
        J = self.space.chart_jacobian(self.base, xm[None])[0]
        kernel = c.shared_covariance if c.shared else np.einsum("n,nij->ij", w, c.covariances)
        cov = spread + J @ kernel @ J.T
        return 0.5 * (cov + cov.T)

    def sample(self, n: int, rng, balanced: bool = False) -> list:
        """n draws, a list of gtsam values."""
        return self.space.retract_many(self.base, self.chart.sample(n, rng, balanced=balanced))

    def sample_tangent(self, n: int, rng, at=None) -> np.ndarray:
        """n draws as ``(n, dim)`` tangent vectors at ``at`` (default ``mean()``)."""
        at = self.mean() if at is None else at
        return self.space.local_many(at, self.sample(n, rng))

    def logpdf(self, values: Sequence) -> np.ndarray:
        """Log density of the chart mixture at ``local(base, v)`` for each value: ``(n,)``
        (a density over the chart coordinates)."""
        return self.chart.logpdf(self.space.local_many(self.base, values))

    def mode(self, n_starts: int = 32):
        """The chart mixture's mode, retracted (gtsam type)."""
        return self.space.retract(self.base, self.chart.mode(n_starts=n_starts))

    def effective_sample_size(self) -> float:
        return self.chart.effective_sample_size()
