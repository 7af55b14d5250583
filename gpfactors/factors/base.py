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

The hooks
---------
``residual`` is the one method a subclass must write. Every other hook is declared on
``BatchedFactor`` with a default, so inference calls it on any factor:

``sample_targets`` / ``sample(target_key, batch, rng)``
    A factor that is a conditional density of some of its keys lists them and draws a
    target given the other keys (``batch`` then need not contain the target). Default:
    no targets; ``sample`` raises ``NotImplementedError``.
``has_log_normalizer`` / ``residual_and_log_normalizer(batch)``
    A conditional density whose normalizer depends on the keys it conditions on (a GP
    factor: ``-0.5 sum log(2 pi var(z))``) sets ``has_log_normalizer = True`` and returns
    that log normalizer with the residual, from one evaluation. gtsam's ``error`` leaves
    it out (MAP minimises the least-squares term only); NBP's message weights add it.
    Default: ``False`` and a zero normalizer (a constant normalizer cancels in every
    normalized weight).
``log_density(batch)``
    Provided: ``log_potential + log normalizer``, the factor as a conditional density up
    to a constant that depends on no key. It equals ``log_potential`` for a factor
    without ``has_log_normalizer``.
``proposal_residual(batch)``
    The residual with cheaper, approximate Jacobians, used only for proposals that are
    importance-corrected afterwards (NBP's Gauss-Newton messages). Default: the exact
    ``residual(batch, jacobians=True)``.
``stack_key()`` / ``stack_rows()`` / ``residual_rows(batch, rows, jacobians)``
    Stacking, the fast path of ``gpfactors.inference.optimize`` for whole graphs. Many
    factors of a graph often share one residual function and differ only in their keys
    and a few per-factor vectors (a measurement, a control). Such a class implements
    ``residual_rows`` -- the residual with the per-factor vectors passed in as
    ``rows[name]: (S or 1, p)`` -- and lets ``residual`` call it with its own rows;
    ``stack_rows()`` returns those vectors (``name -> (p,)``) and ``stack_key()`` a
    hashable that is equal for factors whose remaining parameters are equal. Factors of
    one key are then evaluated in ONE call, the factors stacked as the particle axis
    (see :func:`stack_factors`). Default: ``stack_key() is None`` (never stacked).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import gtsam
import numpy as np


def as_generator(rng) -> np.random.Generator:
    """``rng`` as a ``numpy.random.Generator``: the one RNG coercer of the package.

    A Generator is used as is; an int, a ``numpy.random.SeedSequence`` or a
    ``BitGenerator`` seeds a new one. Anything else (None included: there is no hidden
    global RNG) is a ValueError.
    """
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, (bool, np.bool_)):
        return np.random.default_rng(int(rng))
    if isinstance(rng, (np.random.SeedSequence, np.random.BitGenerator)):
        return np.random.default_rng(rng)
    raise ValueError(f"rng must be a numpy.random.Generator or an int seed, got {type(rng).__name__}")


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
    #: True when the factor's normalizer depends on its keys (see ``residual_and_log_normalizer``)
    has_log_normalizer: bool = False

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
        ``(S, m, dim_k)`` array per key (in ``key_list`` order), else None. ``batch`` is
        not re-validated here (see :meth:`check_batch`).
        """
        raise NotImplementedError(f"{type(self).__name__} must implement residual(batch, jacobians)")

    # ---- optional hooks (see the module docstring) ---------------------------------
    def sample(self, target_key: int, batch: Mapping[int, np.ndarray], rng: np.random.Generator) -> np.ndarray:
        """Draw ``target_key`` given the factor's other keys: ``(S, dim_target)``.

        Implemented for the keys in ``sample_targets``. ``batch`` maps the other keys to
        ``(S, dim)``; ``rng``: a ``numpy.random.Generator`` or an int seed
        (:func:`as_generator`).
        """
        raise NotImplementedError(f"{type(self).__name__} is not a conditional density of {key_name(target_key)}")

    def residual_and_log_normalizer(self, batch: Mapping[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """``r: (S, m)`` and the key-dependent log normalizer ``(S,)`` from one evaluation.

        The log normalizer is the part of ``log density - log_potential`` that depends on
        the keys (a GP factor: ``-0.5 sum log(2 pi var(z))``); default zero. A factor that
        overrides this sets ``has_log_normalizer = True``. ``batch`` as for ``residual``.
        """
        r, _ = self.residual(batch)
        return r, np.zeros(r.shape[0])

    def proposal_residual(self, batch: Mapping[int, np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
        """Residual ``r: (S, m)`` and Jacobians for importance-corrected proposals only.

        A factor may return cheaper approximate Jacobians here (one ``(S, m, dim_k)``
        per key, ``key_list`` order); the residual itself is exact. Default: the exact
        ``residual(batch, jacobians=True)``.
        """
        return self.residual(batch, jacobians=True)

    def stack_key(self):
        """Hashable, equal for factors that :meth:`residual_rows` may evaluate together; None: never."""
        return None

    def stack_rows(self) -> dict[str, np.ndarray]:
        """This factor's own per-factor vectors for :meth:`residual_rows`: name -> ``(p,)``."""
        return {}

    def residual_rows(
        self, batch: Mapping[int, np.ndarray], rows: Mapping[str, np.ndarray], jacobians: bool = False
    ) -> tuple[np.ndarray, list[np.ndarray] | None]:
        """``residual`` with the per-factor vectors given as ``rows[name]: (S or 1, p)``.

        The stacked evaluation calls it on one representative factor with F factors'
        keys as the particle axis and their ``stack_rows()`` stacked to ``(F, p)``.
        """
        raise NotImplementedError(f"{type(self).__name__} does not implement residual_rows (it never stacks)")

    # ---- provided ---------------------------------------------------------------
    def log_potential(self, batch: Mapping[int, np.ndarray]) -> np.ndarray:
        """``-error`` for each of S particles: ``(S,)``. ``batch[key]`` is ``(S, dim)``."""
        r, _ = self.residual(self.check_batch(batch))
        return -0.5 * np.einsum("sm,sm->s", r, r)

    def log_density(self, batch: Mapping[int, np.ndarray]) -> np.ndarray:
        """``log_potential`` plus the key-dependent log normalizer, per particle: ``(S,)``.

        The factor as a conditional density, up to a constant that depends on no key
        (for a GP factor the full log predictive density). Equal to ``log_potential``
        where ``has_log_normalizer`` is False. ``batch[key]`` is ``(S, dim)`` (checked).
        """
        r, norm = self.residual_and_log_normalizer(self.check_batch(batch))
        return norm - 0.5 * np.einsum("sm,sm->s", r, r)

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


def with_control(parts: Sequence[np.ndarray], control: np.ndarray) -> np.ndarray:
    """``[parts..., control]`` as one ``(S, q)`` array of GP inputs: ``parts`` of ``(S, k_i)``,
    ``control: (S or 1, u)`` (one row is repeated for every S; u = 0 appends nothing)."""
    parts = list(parts)
    if control.shape[1]:
        S = parts[0].shape[0]
        parts.append(control if control.shape[0] == S else repeat_block(control[0], S))
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)


def stack_signature(factor) -> tuple | None:
    """The stacking signature of ``factor`` (any gtsam factor), or None if it cannot stack.

    ``(type, key dims, factor.stack_key())`` for a ``BatchedFactor`` whose ``residual``
    and ``residual_rows`` come from the same class and whose ``stack_key()`` is not
    None. A subclass that overrides ``residual`` below the class defining
    ``residual_rows`` is never stacked (its own residual must be used).
    """
    if not isinstance(factor, BatchedFactor):
        return None
    owner_residual = owner_rows = None
    for klass in type(factor).__mro__:
        if owner_residual is None and "residual" in vars(klass):
            owner_residual = klass
        if owner_rows is None and "residual_rows" in vars(klass):
            owner_rows = klass
    if owner_rows is BatchedFactor or owner_rows is not owner_residual:
        return None
    key = factor.stack_key()
    return None if key is None else (type(factor), tuple(factor.key_dims[k] for k in factor.key_list), key)


class StackedFactors:
    """Factors of one stacking signature evaluated together (F factors as the particle axis).

    ``keys: (F, n_keys)`` int array, ``rows[name]: (F, p)``; :meth:`residual` takes
    ``slots``, one ``(F, dim_i)`` array per key slot, and returns ``r: (F, m)`` and,
    with ``jacobians``, one ``(F, m, dim_i)`` array per slot.
    """

    def __init__(self, factors: Sequence[BatchedFactor]):
        self.factors = list(factors)
        self.representative = rep = self.factors[0]
        self.keys = np.array([f.key_list for f in self.factors], dtype=np.int64)
        self.dims = [rep.key_dims[k] for k in rep.key_list]
        own = [f.stack_rows() for f in self.factors]
        self.rows = {name: np.stack([o[name] for o in own]) for name in own[0]}

    def residual(self, slots: Sequence[np.ndarray], jacobians: bool = False):
        batch = dict(zip(self.representative.key_list, slots))
        return self.representative.residual_rows(batch, self.rows, jacobians)


def stack_factors(factors) -> tuple[list[StackedFactors], list]:
    """Split ``factors`` into stacks of equal signature and the list of the rest."""
    groups: dict = {}
    rest = []
    for f in factors:
        sig = stack_signature(f)
        if sig is None:
            rest.append(f)
        else:
            groups.setdefault(sig, []).append(f)
    return [StackedFactors(g) for g in groups.values()], rest
