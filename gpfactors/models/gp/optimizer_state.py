"""The optimisers' own state as plain arrays, for the training checkpoints of
:func:`gpfactors.models.gp.training.minimize`: an Adam stage's moment estimates and an
L-BFGS stage's history (``*_record``: optimiser -> ``{"kind", "meta", "arrays"}``;
``load_*``: the reverse, a ValueError naming ``resume`` on a record of the other kind).
"""

from __future__ import annotations

import numpy as np
import torch


def to_numpy(value) -> np.ndarray:
    """A tensor (detached, copied) or array-like as a numpy array."""
    return value.detach().numpy().copy() if isinstance(value, torch.Tensor) else np.asarray(value)


def adam_record(opt, stage_params, previous) -> dict:
    arrays = {}
    for i, p in enumerate(stage_params):
        for key, value in opt.state.get(p, {}).items():
            arrays[f"{i}/{key}"] = to_numpy(value)
    return {"kind": "adam", "meta": {"previous": previous, "n": len(stage_params)}, "arrays": arrays}


def load_adam(opt, stage_params, resume: dict) -> float | None:
    if resume.get("kind") != "adam":
        raise ValueError(f"resume: expected an Adam stage's state, got {resume.get('kind')!r}")
    arrays = resume["arrays"]
    for i, p in enumerate(stage_params):
        entries = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.split("/", 1)[0] == str(i)}
        if entries:
            opt.state[p] = {k: torch.tensor(np.array(v)) for k, v in entries.items()}
    previous = resume["meta"]["previous"]
    return None if previous is None else float(previous)


def lbfgs_record(state, tol_change: float, evaluations: int) -> dict:
    arrays = {"d": to_numpy(state["d"]), "prev_flat_grad": to_numpy(state["prev_flat_grad"])}
    scalars = {}
    for key in ("t", "H_diag"):
        value = state[key]
        if isinstance(value, torch.Tensor):
            arrays[key] = to_numpy(value)
        else:
            scalars[key] = value
    for key in ("old_dirs", "old_stps", "ro"):
        for j, v in enumerate(state[key]):
            arrays[f"{key}/{j}"] = to_numpy(v)
    meta = {"n_iter": int(state["n_iter"]), "func_evals": int(state["func_evals"]),
            "prev_loss": float(state["prev_loss"]),
            "tol_change": float(tol_change), "evaluations": int(evaluations), "history": len(state["old_dirs"]),
            "al": len(state["al"]) if "al" in state else None, "scalars": scalars}
    return {"kind": "lbfgs", "meta": meta, "arrays": arrays}


def load_lbfgs(state, resume: dict) -> None:
    if resume.get("kind") != "lbfgs":
        raise ValueError(f"resume: expected an L-BFGS stage's state, got {resume.get('kind')!r}")
    meta, arrays = resume["meta"], resume["arrays"]
    tensor = lambda name: torch.tensor(np.array(arrays[name]))  # noqa: E731
    state["n_iter"] = int(meta["n_iter"])
    state["func_evals"] = int(meta["func_evals"])
    state["prev_loss"] = float(meta["prev_loss"])
    state["d"] = tensor("d")
    state["prev_flat_grad"] = tensor("prev_flat_grad")
    for key in ("t", "H_diag"):
        state[key] = tensor(key) if key in arrays else meta["scalars"][key]
    for key in ("old_dirs", "old_stps", "ro"):
        state[key] = [tensor(f"{key}/{j}") for j in range(int(meta["history"]))]
    if meta.get("al") is not None:
        state["al"] = [None] * int(meta["al"])
