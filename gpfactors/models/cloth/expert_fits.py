r"""MoCGPDM's expert fits and gate fits as independent tasks (:mod:`gpfactors.executors`).

With the latent points fixed (``latent_training="fixed"``, and every fit of "staged" but
the final one), Eq. 18 is a sum of independent terms, one per expert, and Adam updates
each parameter from its own gradient only. So the joint fit of
:meth:`MixtureTraining.optimize_experts` splits into one task per expert: a task is plain
data (the expert's kernel spec and raw parameters, its inputs ``(n, q)`` and outputs
``(n, D)``, the step count and learning rate), and its worker rebuilds the expert, runs
the same Adam steps and sends back the expert's loss at every evaluation and its
parameters after every step. The parent then sums the experts' losses in the order the
joint loss adds them and keeps the state with the lowest sum, exactly as
:func:`~gpfactors.models.gp.training.minimize` does on the joint loss: the same trained
model as the joint fit, bit for bit, for every backend and worker count. (Workers run
one BLAS / torch thread, ``ExecutorOptions.threads``; the comparison holds with the
parent at one thread too, ``limited_threads(1)`` as the command line and the benchmarks
run training: other thread counts change the last bits of torch's reductions.) Where any
expert meets numerical trouble (a non-finite loss, gradient or parameter, a
NumericalError), :meth:`MixtureTraining.optimize_experts` runs the joint fit instead,
which decides how the whole fit stops.

The two gate fits of :meth:`MixtureTraining.fit_gates` (mapping, dynamics) are two tasks
too: each gets the random generator's state at which the sequential run would have
started it (the only draw of :func:`fit_gating_lengthscales` is its first), so their
results are those of the sequential run.
"""

from __future__ import annotations

import inspect
import math

import numpy as np
import torch

from gpfactors.errors import NumericalError
from gpfactors.models.cloth.gating import fit_gating_lengthscales
from gpfactors.models.cloth.mixture_objective import DTYPE, ExpertParameters
from gpfactors.models.gp.kernels import kernel_from_spec

__all__ = ["expert_task", "objective_tasks", "run_tasks", "fit_expert", "combine_fits", "gate_tasks", "fit_gate"]


def _trained(module: ExpertParameters) -> list[tuple[str, torch.Tensor]]:
    return [(n, p) for n, p in module.named_parameters() if p.requires_grad]


def expert_task(module: ExpertParameters, inputs: torch.Tensor, outputs: torch.Tensor, name: str, steps: int,
                lr: float) -> dict:
    """The plain-data task of fitting ``module`` to ``inputs: (n, q)``, ``outputs: (n, D)``."""
    return {"kernel": module.kernel.to_spec(), "noise_floor": module.noise_floor,
            "raw_noise": module.raw_noise.detach().numpy().copy(), "raw_scales": module.raw_scales.detach().numpy().copy(),
            "inputs": inputs.detach().numpy().copy(), "outputs": outputs.detach().numpy().copy(), "name": name,
            "steps": int(steps), "lr": float(lr)}


def objective_tasks(objective, steps: int, lr: float) -> tuple[list, list, list, tuple]:
    """The tasks of one expert fit of a :class:`MixtureObjective` (latent points fixed),
    one per expert in the joint loss's order: ``(modules, tasks, names, key)``; ``key``
    identifies the experts and assignments they were made from."""
    X = objective.X.detach()
    Z = torch.cat([X[objective.prev], X[objective.curr], objective.V[objective.curr]], dim=1)
    delta = X[objective.nxt] - X[objective.curr]
    modules, tasks, names = [], [], []
    for kind, experts, index, inputs, outputs in (
            ("mapping", objective.map_experts, objective._map_index, X, objective.Y),
            ("dynamics", objective.dyn_experts, objective._dyn_index, Z, delta)):
        for j, module in enumerate(experts):
            idx = index[j]
            modules.append(module)
            names.append(f"{kind} expert {j}")
            tasks.append(expert_task(module, inputs[idx], outputs[idx], names[-1], steps, lr))
    key = (int(steps), float(lr), tuple(id(m) for m in modules), objective.z_map.tobytes(), objective.z_dyn.tobytes())
    return modules, tasks, names, key


def _call(job):
    fn, task = job
    return fn(task)


def run_tasks(executor, fns: list, tasks: list, names: list) -> list:
    """``fns[i](tasks[i])`` on ``executor`` (:mod:`gpfactors.executors`), gate fits first,
    then the expert fits largest first (n^3 + n^2 D per step), so that the workers finish
    together; results in task order."""
    def cost(i):
        t = tasks[i]
        if "inputs" in t and "outputs" in t and "kernel" in t:
            n = t["inputs"].shape[0]
            return n * n * (n + t["outputs"].shape[1])
        return math.inf
    order = sorted(range(len(tasks)), key=lambda i: -cost(i))
    results = executor.map(_call, [(fns[i], tasks[i]) for i in order], names=[names[i] for i in order])
    out = [None] * len(tasks)
    for i, r in zip(order, results):
        out[i] = r
    return out


def _rebuild(task: dict) -> ExpertParameters:
    scales = np.asarray(task["raw_scales"])
    module = ExpertParameters(kernel_from_spec(task["kernel"]), 1.0, np.ones(scales.shape), task["noise_floor"])
    with torch.no_grad():
        module.raw_noise.copy_(torch.as_tensor(np.array(task["raw_noise"]), dtype=DTYPE))
        module.raw_scales.copy_(torch.as_tensor(scales, dtype=DTYPE))
    return module


def fit_expert(task: dict) -> dict:
    """Worker side: Adam on one expert's NLL, as the joint fit runs it (see the module docstring).

    Returns ``{"initial": loss at the start (no grad), "losses": (steps,) the loss at each
    gradient evaluation, "final": loss after the last step, "states": steps + 1 dicts
    name -> array (the trained parameters before each step and after the last),
    "trouble": None or what went wrong}``.
    """
    module = _rebuild(task)
    X = torch.as_tensor(np.array(task["inputs"]), dtype=DTYPE)
    Y = torch.as_tensor(np.array(task["outputs"]), dtype=DTYPE)
    name = task["name"]
    params = _trained(module)
    tensors = [p for _, p in params]
    snapshot = lambda: {n: p.detach().numpy().copy() for n, p in params}  # noqa: E731
    out = {"initial": math.nan, "losses": [], "final": math.nan, "states": [snapshot()], "trouble": None}
    try:
        with torch.no_grad():
            out["initial"] = float(module.nll(X, Y, name=name))
        opt = torch.optim.Adam(tensors, lr=task["lr"])
        for _ in range(task["steps"]):
            for p in tensors:
                p.grad = None
            loss = module.nll(X, Y, name=name)
            value = float(loss.detach())
            if not math.isfinite(value):
                out["trouble"] = f"non-finite loss of {name}"
                return out
            loss.backward()
            if not all(bool(torch.isfinite(p.grad).all()) for p in tensors if p.grad is not None):
                out["trouble"] = f"non-finite gradient of {name}"
                return out
            out["losses"].append(value)
            opt.step()
            if not all(bool(torch.isfinite(p).all()) for p in tensors):
                out["trouble"] = f"non-finite parameters of {name}"
                return out
            out["states"].append(snapshot())
        with torch.no_grad():
            out["final"] = float(module.nll(X, Y, name=name))
    except NumericalError as exc:
        out["trouble"] = str(exc)
    return out


def combine_fits(modules: list[ExpertParameters], fits: list[dict]) -> float | None:
    """Parent side: the joint fit's choice among the experts' states (see the module
    docstring): sets every module to it and returns its loss; None (modules untouched)
    where a fit met numerical trouble or a sum is not finite, so that the caller runs the
    joint fit. ``modules[j]`` was fitted by ``fits[j]``, in the joint loss's order."""
    if any(f["trouble"] is not None for f in fits):
        return None

    def total(values) -> float:
        s = 0.0
        for v in values:
            s += v
        return s

    best = total(f["initial"] for f in fits)
    if not math.isfinite(best):
        raise NumericalError(f"MoCGPDM expert loss is not finite ({best})")
    steps = len(fits[0]["losses"])
    chosen = 0
    for k in range(steps):
        value = total(f["losses"][k] for f in fits)
        if not math.isfinite(value):
            return None
        if value < best:
            best, chosen = value, k
    final = total(f["final"] for f in fits)
    if math.isfinite(final) and final < best:
        best, chosen = final, steps
    with torch.no_grad():
        for module, fit in zip(modules, fits):
            for n, p in _trained(module):
                p.copy_(torch.as_tensor(np.array(fit["states"][chosen][n]), dtype=p.dtype))
    return best


_MAX_QUERIES = inspect.signature(fit_gating_lengthscales).parameters["max_queries"].default


def gate_tasks(rng: np.random.Generator, fits: list[dict]) -> list[dict]:
    """Give each gate fit (dicts of :func:`fit_gating_lengthscales`'s arguments but ``rng``)
    the state of ``rng`` at which the sequential run would start it, and advance ``rng``
    past all of them."""
    out = []
    for fit in fits:
        out.append({**fit, "rng_state": rng.bit_generator.state, "rng_type": type(rng.bit_generator).__name__})
        n = np.asarray(fit["inputs"]).shape[0]
        rng.choice(n, size=min(n, int(_MAX_QUERIES)), replace=False)  # the fit's one draw
    return out


def fit_gate(task: dict) -> tuple[np.ndarray, float]:
    """Worker side: one :func:`fit_gating_lengthscales` call of :func:`gate_tasks`."""
    bit_generator = getattr(np.random, task["rng_type"])()
    bit_generator.state = task["rng_state"]
    kwargs = {k: v for k, v in task.items() if k not in ("rng_state", "rng_type")}
    return fit_gating_lengthscales(rng=np.random.Generator(bit_generator), **kwargs)
