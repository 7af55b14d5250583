"""The torch side of :mod:`gpfactors.factors.torch_factor`: a residual function vectorized
over particles with ``torch.func.vmap`` and differentiated with ``jacrev`` / ``jacfwd``
(``Kernel``), shared by every factor with the same function, key dimensions and constant
shapes (``KERNELS``), and the checks of a residual's signature and constants.

torch is imported on first use (``torch_module``), so importing the factors does not
import it. The caller sets torch's thread count around ``Kernel.evaluate``.
"""

from __future__ import annotations

import inspect
import weakref
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

def torch_module():
    """torch, imported on first use (importing the factors does not import torch)."""
    import torch

    return torch


class ResidualError(ValueError):
    """Raised inside the transformed residual; the factor prefixes its own name."""


def probe_point(dim: int) -> np.ndarray:
    """The fixed point the residual is first evaluated at: components in (0.25, 0.75)."""
    return 0.5 + 0.25 * np.sin(np.arange(1, dim + 1))


def as_tensor(a) -> torch.Tensor:
    a = np.asarray(a, dtype=np.float64)
    if not (a.flags.c_contiguous and a.flags.writeable):
        a = np.array(a, dtype=np.float64, order="C")
    return torch_module().from_numpy(a)


class Kernel:
    """One residual function vectorized and differentiated, shared by every factor that
    has the same function, key dimensions and constant shapes."""

    def __init__(self, fn, dims: tuple[int, ...], names: tuple[str, ...], shapes: tuple[tuple[int, ...], ...],
                 jacobian: str):
        self.fn, self.dims, self.names, self.shapes = fn, dims, names, shapes
        self.n = len(dims)
        self.requested_mode = jacobian
        self.m: int | None = None
        self.mode = "reverse"
        self._transforms: dict = {}
        self._eye: dict = {}

    # ---- the residual, checked ------------------------------------------------------
    def call(self, *args):
        torch = torch_module()
        r = self.fn(*args[:self.n], **dict(zip(self.names, args[self.n:])))
        want = f"({self.m},)" if self.m is not None else "(m,)"
        if not isinstance(r, torch.Tensor):
            raise ResidualError(f"residual returned {type(r).__name__}, expected a torch.Tensor of shape {want}")
        if r.dtype != torch.float64:
            raise ResidualError(f"residual returned a {r.dtype} tensor, expected torch.float64 (build its "
                                 "constants and literals as float64)")
        shape = tuple(r.shape)
        if r.ndim == 0 and self.m in (None, 1):
            r = r.reshape(1)
        if r.ndim != 1 or (self.m is not None and r.shape[0] != self.m) or r.shape[0] == 0:
            raise ResidualError(f"residual returned shape {shape}, expected {want}")
        return r

    def _with_aux(self, *args):
        r = self.call(*args)
        return r, r

    def set_dim(self, m: int) -> None:
        self.m = int(m)
        if self.requested_mode == "auto":
            # reverse mode costs ~m vector-Jacobian products, forward mode ~sum(dims) JVPs
            self.mode = "forward" if sum(self.dims) < self.m else "reverse"
        else:
            self.mode = self.requested_mode
        self._transforms.clear()

    def _transform(self, batched: tuple[bool, ...], jacobians: bool):
        """``vmap`` of ``call`` over the particles (a constant with ``batched`` False is
        shared by all), of its ``jacfwd`` / ``jacrev`` where ``jacobians``; cached."""
        key = (batched, jacobians)
        fn = self._transforms.get(key)
        if fn is None:
            from torch.func import jacfwd, jacrev, vmap

            fn = self.call
            if jacobians:
                jac = jacfwd if self.mode == "forward" else jacrev
                fn = jac(self._with_aux, argnums=tuple(range(self.n)), has_aux=True)
            fn = vmap(fn, in_dims=(0,) * self.n + tuple(0 if b else None for b in batched))
            self._transforms[key] = fn
        return fn

    def evaluate(self, xs: Sequence[torch.Tensor], consts: Sequence[torch.Tensor], jacobians: bool):
        """``xs``: ``(S, d_k)`` each; ``consts``: ``(S or 1, *shape)`` each. Returns
        ``r: (S, m)`` and, with ``jacobians``, one ``(S, m, d_k)`` array per key (numpy)."""
        S = xs[0].shape[0]
        if S == 1:
            return self._evaluate_one([x[0] for x in xs], [c[0] for c in consts], jacobians)
        batched = tuple(c.shape[0] != 1 for c in consts)
        fn = self._transform(batched, jacobians)
        args = [*xs, *[c if b else c[0] for c, b in zip(consts, batched)]]
        out = fn(*args)
        # r is copied: a residual may return (a view of) its input
        if jacobians:
            jac, r = out
            return r.detach().numpy().copy(), [j.detach().numpy() for j in jac]
        return out.detach().numpy().copy(), None

    def _evaluate_one(self, xs, consts, jacobians: bool):
        """One particle (the gtsam callback path): the residual and its reverse-mode
        Jacobian as m vector-Jacobian products in one batched ``torch.autograd.grad``
        call -- the products ``jacrev`` computes, without the per-call cost of the
        ``torch.func`` transforms, which dominates for a single small residual."""
        torch = torch_module()
        if not jacobians:
            with torch.no_grad():
                return self.call(*xs, *consts).numpy()[None].copy(), None
        leaves = [x.detach().requires_grad_(True) for x in xs]
        with torch.enable_grad():
            r = self.call(*leaves, *consts)
        m = r.shape[0]
        if r.requires_grad:
            eye = self._eye.get(m)
            if eye is None:
                eye = self._eye[m] = torch.eye(m, dtype=torch.float64)
            grads = torch.autograd.grad(r, leaves, eye, is_grads_batched=True, allow_unused=True,
                                        materialize_grads=True)
        else:  # the residual depends on no key
            grads = [torch.zeros(m, d, dtype=torch.float64) for d in self.dims]
        return r.detach().numpy()[None].copy(), [g.numpy()[None] for g in grads]


#: kernels by (id(function), dims, constant names and shapes, mode); a kernel holds its
#: function, so an entry's id stays valid while the entry lives
KERNELS: weakref.WeakValueDictionary = weakref.WeakValueDictionary()


def check_signature(fn, n_keys: int, names: Sequence[str], label: str) -> None:
    """ValueError when ``fn`` cannot take ``n_keys`` values and the constants ``names``."""
    try:
        params = list(inspect.signature(fn).parameters.values())
    except (TypeError, ValueError):
        return  # no signature to read (a builtin): the probe evaluation checks the call
    P = inspect.Parameter
    positional = [p for p in params if p.kind in (P.POSITIONAL_ONLY, P.POSITIONAL_OR_KEYWORD)]
    var_pos = any(p.kind == P.VAR_POSITIONAL for p in params)
    var_kw = any(p.kind == P.VAR_KEYWORD for p in params)
    if len(positional) < n_keys and not var_pos:
        raise ValueError(f"{label}: residual takes {len(positional)} positional argument(s) but the factor has "
                         f"{n_keys} key(s)")
    key_params = positional[:n_keys]
    rest = positional[n_keys:] + [p for p in params if p.kind == P.KEYWORD_ONLY]
    for p in key_params:
        if p.name in names:
            raise ValueError(f"{label}: constant {p.name!r} names the residual's argument for key {key_params.index(p)}")
    accepted = {p.name for p in rest if p.kind != P.POSITIONAL_ONLY}
    for name in names:
        if name not in accepted and not var_kw:
            raise ValueError(f"{label}: constant {name!r} is not an argument of the residual "
                             f"(it takes {sorted(accepted) or 'no constants'})")
    for p in rest:
        if p.default is P.empty and p.name not in names:
            raise ValueError(f"{label}: residual needs the constant {p.name!r}, which was not given")


def as_constant(label: str, name: str, value, shape=None) -> np.ndarray:
    torch = torch_module()
    if isinstance(value, torch.Tensor):
        if value.is_complex() or value.dtype == torch.bool:
            raise ValueError(f"{label}: constant {name!r} must be real numbers, got a {value.dtype} tensor")
        value = value.detach().cpu().numpy()
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{label}: constant {name!r} must be an array of real numbers, got "
                         f"{type(value).__name__}") from None
    if shape is not None and arr.shape != tuple(shape):
        raise ValueError(f"{label}: constant {name!r} must have shape {tuple(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{label}: constant {name!r} contains NaN or infinite values")
    arr.flags.writeable = False
    return arr


def as_shape(label: str, name: str, shape) -> tuple[int, ...]:
    try:
        out = (int(shape),) if np.ndim(shape) == 0 else tuple(int(s) for s in shape)
    except (TypeError, ValueError):
        raise ValueError(f"{label}: the declared shape of constant {name!r} must be a tuple of ints, "
                         f"got {shape!r}") from None
    if any(s < 0 for s in out):
        raise ValueError(f"{label}: the declared shape of constant {name!r} must be non-negative, got {out}")
    return out
