"""The factor contract shared by every gpfactors factor.

A ``BatchedFactor`` *is* a ``gtsam.CustomFactor``: add it to an ordinary
``gtsam.NonlinearFactorGraph`` and GTSAM's optimizers, ``gtsam.Marginals`` and
``gpfactors.inference.optimize`` use it like any other factor. Every subclass writes
its math once, vectorized over S particles, in ``residual(batch, jacobians)``; the
gtsam callback is that same code with S = 1.

Conventions
-----------
- The residual is *whitened*: the factor's noise model is ``noiseModel.Unit`` and
  ``error(values) = 0.5 * ||r||^2``. Covariances (fixed or input dependent) are
  folded into ``r`` by the subclass.
- ``batch`` maps each key of the factor to an ``(S, dim)`` float64 array.
- ``log_potential(batch) = -0.5 * ||r||^2`` per particle, shape ``(S,)``: exactly
  ``-error`` (the same constants), so weights from it and from gtsam agree.
- A factor that is a conditional density of some of its keys lists them in
  ``sample_targets`` and implements ``sample(target_key, batch, rng)``, drawing the
  target given the other keys (``batch`` then need not contain the target).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import gtsam
import numpy as np


def key_name(key: int) -> str:
    """Human-readable name of a gtsam key (``x3`` for ``X(3)``, else the integer)."""
    return gtsam.DefaultKeyFormatter(key)


class BatchedFactor(gtsam.CustomFactor):
    """Base class: a ``gtsam.CustomFactor`` with a batched, vectorized view.

    Parameters
    ----------
    keys : sequence of int
        The factor's gtsam keys, in the order the residual uses them.
    dims : sequence of int
        The dimension of each key's vector value, same order.
    residual_dim : int
        Length m of the whitened residual ``r``.
    """

    #: keys this factor can ``sample`` as a conditional density (empty: none)
    sample_targets: tuple[int, ...] = ()

    def __init__(self, keys: Sequence[int], dims: Sequence[int], residual_dim: int):
        keys = [int(k) for k in keys]
        dims = [int(d) for d in dims]
        if len(keys) != len(dims):
            raise ValueError(f"keys and dims must have equal length, got {len(keys)} and {len(dims)}")
        if len(set(keys)) != len(keys):
            raise ValueError(f"keys must be distinct, got {[key_name(k) for k in keys]}")
        if any(d < 1 for d in dims):
            raise ValueError(f"dims must be positive, got {dims}")
        if residual_dim < 1:
            raise ValueError(f"residual_dim must be positive, got {residual_dim}")
        self.key_list: tuple[int, ...] = tuple(keys)
        self.key_dims: dict[int, int] = dict(zip(keys, dims))
        self.residual_dim = int(residual_dim)
        super().__init__(gtsam.noiseModel.Unit.Create(self.residual_dim), keys, self._gtsam_error)

    # ---- to implement -------------------------------------------------------------
    def residual(
        self, batch: Mapping[int, np.ndarray], jacobians: bool = False
    ) -> tuple[np.ndarray, list[np.ndarray] | None]:
        """Whitened residual for S particles.

        Returns ``r`` of shape ``(S, m)`` and, when ``jacobians`` is true, a list with one
        ``(S, m, dim_k)`` array per key (in ``key_list`` order), else None.
        """
        raise NotImplementedError

    def sample(self, target_key: int, batch: Mapping[int, np.ndarray], rng: np.random.Generator) -> np.ndarray:
        """Draw ``target_key`` given the factor's other keys: ``(S, dim_target)``."""
        raise NotImplementedError(f"{type(self).__name__} is not a conditional density of {key_name(target_key)}")

    # ---- provided ---------------------------------------------------------------
    def log_potential(self, batch: Mapping[int, np.ndarray]) -> np.ndarray:
        """``-error`` for each of S particles: ``(S,)``. ``batch[key]`` is ``(S, dim)``."""
        r, _ = self.residual(self.check_batch(batch))
        return -0.5 * np.einsum("sm,sm->s", r, r)

    def check_batch(self, batch: Mapping[int, np.ndarray], keys: Sequence[int] | None = None) -> dict[int, np.ndarray]:
        """Validate ``batch`` for ``keys`` (default: all of the factor's keys).

        Returns a dict of float64 ``(S, dim)`` arrays; raises ValueError naming the key
        on a missing key, wrong shape, mismatched particle counts or non-finite values.
        """
        keys = self.key_list if keys is None else keys
        if not isinstance(batch, Mapping):
            raise ValueError(f"batch must map keys to (S, dim) arrays, got {type(batch).__name__}")
        out: dict[int, np.ndarray] = {}
        count = None
        for key in keys:
            if key not in batch:
                raise ValueError(f"batch has no entry for key {key_name(key)} of {type(self).__name__}")
            arr = np.asarray(batch[key], dtype=np.float64)
            dim = self.key_dims[key]
            if arr.ndim == 1 and dim == 1:
                arr = arr[:, None]
            if arr.ndim != 2 or arr.shape[1] != dim:
                raise ValueError(f"batch[{key_name(key)}] must have shape (S, {dim}), got {arr.shape}")
            if count is None:
                count = arr.shape[0]
            elif arr.shape[0] != count:
                raise ValueError(
                    f"batch[{key_name(key)}] has {arr.shape[0]} particles, other keys have {count}"
                )
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"batch[{key_name(key)}] contains NaN or infinite values")
            out[key] = arr
        return out

    def values_batch(self, values: gtsam.Values) -> dict[int, np.ndarray]:
        """The factor's keys read from a ``gtsam.Values`` as a batch with S = 1."""
        out = {}
        for key in self.key_list:
            if not values.exists(key):
                raise ValueError(f"values has no entry for key {key_name(key)} of {type(self).__name__}")
            out[key] = np.atleast_1d(values.atVector(key)).astype(np.float64)[None, :]
        return out

    def _gtsam_error(self, this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        # The per-callback hot path of graph.linearize / graph.error (S = 1): read the
        # values directly, skip the generic batch validation, check the result once.
        batch = {}
        for key in self.key_list:
            try:
                batch[key] = values.atVector(key)[None]
            except RuntimeError as err:
                raise ValueError(
                    f"values has no vector entry for key {key_name(key)} of {type(self).__name__}: {err}"
                ) from None
        r, jac = self.residual(batch, jacobians=H is not None)
        r = r[0]
        if not math.isfinite(r @ r):
            bad = [key_name(k) for k in self.key_list if not np.isfinite(batch[k]).all()]
            where = f"values of {bad}" if bad else "finite values"
            raise ValueError(f"{type(self).__name__} residual is not finite at {where}")
        if H is not None:
            for i, block in enumerate(jac):
                H[i] = block[0]
        return r


def repeat_block(block: np.ndarray, count: int) -> np.ndarray:
    """A read-only ``(count, *block.shape)`` view of ``block`` repeated (no copy)."""
    return block[None] if count == 1 else np.broadcast_to(block, (count, *block.shape))
