"""A tiny cloth model for the MPC tests: CGPDM on a few short simulated corner paths (cached per process)."""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

#: the reference the tests control against: a swing that the model never saw (seed 3)
REF_SEED = 3
REF_STEPS = 30


@functools.lru_cache(maxsize=1)
def tiny_model():
    """``(model, path, trajectories)``: a CGPDM (d = 4) trained on 4 waypoint paths and 2
    swings of 45 steps, saved to a temporary file (kept for the process)."""
    from gpfactors.control.cloth_mpc_data import simulate_paths
    from gpfactors.models.cloth.cgpdm import CGPDM
    from gpfactors.models.gp.threads import limited_threads

    data = (simulate_paths("waypoints", 4, seed=1, n_steps=45, n_strokes=3)
            + simulate_paths("swing", 2, seed=2, n_steps=45))
    model = CGPDM(latent_dim=4)
    with limited_threads(1):
        model.fit(data, adam_steps=40, lbfgs_steps=20)
    folder = Path(tempfile.mkdtemp(prefix="gpfactors_mpc_test_"))
    path = model.save(folder / "tiny_cgpdm.npz")
    return model, Path(path), data


@functools.lru_cache(maxsize=1)
def reference():
    """The reference trajectory (``ClothTrajectory``, ``REF_STEPS`` steps, index 0)."""
    from gpfactors.control.cloth_mpc_data import simulate_paths

    return simulate_paths("swing", 1, seed=REF_SEED, n_steps=REF_STEPS)[0]
