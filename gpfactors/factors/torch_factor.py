"""Factors written as plain torch functions: ``TorchFactor`` and the ``@torch_factor`` decorator.

The user writes the residual only, as a torch function of one value per key (and of
per-factor constant tensors); gpfactors vectorizes it over particles and over stacked
factors with ``torch.func.vmap`` and differentiates it with ``torch.func.jacrev`` or
``torch.func.jacfwd`` -- no Jacobian is written by hand::

    @torch_factor(dims=(2, 2), m=2)
    def pendulum(x0, x1, *, u):
        theta, omega = x0[0], x0[1]
        step = torch.stack([theta + 0.1 * omega, omega + 0.1 * (u[0] - 9.81 * torch.sin(theta))])
        return x1 - step

    graph.add(pendulum(X(0), X(1), noise_model=gtsam.noiseModel.Isotropic.Sigma(2, 0.01), u=[0.3]))

A ``TorchFactor`` is a ``BatchedFactor`` (so a ``gtsam.CustomFactor``): gtsam's
optimizers, ``gtsam.Marginals``, ``gpfactors.inference.optimize``, ``nbp`` and the
Gibbs sampler's ``FactorLikelihood`` take it like any other factor.

Which path is fast
------------------
``gpfactors.inference.optimize`` stacks TorchFactors that share one residual function
(the same function object) and evaluate all of them in ONE vectorized torch call per
linearization; that is the path to use for speed. gtsam's own optimizers and
``gtsam.Marginals`` call every factor separately, one Python callback per factor (the
torch function once, and its m vector-Jacobian products in one batched
``torch.autograd.grad`` call): correct, but each callback costs on the order of a
millisecond against tens of microseconds for a hand-written numpy ``gtsam.CustomFactor``
(BENCHMARKS.md, section torch_factors, gives the figures).

The residual
------------
``residual(*xs, **constants) -> (m,)``: ``xs`` are float64 tensors ``(dim_k,)``, one per
key in ``keys`` order, ``constants`` the factor's constant tensors (float64, the shapes
they were given). It must return a float64 tensor ``(m,)`` (a 0-d tensor when
``m == 1``) and be written for ``torch.func``: no ``.item()``, no numpy, no in-place
writes into its inputs, no Python ``if`` on tensor values (use ``torch.where``).
It should be finite wherever the samplers may probe it.

Keys
----
Keys hold *vector* values (``gtsam.Values.insert(key, np.ndarray)``, read with
``atVector``); a key holding another type (``Point2``, ``Pose2``, ...) is a ValueError
naming it when the factor is evaluated.

Noise
-----
``noise_model`` is any gtsam noise model, applied the way gtsam's ``NoiseModelFactor``
applies it (see :mod:`gpfactors.factors.noise_whitening`): Gaussian models whiten with
their square-root information, robust models give exactly gtsam's error
``rho(||R e||)`` with the exact Jacobian of the robustified residual. The factor's own
gtsam noise model is ``Unit`` (the whitening is folded into the residual, as for every
``BatchedFactor``).
"""

from __future__ import annotations

import contextlib
import functools
import warnings
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from gpfactors.factors.base import BatchedFactor, as_generator, key_name
from gpfactors.factors.noise_whitening import Whitening
from gpfactors.factors.torch_kernel import (
    KERNELS,
    Kernel,
    ResidualError,
    as_constant,
    as_shape,
    as_tensor,
    check_signature,
    probe_point,
    torch_module,
)

__all__ = ["TorchFactor", "TorchResidual", "torch_factor"]

JACOBIAN_MODES = ("auto", "forward", "reverse")

#: keyword names TorchFactor keeps for itself (they cannot name constants)
RESERVED_NAMES = ("residual_dim", "constant_shapes", "samplers", "jacobian", "name")

#: torch intra-op threads while a TorchFactor evaluates (None: leave torch's setting).
#: The batched residuals are many tiny operations, which gain nothing from more threads
#: and, on a machine whose cores are busy with other work, lose a great deal to waiting
#: for them; the caller's setting is restored after every evaluation.
EVALUATION_THREADS: int | None = 1


@contextlib.contextmanager
def _evaluation_threads():
    torch = torch_module()
    want = EVALUATION_THREADS
    have = torch.get_num_threads()
    if want is None or want == have:
        yield
        return
    torch.set_num_threads(want)
    try:
        yield
    finally:
        torch.set_num_threads(have)


class TorchFactor(BatchedFactor):
    r"""A factor whose residual is a plain torch function; Jacobians by ``torch.func``.

    Parameters
    ----------
    keys : sequence of int
        The gtsam keys, in the order the residual takes their values (vector values).
    dims : sequence of int
        The dimension of each key's value, same order.
    residual : callable
        ``residual(*xs, **constants) -> (m,)`` torch function (see the module docstring).
        Factors built from the same function object, with equal dimensions, constant
        shapes and kind of noise model, are evaluated together by ``optimize``.
    noise_model : gtsam noise model, optional
        Any Gaussian or robust gtsam model of dimension m (default: unit, the residual
        is already whitened). Constrained models are rejected.
    residual_dim : int, optional (keyword)
        m. Default: the noise model's dimension, else read from one evaluation.
    constant_shapes : mapping name -> shape, optional (keyword)
        Declares the constants' names and shapes: a missing, unknown or wrongly
        shaped constant is then a ValueError naming it.
    samplers : mapping key -> callable, optional (keyword)
        Makes the factor a conditional density of those keys for ``sample`` (used by
        ``nbp``): ``sampler(*others, rng=..., **constants) -> (S, dim_key)`` numpy
        array, ``others`` the other keys' ``(S, dim)`` float64 arrays in ``keys``
        order, ``rng`` a ``numpy.random.Generator``, constants as numpy arrays. It must
        draw from the density ``exp(-error)`` over the key. Without a sampler NBP uses
        its Laplace (Gauss-Newton) proposal for this factor.
    jacobian : "auto", "forward" or "reverse" (keyword)
        For a batch of particles or stacked factors, ``vmap`` of ``torch.func.jacfwd``
        or ``jacrev``; "auto" takes forward mode when the total key dimension is below
        m, reverse mode otherwise. A single particle (gtsam's callbacks) always takes
        the m reverse-mode products in one ``torch.autograd.grad`` call, the cheaper
        one there for any shape.
    name : str, optional (keyword)
        Names the factor in error messages (default: the function's ``__name__``).
    **constants : array-like
        The factor's own constant tensors (a measurement, a control), converted to
        float64 and passed to ``residual`` as keywords. Their names cannot be one of
        :data:`RESERVED_NAMES`. They are the per-factor rows of the stacked evaluation.

    Raises
    ------
    ValueError
        Naming the factor and the argument: bad keys or dims, a constant the residual
        does not take (or that it needs and was not given), a constant of the wrong
        shape, a residual that returns the wrong shape or a non-float64 tensor, or that
        ``torch.func`` cannot vectorize or differentiate (all found by evaluating it
        once, at build time, at a fixed point with components in (0.25, 0.75), once per
        function and shapes); a residual or Jacobian that is not finite when the
        factor is evaluated.
    """

    def __init__(self, keys: Sequence[int], dims: Sequence[int], residual: Callable, noise_model=None, *,
                 residual_dim: int | None = None, constant_shapes: Mapping[str, Sequence[int]] | None = None,
                 samplers: Mapping[int, Callable] | None = None, jacobian: str = "auto", name: str | None = None,
                 **constants):
        if not callable(residual):
            raise ValueError(f"TorchFactor: residual must be a callable torch function, got {type(residual).__name__}")
        self.name = str(name) if name is not None else getattr(residual, "__name__", type(residual).__name__)
        label = f"TorchFactor {self.name!r}"
        if isinstance(keys, (int, np.integer)) or isinstance(dims, (int, np.integer)):
            raise ValueError(f"{label}: keys and dims must be sequences (one entry per key)")
        keys, dims = list(keys), list(dims)
        for k in keys:
            if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)) or int(k) < 0:
                raise ValueError(f"{label}: keys must be gtsam keys (non-negative ints), got {k!r}")
        for d in dims:
            if isinstance(d, (bool, np.bool_)) or not isinstance(d, (int, np.integer)):
                raise ValueError(f"{label}: dims must be positive ints, got {d!r}")
        if not keys:
            raise ValueError(f"{label}: keys must not be empty")
        if jacobian not in JACOBIAN_MODES:
            raise ValueError(f"{label}: jacobian must be one of {JACOBIAN_MODES}, got {jacobian!r}")
        label = f"{label} on keys [{', '.join(key_name(int(k)) for k in keys)}]"
        if len(keys) != len(dims):
            raise ValueError(f"{label}: keys and dims must have equal length, got {len(keys)} and {len(dims)}")
        if any(int(d) < 1 for d in dims):
            raise ValueError(f"{label}: dims must be positive, got {dims}")
        names = tuple(constants)
        check_signature(residual, len(keys), names, label)
        if constant_shapes is not None:
            declared = {str(n): as_shape(label, str(n), s) for n, s in dict(constant_shapes).items()}
            for n in names:
                if n not in declared:
                    raise ValueError(f"{label}: constant {n!r} is not declared (declared: {sorted(declared)})")
            for n in declared:
                if n not in constants:
                    raise ValueError(f"{label}: constant {n!r} with shape {declared[n]} was not given")
        else:
            declared = {}
        self.constants: dict[str, np.ndarray] = {
            n: as_constant(label, n, v, declared.get(n)) for n, v in constants.items()}
        shapes = tuple(self.constants[n].shape for n in names)
        dims_t = tuple(int(d) for d in dims)

        if residual_dim is not None:
            if isinstance(residual_dim, (bool, np.bool_)) or not isinstance(residual_dim, (int, np.integer)) \
                    or residual_dim < 1:
                raise ValueError(f"{label}: residual_dim must be a positive int, got {residual_dim!r}")
            m = int(residual_dim)
        elif noise_model is not None and hasattr(noise_model, "dim"):
            m = int(noise_model.dim())
        else:
            m = None
        self.residual_fn = residual
        self.kernel = self._kernel(residual, dims_t, names, shapes, jacobian, m, label)
        if m is not None and m != self.kernel.m:
            raise ValueError(f"{label}: residual returned shape ({self.kernel.m},), expected ({m},) "
                             f"({'residual_dim' if residual_dim is not None else 'the noise model dimension'})")
        super().__init__([int(k) for k in keys], dims_t, self.kernel.m)
        self._label = label
        self.whitening = Whitening(noise_model, self.residual_dim, label)
        self.noise_model = noise_model
        self._names, self._shapes = names, shapes
        self._samplers: dict[int, Callable] = {}
        for key, fn in dict(samplers or {}).items():
            if key not in self.key_dims:
                raise ValueError(f"{label}: samplers has key {key!r}, which is not a key of the factor")
            if not callable(fn):
                raise ValueError(f"{label}: samplers[{key_name(int(key))}] must be callable, got {type(fn).__name__}")
            self._samplers[int(key)] = fn
        self.sample_targets = tuple(k for k in self.key_list if k in self._samplers)
        self._rows = {n: self.constants[n].reshape(1, -1) for n in names}
        self._rows.update({n: v.reshape(1, -1) for n, v in self.whitening.rows().items()})

    # ---- the kernel (one per function and shapes) ------------------------------------
    @staticmethod
    def _kernel(fn, dims, names, shapes, jacobian, m, label) -> Kernel:
        cache_key = (id(fn), dims, names, shapes, jacobian)
        kernel = KERNELS.get(cache_key)
        if kernel is not None and kernel.fn is fn:
            return kernel
        kernel = Kernel(fn, dims, names, shapes, jacobian)
        xs = [as_tensor(probe_point(d)[None]) for d in dims]
        consts = []
        for n, shape in zip(names, shapes):
            size = int(np.prod(shape)) if shape else 1
            consts.append(as_tensor(probe_point(size).reshape(1, *shape)))
        consts_text = ", ".join(f"{n}: {s}" for n, s in zip(names, shapes)) or "none"
        try:
            with _evaluation_threads():
                r, _ = kernel.evaluate(xs, consts, jacobians=False)
        except ResidualError as err:
            raise ValueError(f"{label}: {err}") from None
        except Exception as err:  # the user's code: any failure here is a bad residual
            raise ValueError(f"{label}: residual failed on a probe evaluation (key dims {list(dims)}, constants "
                             f"{consts_text}): {type(err).__name__}: {err}") from err
        kernel.set_dim(r.shape[1] if m is None else m)
        if r.shape[1] != kernel.m:
            raise ValueError(f"{label}: residual returned shape ({r.shape[1]},), expected ({kernel.m},)")
        try:
            with warnings.catch_warnings():
                # torch's forward mode loads its decompositions through torch.jit.script on
                # first use, with a DeprecationWarning about torch's internals only
                warnings.filterwarnings("ignore", message=".*torch.jit.script.* is deprecated",
                                        category=DeprecationWarning)
                with _evaluation_threads():
                    kernel.evaluate([x.repeat(2, 1) for x in xs], consts, jacobians=True)
                    kernel.evaluate(xs, consts, jacobians=True)
        except ResidualError as err:
            raise ValueError(f"{label}: {err}") from None
        except Exception as err:
            raise ValueError(f"{label}: torch.func cannot vectorize and differentiate the residual "
                             f"({kernel.mode} mode, constants {consts_text}): {type(err).__name__}: {err}") from err
        KERNELS[cache_key] = kernel
        return kernel

    # ---- BatchedFactor -----------------------------------------------------------------
    def stack_key(self):
        return (self.residual_fn, self._names, self._shapes, self.kernel.requested_mode, self.whitening.key())

    def stack_rows(self):
        out = {n: self.constants[n].reshape(-1) for n in self._names}
        out.update(self.whitening.rows())
        return out

    def residual(self, batch, jacobians=False):
        r, jac = self.residual_rows(batch, self._rows, jacobians)
        if not np.isfinite(r).all():
            self._raise_not_finite(batch, r, "residual")
        if jac is not None and not all(np.isfinite(J).all() for J in jac):
            bad = np.zeros(r.shape[0], dtype=bool)
            for J in jac:
                bad |= ~np.isfinite(J).reshape(J.shape[0], -1).all(axis=1)
            self._raise_not_finite(batch, bad, "Jacobian of the residual")
        return r, jac

    def _raise_not_finite(self, batch, values, what):
        bad_rows = ~np.isfinite(values).all(axis=1) if values.dtype != bool else values
        i = int(np.flatnonzero(bad_rows)[0])
        bad_keys = [key_name(k) for k in self.key_list if not np.isfinite(np.asarray(batch[k])[i]).all()]
        where = f"values of {bad_keys} are not finite" if bad_keys else "at finite values"
        raise ValueError(f"{self._label}: {what} is not finite (NaN or inf) at particle {i} ({where})")

    def residual_rows(self, batch, rows, jacobians=False):
        xs = [as_tensor(batch[k]) for k in self.key_list]
        S = xs[0].shape[0]
        consts = [as_tensor(rows[n]).reshape(-1, *shape) for n, shape in zip(self._names, self._shapes)]
        try:
            with _evaluation_threads():
                r, jac = self.kernel.evaluate(xs, consts, jacobians)
        except ResidualError as err:
            stacked = any(np.shape(rows[n])[0] > 1 for n in rows)
            who = f"TorchFactor {self.name!r} (a stack of {S} factors)" if stacked else self._label
            raise ValueError(f"{who}: {err}") from None
        return self.whitening.apply(r, jac, rows)

    def sample(self, target_key, batch, rng):
        """Draw ``target_key`` given the other keys with the sampler given for it: ``(S, dim)``.

        ``batch`` maps the other keys to ``(S, dim)`` (for a one-key factor: the target's
        own ``(S, dim)`` entry gives S); ``rng`` a Generator or an int seed.
        """
        fn = self._samplers.get(int(target_key)) if target_key in self.key_dims else None
        if fn is None:
            return super().sample(target_key, batch, rng)
        rng = as_generator(rng)
        others = [k for k in self.key_list if k != target_key]
        if others:
            given = self.check_batch(batch, others)
            count = given[others[0]].shape[0]
        else:
            if not isinstance(batch, Mapping) or target_key not in batch:
                raise ValueError(f"{self._label}: sampling its only key needs batch[{key_name(target_key)}] "
                                 "to give the number of particles")
            given, count = {}, int(np.shape(batch[target_key])[0])
        consts = dict(self.constants)
        out = np.asarray(fn(*[given[k] for k in others], rng=rng, **consts), dtype=np.float64)
        dim = self.key_dims[target_key]
        if out.ndim == 1 and dim == 1:
            out = out[:, None]
        if out.shape != (count, dim):
            raise ValueError(f"{self._label}: sampler for key {key_name(target_key)} returned shape {out.shape}, "
                             f"expected ({count}, {dim})")
        if not np.all(np.isfinite(out)):
            raise ValueError(f"{self._label}: sampler for key {key_name(target_key)} returned NaN or infinite values")
        return out

    def __repr__(self):
        return f"<{self._label}, m={self.residual_dim}, noise {self.whitening.kind}" \
               f"{' robust' if self.whitening.robust is not None else ''}>"


class TorchResidual:
    """A torch residual with its key dimensions: call it with keys to make a ``TorchFactor``.

    Made by :func:`torch_factor`. ``factory(*keys, noise_model=..., **constants)`` (or
    ``factory([k0, k1], ...)``) returns a ``TorchFactor`` on those keys; every factor
    of one ``TorchResidual`` shares its function, so ``optimize`` stacks them.
    ``factory.residual`` is the undecorated torch function (call it directly to
    evaluate a residual); ``@factory.sampler(i)`` registers a sampler for the key in
    argument position ``i`` (see ``TorchFactor``'s ``samplers``).
    """

    def __init__(self, fn: Callable, dims: Sequence[int], m: int | None = None, noise_model=None,
                 constants: Mapping[str, Sequence[int]] | None = None, jacobian: str = "auto",
                 name: str | None = None):
        if not callable(fn):
            raise ValueError(f"torch_factor must decorate a callable, got {type(fn).__name__}")
        self.name = str(name) if name is not None else getattr(fn, "__name__", type(fn).__name__)
        label = f"torch_factor {self.name!r}"
        if isinstance(dims, (int, np.integer)):
            dims = (dims,)
        try:
            self.dims = tuple(int(d) for d in dims)
        except (TypeError, ValueError):
            raise ValueError(f"{label}: dims must be a sequence of positive ints, got {dims!r}") from None
        if not self.dims or any(d < 1 for d in self.dims):
            raise ValueError(f"{label}: dims must be a non-empty sequence of positive ints, got {dims!r}")
        if m is not None and (isinstance(m, (bool, np.bool_)) or not isinstance(m, (int, np.integer)) or m < 1):
            raise ValueError(f"{label}: m must be a positive int, got {m!r}")
        if jacobian not in JACOBIAN_MODES:
            raise ValueError(f"{label}: jacobian must be one of {JACOBIAN_MODES}, got {jacobian!r}")
        self.residual, self.m, self.noise_model, self.jacobian = fn, None if m is None else int(m), noise_model, jacobian
        self.constants = None if constants is None else {str(n): as_shape(label, str(n), s)
                                                         for n, s in dict(constants).items()}
        for n in self.constants or {}:
            if n in RESERVED_NAMES:
                raise ValueError(f"{label}: constant name {n!r} is reserved ({RESERVED_NAMES})")
        if self.constants is not None:
            check_signature(fn, len(self.dims), tuple(self.constants), label)
        self._samplers: dict[int, Callable] = {}
        functools.update_wrapper(self, fn)

    def sampler(self, position: int):
        """Decorator: ``sampler(*others, rng=..., **constants)`` draws the key in argument
        ``position`` given the others (see ``TorchFactor``'s ``samplers``)."""
        if isinstance(position, (bool, np.bool_)) or not isinstance(position, (int, np.integer)) \
                or not 0 <= position < len(self.dims):
            raise ValueError(f"torch_factor {self.name!r}: sampler position must be an int in "
                             f"[0, {len(self.dims)}), got {position!r}")

        def register(fn):
            if not callable(fn):
                raise ValueError(f"torch_factor {self.name!r}: a sampler must be callable")
            self._samplers[int(position)] = fn
            return fn

        return register

    def __call__(self, *keys, noise_model=None, **constants) -> TorchFactor:
        if len(keys) == 1 and isinstance(keys[0], (list, tuple, np.ndarray)):
            keys = tuple(keys[0])
        if len(keys) != len(self.dims):
            raise ValueError(f"torch_factor {self.name!r}: expected {len(self.dims)} key(s) (dims {self.dims}), "
                             f"got {len(keys)}")
        samplers = {keys[i]: fn for i, fn in self._samplers.items()}
        return TorchFactor(keys, self.dims, self.residual, self.noise_model if noise_model is None else noise_model,
                           residual_dim=self.m, constant_shapes=self.constants, samplers=samplers or None,
                           jacobian=self.jacobian, name=self.name, **constants)

    def __repr__(self):
        return f"<torch_factor {self.name!r}: dims {self.dims}, m={self.m}>"


def torch_factor(dims: Sequence[int], m: int | None = None, *, noise_model=None,
                 constants: Mapping[str, Sequence[int]] | None = None, jacobian: str = "auto",
                 name: str | None = None) -> Callable[[Callable], TorchResidual]:
    """Decorator: turn ``residual(*xs, **constants) -> (m,)`` into a :class:`TorchResidual`
    factory of ``TorchFactor`` s.

    ``dims``: one dimension per positional argument (key); ``m``: the residual length
    (default: read from one evaluation); ``noise_model``: the default gtsam noise
    model of the factors (each call may pass its own); ``constants``: optional
    ``name -> shape`` declaration of the keyword constants (then checked by name);
    ``jacobian``: "auto", "forward" or "reverse". Example::

        @torch_factor(dims=(1,), m=1)
        def range_to_beacon(x, *, z):
            return torch.sqrt(1.0 + x[0] ** 2) - z[0]

        graph.add(range_to_beacon(X(0), z=[1.3], noise_model=gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    """
    def wrap(fn: Callable) -> TorchResidual:
        return TorchResidual(fn, dims, m, noise_model, constants, jacobian, name)

    return wrap
