"""`gpfactors demo` (the cloth pipeline): simulate, train, roll out, compare, plot — on tiny settings."""

import json
import os
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_demo_runs_end_to_end_on_simulated_cloth(tmp_path):
    out_dir = tmp_path / "demo"
    out = subprocess.run([sys.executable, "-m", "gpfactors", "demo", "--train", "2", "--test", "2", "--steps", "24",
                          "--adam-steps", "15", "--lbfgs-steps", "5", "--moe-loops", "1", "--no-progress", "--out",
                          str(out_dir)],
                         capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    assert "[4/4] plots" in out.stdout
    for name in ("latent_trajectories.png", "predicted_vs_true.png", "error_over_time.png", "model.npz"):
        assert (out_dir / name).stat().st_size > 0
    results = json.loads((out_dir / "results.json").read_text())
    assert set(results["models"]) == {"cgpdm", "mocgpdm", "repeat_last", "linear_latent"}  # side by side
    assert (out_dir / "mocgpdm.npz").stat().st_size > 0
    assert results["frame"] == "grasp"  # the simulator's controls move corner A exactly
    for ev in results["models"].values():
        assert ev["eps_mean"]["mean"] >= 0 and len(ev["per_trajectory"]) == 2


def test_demo_rejects_bad_settings():
    out = subprocess.run([sys.executable, "-m", "gpfactors", "demo", "--train", "0"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2
    assert "--train >= 1" in out.stderr
