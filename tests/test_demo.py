"""`gpfactors demo` (initial GP-factor version): runs fast and the MAP beats the measurements."""

import json
import subprocess
import sys


def test_demo_smooths_the_pendulum(tmp_path):
    out_json = tmp_path / "demo.json"
    out = subprocess.run([sys.executable, "-m", "gpfactors", "demo", "--steps", "60", "--train", "40",
                          "--json", str(out_json)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "[3/3] MAP" in out.stdout
    figures = json.loads(out_json.read_text())
    assert figures["final_error"] < figures["initial_error"]
    # GP dynamics + measurements beat the raw measurements, and recover the unmeasured velocity
    assert figures["angle_rmse_map"] < 0.5 * figures["angle_rmse_measured"]
    assert figures["velocity_rmse_map"] < 0.2 * figures["velocity_rms"]


def test_demo_rejects_bad_settings():
    out = subprocess.run([sys.executable, "-m", "gpfactors", "demo", "--steps", "1"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode != 0
    assert "--steps >= 2" in out.stderr
