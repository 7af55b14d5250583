"""Value access for Bayes-tree NBP: one ``ValueSpace`` per key, and the beliefs it returns.

Every key is handled through ``space_of(values, key)`` (``name``, ``dim``, ``read``,
``insert``, ``local``, ``retract``, ``local_many``, ``retract_many``), so the cliques
work in tangent offsets at each key's linearization point and only this module knows
how a value is stored. Vector keys are ``x = x0 + delta``.

A vector key's belief is a ``GaussianMixture`` in the key's own coordinates; a key of
another space gets a ``TangentBelief``.
"""

from __future__ import annotations

import gtsam
import numpy as np

from gpfactors.factors.base import key_name
from gpfactors.inference.mixture import GaussianMixture


class VectorSpace:
    """The space of a vector-valued key: ``local(a, b) = b - a``, ``retract(a, xi) = a + xi``."""

    name = "vector"

    def __init__(self, dim: int):
        self.dim = int(dim)

    def read(self, values: gtsam.Values, key: int) -> np.ndarray:
        return np.atleast_1d(np.asarray(values.atVector(key), dtype=np.float64))

    def insert(self, values: gtsam.Values, key: int, value) -> None:
        values.insert(key, np.asarray(value, dtype=np.float64))

    def local(self, base, value) -> np.ndarray:
        return np.asarray(value, dtype=np.float64) - np.asarray(base, dtype=np.float64)

    def retract(self, base, xi) -> np.ndarray:
        return np.asarray(base, dtype=np.float64) + np.asarray(xi, dtype=np.float64)

    def local_many(self, base, values_list) -> np.ndarray:
        return np.asarray(values_list, dtype=np.float64).reshape(-1, self.dim) - np.asarray(base, dtype=np.float64)

    def retract_many(self, base, xi) -> list:
        return list(np.asarray(base, dtype=np.float64) + np.asarray(xi, dtype=np.float64))


def _vector_space_of(values: gtsam.Values, key: int):
    try:
        vec = values.atVector(key)
    except RuntimeError:
        raise ValueError(f"initial value of key {key_name(key)} is not a vector: this NBP handles vector-valued "
                         "keys") from None
    return VectorSpace(np.atleast_1d(np.asarray(vec)).shape[0])


try:  # the manifold spaces (Pose2, Pose3, Point2, Point3) where available
    from gpfactors.inference.manifold import space_of as _space_of
except ImportError:  # pragma: no cover - vector keys only
    _space_of = _vector_space_of


def space_of(values: gtsam.Values, key: int):
    """The ``ValueSpace`` of ``key`` in ``values`` (ValueError naming the key and type when unsupported)."""
    return _space_of(values, int(key))


class TangentBelief:
    """The belief of a key on a manifold: a ``GaussianMixture`` over tangent offsets at ``base``.

    ``mean()`` is a value of the key's type (the retraction of the offsets' mean);
    ``covariance()`` is in the tangent space at that mean, ``(dim, dim)``, as
    ``gtsam.Marginals.marginalCovariance`` reports it (components are moved to the
    mean's chart by their means; their kernels are kept as they are); ``sample(n, rng)``
    a list of n values.
    """

    def __init__(self, space, base, tangent: GaussianMixture):
        self.space, self.base, self.tangent = space, base, tangent

    @property
    def n_components(self) -> int:
        return self.tangent.n_components

    @property
    def dim(self) -> int:
        return self.tangent.dim

    def mean(self):
        return self.space.retract(self.base, self.tangent.mean())

    def _at_mean(self) -> GaussianMixture:
        centre = self.mean()
        means = self.space.local_many(centre, self.space.retract_many(self.base, self.tangent.means))
        cov = self.tangent.shared_covariance if self.tangent.shared else self.tangent.covariances
        return GaussianMixture(means, cov, log_weights=self.tangent.log_weights)

    def covariance(self) -> np.ndarray:
        if self.tangent.n_components == 1:
            return self.tangent.covariance()
        return self._at_mean().covariance()

    def sample(self, n: int, rng) -> list:
        return self.space.retract_many(self.base, self.tangent.sample(n, rng))

    def __repr__(self) -> str:
        return f"TangentBelief({self.space.name}, {self.tangent.n_components} components)"


def belief_of(space, base, tangent: GaussianMixture):
    """The belief object of a key: a ``GaussianMixture`` (vector) or a ``TangentBelief``."""
    if space.name == "vector":
        cov = tangent.shared_covariance if tangent.shared else tangent.covariances
        return GaussianMixture(tangent.means + np.asarray(base, dtype=np.float64), cov,
                               log_weights=tangent.log_weights)
    return TangentBelief(space, base, tangent)
