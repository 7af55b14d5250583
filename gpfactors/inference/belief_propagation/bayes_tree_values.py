"""Value access for Bayes-tree NBP: each key through its ``ValueSpace``
(``gpfactors.inference.manifold.space_of``), and the belief object it gets.

The cliques work in tangent offsets ``delta`` at each key's linearization point ``base``:
``x = base + delta`` for vector and point keys, ``retract(base, delta)`` for a Pose key
(gtsam's chart). A vector or point key's belief is a ``GaussianMixture`` in its own
coordinates; a Pose key's a ``ManifoldBelief`` over the chart at ``base``.
"""

from __future__ import annotations

import numpy as np

from gpfactors.inference.manifold import ManifoldBelief, space_of
from gpfactors.inference.mixture import GaussianMixture

__all__ = ["belief_of", "chart_offset", "rotation_index", "space_of"]


def chart_offset(space, base) -> np.ndarray:
    """What a ``FactorView`` adds to a key's offsets ``delta`` to get its coordinates: the base
    vector for vector and point keys, zero for a Pose key (its view's chart is at ``base``)."""
    return np.asarray(base, dtype=np.float64) if space.is_vector else np.zeros(space.dim)


def rotation_index(space) -> np.ndarray:
    """Tangent coordinates of a key's rotation (Pose2: ``theta``; Pose3: the first three),
    empty for vector and point keys. The chart ``retract(base, delta)`` covers each pose once
    while the rotation part of ``delta`` has norm below pi; beyond it the same poses repeat."""
    return {"Pose2": np.array([2]), "Pose3": np.array([0, 1, 2])}.get(space.name, np.zeros(0, dtype=int))


def belief_of(space, base, tangent: GaussianMixture):
    """The belief of a key from the mixture ``tangent`` over its offsets at ``base``."""
    if space.is_vector:
        cov = tangent.shared_covariance if tangent.shared else tangent.covariances
        return GaussianMixture(tangent.means + np.asarray(base, dtype=np.float64), cov,
                               log_weights=tangent.log_weights)
    return ManifoldBelief(space, base, tangent)
