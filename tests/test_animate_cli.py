"""``gpfactors replay --animate`` and ``gpfactors imitate --animate``: the files they write, their errors."""

import json

import numpy as np
import pytest
from PIL import Image

from gpfactors.cli import main
from gpfactors.sim.demonstrations import make_demonstration
from gpfactors.sim.joint_trajectory import load_joint_trajectory, save_joint_trajectory
from gpfactors.sim.trials import run_trial, standing_targets


def test_replay_animate_writes_a_gif_of_the_whole_replay(tmp_path, capsys):
    motion = save_joint_trajectory(tmp_path / "stand.json", standing_targets(10), name="stand")
    gif = tmp_path / "out" / "stand.gif"
    assert main(["replay", "--motion", str(motion), "--noise", "0", "--animate", str(gif)]) == 0
    assert f"wrote {gif}" in capsys.readouterr().out
    with Image.open(gif) as im:  # default options: 320 x 240 px, every 2nd of the 11 rows
        assert im.size == (320, 240) and im.n_frames == 6


@pytest.mark.parametrize("name, message", [
    ("replay.avi", "expected a .gif or .mp4 file name"),
    ("replay", "expected a .gif or .mp4 file name"),
    ("replay.mp4", "writing .mp4 needs ffmpeg on the PATH, which has none; use a .gif instead"),
])
def test_a_file_that_cannot_be_written_is_refused_before_anything_runs(tmp_path, monkeypatch, capsys, name, message):
    monkeypatch.setenv("PATH", str(tmp_path))  # no ffmpeg
    for verb in ("replay", "imitate"):
        with pytest.raises(SystemExit) as exc:
            main([verb, "--animate", str(tmp_path / name)])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith(f"gpfactors {verb}: error: argument --animate: ") and message in err
        assert err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_imitate_animate_shows_the_replay_beside_the_learned_motion(tmp_path, capsys):
    motion = save_joint_trajectory(tmp_path / "short_squat.json",
                                   make_demonstration("squat", seed=0, length=15).repetitions[0])
    gif, out = tmp_path / "imitation.gif", tmp_path / "run"
    assert main(["imitate", "--motion", str(motion), "--bootstrap", "1", "--trials", "0", "--workers", "0",
                 "--no-progress", "--out", str(out), "--animate", str(gif)]) == 0
    assert f"wrote {gif}" in capsys.readouterr().out
    with Image.open(gif) as im:  # two panels; rows 0, 2, ..., 14 and the last, 15
        assert im.size == (2 * 320, 240) and im.n_frames == 9
        im.seek(im.n_frames - 1)
        last = np.asarray(im.convert("RGB")).astype(int)
    assert np.abs(last[:, :320] - last[:, 320:]).mean() > 2  # the two panels differ
    # the learned panel is the final trial executed again: the same motion, the same balance
    log = json.loads((out / "trials.json").read_text())
    final = next(t for t in log["trials"] if t["index"] == log["final_trial"])
    targets, _ = load_joint_trajectory(out / "final_motion.json")
    assert run_trial(targets, noise=0.0, stop_on_fall=True).balance_duration == final["balance_duration"]
