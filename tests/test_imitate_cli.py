"""``gpfactors imitate`` end to end on a short joint-trajectory file (real humanoid trials)."""

import json

import numpy as np
import pytest

from gpfactors.cli import main
from gpfactors.sim.demonstrations import make_demonstration
from gpfactors.sim.joint_trajectory import load_joint_trajectory, save_joint_trajectory


@pytest.mark.slow
def test_imitate_writes_log_plots_and_a_replayable_motion(tmp_path):
    motion = save_joint_trajectory(tmp_path / "short_squat.json",
                                   make_demonstration("squat", seed=0, length=21).repetitions[0])
    out = tmp_path / "run"
    rc = main(["imitate", "--motion", str(motion), "--bootstrap", "2", "--trials", "1", "--workers", "0",
               "--no-progress", "--json", str(tmp_path / "log.json"), "--out", str(out)])
    assert rc == 0
    log = json.loads((tmp_path / "log.json").read_text())
    assert [t["phase"] for t in log["trials"]] == ["bootstrap", "bootstrap", "constrained"]
    assert [t["index"] for t in log["trials"]] == [1, 2, 3]
    for t in log["trials"]:
        assert {"balance_duration", "balance_loglik", "rms_joint_error"} <= set(t)
        assert 0 <= t["balance_duration"] <= log["motion_length"]
    assert log["motion_length"] == 21
    assert 0 <= log["kinematic_replay_duration"] <= 21
    assert "first_full_balance_trial" in log
    for name in ("balance_duration.png", "balance_loglik.png", "trials.json"):
        assert (out / name).stat().st_size > 0
    targets, info = load_joint_trajectory(out / "final_motion.json")
    assert targets.shape == (21, 21) and np.all(np.isfinite(targets))
    assert main(["replay", "--motion", str(out / "final_motion.json")]) == 0


def test_imitate_rejects_bad_arguments(capsys):
    assert main(["imitate", "--trials", "-1", "--no-progress"]) == 2
    assert "--trials" in capsys.readouterr().out
    assert main(["imitate", "--motion", "no_such_motion.json", "--no-progress"]) == 2
