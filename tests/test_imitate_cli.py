"""``gpfactors imitate`` end to end on a short joint-trajectory file (real humanoid trials)."""

import json

import numpy as np
import pytest

from gpfactors.cli import main
from gpfactors.models.imitation.config import LoopSettings
from gpfactors.sim.demonstrations import make_demonstration
from gpfactors.sim.joint_trajectory import load_joint_trajectory, save_joint_trajectory


@pytest.mark.slow
def test_imitate_writes_log_plots_and_a_replayable_motion(tmp_path):
    motion = save_joint_trajectory(tmp_path / "short_squat.json",
                                   make_demonstration("squat", seed=0, length=21).repetitions[0])
    out = tmp_path / "run"
    # --no-keep-balanced: the constrained trial is inferred and re-inferred even where a
    # bootstrap trial balanced for the whole motion
    rc = main(["imitate", "--motion", str(motion), "--bootstrap", "2", "--trials", "1", "--workers", "0",
               "--push-test", "1", "--no-keep-balanced", "--no-progress", "--json", str(tmp_path / "log.json"),
               "--out", str(out)])
    assert rc == 0
    log = json.loads((tmp_path / "log.json").read_text())
    assert log["loop"] == "closed" and log["trials"][-1]["replans"] >= 1
    assert log["settings"]["keep_balanced"] is False and log["trials"][-1]["kept_from"] is None
    assert log["constrained_full_balances"] == int(log["trials"][-1]["balance_duration"] == 21)
    assert set(log["forward_model_error"]) == {"1", "5", "10"}
    assert {"pushes", "open_loop_balanced", "closed_loop_balanced"} <= set(log["push_test"])
    assert log["push_test"]["pushes"] == 1
    assert [t["phase"] for t in log["trials"]] == ["bootstrap", "bootstrap", "constrained"]
    assert [t["index"] for t in log["trials"]] == [1, 2, 3]
    for t in log["trials"]:
        assert {"balance_duration", "balance_loglik", "rms_joint_error"} <= set(t)
        assert 0 <= t["balance_duration"] <= log["motion_length"]
    assert log["motion_length"] == 21
    assert log["kinematic_replay_of"] == f"the joint-trajectory file {motion}" and log["n_repetitions"] is None
    assert 0 <= log["kinematic_replay_duration"] <= 21
    assert "first_full_balance_trial" in log
    for name in ("balance_duration.png", "balance_loglik.png", "trials.json"):
        assert (out / name).stat().st_size > 0
    targets, info = load_joint_trajectory(out / "final_motion.json")
    assert targets.shape == (21, 21) and np.all(np.isfinite(targets))
    assert main(["replay", "--motion", str(out / "final_motion.json")]) == 0


def test_imitate_rejects_bad_arguments(capsys):
    assert main(["imitate", "--trials", "-1", "--no-progress"]) == 2
    assert capsys.readouterr().err.startswith("gpfactors imitate: error: --trials: ")
    assert main(["imitate", "--motion", "no_such_motion.json", "--no-progress"]) == 2
    assert capsys.readouterr().err.startswith("gpfactors imitate: error: --motion: ")


@pytest.mark.parametrize("argv, flag", [
    (["--loop", "half"], "argument --loop: "),
    (["--push-test", "-1"], "--push-test: "),
    (["--replan-every", "0"], "--replan-every: "),
    (["--replan-gate", "1"], "--replan-gate: "),
    (["--replan-gate", "-0.1"], "--replan-gate: "),
    (["--bootstrap-probes", "-2"], "--bootstrap-probes: "),
    (["--bootstrap-probes", "nan"], "--bootstrap-probes: "),
    (["--expected-balance", "-1"], "--expected-balance: "),
])
def test_imitate_rejects_bad_loop_settings(capsys, argv, flag):
    try:
        rc = main(["imitate", *argv, "--no-progress"])
    except SystemExit as exit_:       # argparse's choices
        rc = exit_.code
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith(f"gpfactors imitate: error: {flag}") and err.count("\n") == 1


def test_imitate_rejects_a_clip_that_does_not_parse(tmp_path, capsys):
    clip = tmp_path / "humanoid3d_broken.txt"
    clip.write_text('{"Loop": "wrap", "Frames": [[0.1, 1, 2]]}')
    assert main(["imitate", "--motion", str(clip), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gpfactors imitate: error: --motion: ") and "frames of 44 numbers" in err
    assert err.count("\n") == 1


@pytest.mark.slow
def test_imitate_open_loop_has_no_replans(tmp_path):
    motion = save_joint_trajectory(tmp_path / "short_squat.json",
                                   make_demonstration("squat", seed=0, length=21).repetitions[0])
    assert main(["imitate", "--motion", str(motion), "--bootstrap", "2", "--trials", "1", "--workers", "0",
                 "--loop", "open", "--push-test", "0", "--no-progress", "--json", str(tmp_path / "log.json")]) == 0
    log = json.loads((tmp_path / "log.json").read_text())
    assert log["loop"] == "open" and [t["replans"] for t in log["trials"]] == [0, 0, 0]
    assert log["push_test"] is None and log["median_replan_seconds"] is None


@pytest.mark.slow
def test_replay_and_imitate_agree_on_the_kinematic_replay_and_say_what_they_replay(tmp_path, capsys):
    # imitate's kinematic baseline replays the mean of the time-normalised repetitions ...
    assert main(["imitate", "--motion", "squat", "--seed", "0", "--bootstrap", "1", "--trials", "0",
                 "--workers", "0", "--no-progress", "--json", str(tmp_path / "imitate.json")]) == 0
    printed = capsys.readouterr().out
    log = json.loads((tmp_path / "imitate.json").read_text())
    mean = "the mean of the 5 time-normalised repetitions of the squat demonstration (seed 0)"
    assert log["kinematic_replay_of"] == mean and log["n_repetitions"] == 5
    assert f"kinematic replay of {mean} balanced {log['kinematic_replay_duration']}" in printed
    # ... which `replay --repetition mean` replays too: the same motion, the same balance duration
    assert main(["replay", "--motion", "squat", "--seed", "0", "--repetition", "mean",
                 "--json", str(tmp_path / "mean.json")]) == 0
    printed = capsys.readouterr().out
    mean_replay = json.loads((tmp_path / "mean.json").read_text())
    assert mean_replay["replayed"] == mean and f"kinematic replay of {mean}" in printed
    assert mean_replay["motion_length"] == log["motion_length"] == 63
    assert mean_replay["balance_duration"] == log["kinematic_replay_duration"]
    # plain `replay` replays one repetition (the first): another motion, labelled as such
    assert main(["replay", "--motion", "squat", "--seed", "0", "--json", str(tmp_path / "first.json")]) == 0
    first = json.loads((tmp_path / "first.json").read_text())
    assert first["replayed"] == "repetition 0 of 5 of the squat demonstration (seed 0)"
    assert first["motion_length"] == 63


def test_a_truncated_human_motion_is_labelled():
    from gpfactors.commands.imitate import kinematic_replay_of

    assert kinematic_replay_of("squat", "demonstration", 5, 0, 63, 63) == (
        "the mean of the 5 time-normalised repetitions of the squat demonstration (seed 0)")
    assert kinematic_replay_of("x.json", "joint_trajectory", None, 0, 22, 21) == (
        "the first 21 of 22 steps of the joint-trajectory file x.json")


@pytest.mark.slow
def test_imitate_keeps_a_balanced_trial_by_default(tmp_path, capsys):
    """Without --no-keep-balanced, a constrained trial after a full balance executes that
    trial's actions again: kept_from in the JSON, no re-inference, and the summary line says so."""
    motion = save_joint_trajectory(tmp_path / "short_squat.json",
                                   make_demonstration("squat", seed=0, length=21).repetitions[0])
    rc = main(["imitate", "--motion", str(motion), "--bootstrap", "2", "--trials", "1", "--workers", "0",
               "--push-test", "0", "--no-progress", "--json", str(tmp_path / "log.json")])
    assert rc == 0
    log = json.loads((tmp_path / "log.json").read_text())
    assert log["settings"]["keep_balanced"] is True and log["settings"]["bootstrap_mean"] is True
    assert log["settings"]["replan_gate"] is None and LoopSettings().replan_gate is None   # off by default
    assert log["settings"]["bootstrap_probes"] == 3.0 == LoopSettings().bootstrap_probes
    boot = [t for t in log["trials"] if t["phase"] == "bootstrap"]
    assert any(t["balance_duration"] == 21 for t in boot)  # the short squat's bootstrap balances
    con = log["trials"][-1]
    assert con["kept_from"] in [t["index"] for t in boot if t["balance_duration"] == 21] and con["replans"] == 0
    assert f"1 executed the actions of trial {con['kept_from']} again" in capsys.readouterr().out


def test_the_loop_choices_are_the_librarys():
    """The verb's module keeps ``--loop``'s choices as a literal (it imports no library code
    until it runs): they must be ``LoopSettings``' modes."""
    from gpfactors.commands import imitate
    from gpfactors.models.imitation.config import LOOP_MODES

    assert imitate.LOOP_MODES == LOOP_MODES
