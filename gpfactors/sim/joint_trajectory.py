"""Joint-trajectory files: a sequence of humanoid joint targets that ``gpfactors replay`` runs.

Written by ``gpfactors imitate`` (or anyone) and read by ``gpfactors replay --motion FILE``.
Two equivalent encodings, chosen by the file suffix:

``.json``::

    {"format": "gpfactors.joint_trajectory", "version": 1,
     "joint_names": ["abdomen_z", ..., "left_elbow"],      # 21 names, humanoid.JOINT_NAMES
     "control_dt": 0.03333333333333333,                    # s per row (optional, default 1/30)
     "joint_targets": [[q_0_0, ..., q_0_20], ...],          # T rows of 21 angles in rad
     "name": "squat-imitation", "meta": {...}}              # optional

``.npz`` (``numpy.savez``): arrays ``joint_targets`` (T, 21) float64 rad, ``joint_names``
(21,) str, optional ``control_dt`` (scalar) and ``name`` (str).

``joint_names`` may list the joints in any order (columns are reordered to
``humanoid.JOINT_NAMES``) but must name each of the 21 joints exactly once. Row t is the
target of control step t, starting from the standing pose ``humanoid.STANDING_POSE``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gpfactors.sim.humanoid import CONTROL_DT, JOINT_NAMES, N_JOINTS

FORMAT = "gpfactors.joint_trajectory"


def save_joint_trajectory(path, joint_targets, name: str = "", meta: dict | None = None,
                          control_dt: float = CONTROL_DT) -> Path:
    """Write joint_targets (T, 21) rad to ``path`` (.json or .npz); returns the path."""
    path = Path(path)
    Q = np.asarray(joint_targets, dtype=np.float64)
    if Q.ndim != 2 or Q.shape[1] != N_JOINTS or Q.shape[0] < 1 or not np.all(np.isfinite(Q)):
        raise ValueError(f"joint_targets: expected a finite (T, {N_JOINTS}) array in rad, got shape {Q.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".json":
        payload = {"format": FORMAT, "version": 1, "joint_names": list(JOINT_NAMES), "control_dt": control_dt,
                   "joint_targets": Q.tolist(), "name": name, "meta": meta or {}}
        path.write_text(json.dumps(payload) + "\n")
    elif path.suffix == ".npz":
        np.savez(path, joint_targets=Q, joint_names=np.array(JOINT_NAMES), control_dt=control_dt, name=name)
    else:
        raise ValueError(f"path: expected a .json or .npz file name, got {path}")
    return path


def load_joint_trajectory(path) -> tuple[np.ndarray, dict]:
    """Read a joint-trajectory file. Returns (joint_targets (T, 21) rad, info dict with
    ``name``, ``control_dt`` and ``meta``). ValueError naming the file on bad content."""
    path = Path(path)
    if path.suffix == ".json":
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path}: not JSON ({err})") from err
        if not isinstance(data, dict) or "joint_targets" not in data or "joint_names" not in data:
            raise ValueError(f"{path}: expected a JSON object with 'joint_targets' and 'joint_names'")
        Q = np.asarray(data["joint_targets"], dtype=np.float64)
        names = [str(n) for n in data["joint_names"]]
        info = {"name": data.get("name", path.stem), "control_dt": float(data.get("control_dt", CONTROL_DT)),
                "meta": data.get("meta", {})}
    elif path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            if "joint_targets" not in z or "joint_names" not in z:
                raise ValueError(f"{path}: expected arrays 'joint_targets' and 'joint_names'")
            Q = np.asarray(z["joint_targets"], dtype=np.float64)
            names = [str(n) for n in z["joint_names"]]
            info = {"name": str(z["name"]) if "name" in z else path.stem,
                    "control_dt": float(z["control_dt"]) if "control_dt" in z else CONTROL_DT, "meta": {}}
    else:
        raise ValueError(f"path: expected a .json or .npz joint-trajectory file, got {path}")
    if Q.ndim != 2 or Q.shape[1] != len(names) or Q.shape[0] < 1:
        raise ValueError(f"{path}: joint_targets of shape {Q.shape} does not match {len(names)} joint_names")
    if sorted(names) != sorted(JOINT_NAMES):
        missing = sorted(set(JOINT_NAMES) - set(names))
        extra = sorted(set(names) - set(JOINT_NAMES))
        raise ValueError(f"{path}: joint_names must name the 21 humanoid joints once each; missing {missing}, "
                         f"unknown {extra}")
    if not np.all(np.isfinite(Q)):
        raise ValueError(f"{path}: joint_targets contain NaN or inf")
    if abs(info["control_dt"] - CONTROL_DT) > 1e-9:
        raise ValueError(f"{path}: control_dt {info['control_dt']} differs from the humanoid's {CONTROL_DT}")
    order = [names.index(n) for n in JOINT_NAMES]
    return Q[:, order], info
