"""gpfactors.sim.animation: real PyBullet renders of short humanoid trials, GIF and MP4 files."""

import shutil

import numpy as np
import pytest
from PIL import Image

from gpfactors.sim.animation import (AnimationOptions, animate_motions, animate_trials, check_animation_path,
                                     compose_panels, render_trial, write_animation)
from gpfactors.sim.trials import run_trial, standing_targets

#: small frames, few of them: rows 0, 4, 8, 12, 16 of a 16-step trial
OPTS = AnimationOptions(width=96, height=72, every=4, fps=10.0)
N_FRAMES = 5
#: a 2000 N shove on the torso during the first step topples the standing robot (at step 11)
PUSH = (0, np.array([2000.0, 0.0, 0.0]))


@pytest.fixture(scope="module")
def trials():
    standing = run_trial(standing_targets(16), noise=0.0)
    pushed = run_trial(standing_targets(16), noise=0.0, push=PUSH)
    assert not standing.fell and pushed.fell and pushed.fall_step < 12  # the premise: one stands, one falls
    return standing, pushed


def _warm(frame):
    """Pixels of the orange robot (or red text): red well above blue; floor, sky and black text have none."""
    f = frame.astype(int)
    return (f[..., 0] - f[..., 2]) > 60


def _red_text(frame):
    """Pixels of the red status text (200, 30, 30): the orange robot's shades have G/R near 0.55."""
    f = frame.astype(float)
    return (f[..., 0] > 120) & (f[..., 1] < 0.35 * f[..., 0]) & (f[..., 2] < 0.35 * f[..., 0])


def test_a_panel_has_one_frame_per_rendered_row_and_shows_the_robot(trials):
    standing, _ = trials
    frames = render_trial(standing, "standing", OPTS)
    assert frames.shape == (N_FRAMES, 72, 96, 3) and frames.dtype == np.uint8
    for f in frames:
        assert f.std() > 20  # not blank: floor, sky, robot, captions
        assert _warm(f).sum() > 50  # the robot, in the first panel's colour
        assert not _red_text(f).any()  # it never falls: no red status line


def test_the_same_state_gives_the_same_picture_and_a_fall_changes_it(trials):
    standing, pushed = trials
    a = render_trial(standing, "x", OPTS)
    b = render_trial(pushed, "x", OPTS)
    # both start from the settled standing state; the status line reads "step 0/16" in both
    np.testing.assert_array_equal(a[0], b[0])
    body = (slice(12, 60), slice(None))  # between the captions
    diff = np.abs(a[-1][body].astype(int) - b[-1][body].astype(int)).mean()
    assert diff > 5, diff
    # the fallen panel says so, in red, from the first fallen row (fall_step + 1) on
    assert _red_text(b[-1][60:]).sum() > 10 and not _red_text(a[-1]).any()


def test_animate_trials_writes_a_gif_of_two_labelled_panels(tmp_path, trials):
    standing, pushed = trials
    path = animate_trials(tmp_path / "side_by_side.gif", [("kinematic replay", pushed), ("learned", standing)], OPTS)
    with Image.open(path) as im:
        assert im.format == "GIF" and im.size == (2 * 96, 72) and im.n_frames == N_FRAMES
        assert im.info["duration"] == 100  # ms, 10 fps
        im.seek(N_FRAMES - 1)
        last = np.asarray(im.convert("RGB"))
    left, right = last[:, :96], last[:, 96:]
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 5  # the panels differ
    assert _red_text(left[60:]).sum() > 10 and not _red_text(right).any()  # the left one fell, the right did not
    assert [p.name for p in tmp_path.iterdir()] == ["side_by_side.gif"]  # no temporary file left


def test_animate_motions_executes_the_targets_to_the_end(tmp_path):
    targets = standing_targets(6)
    results = animate_motions(tmp_path / "m.gif", [("stand", targets)], AnimationOptions(width=64, height=48))
    assert len(results) == 1 and results[0].q.shape == (7, 21) and not results[0].fell
    with Image.open(tmp_path / "m.gif") as im:
        assert im.size == (64, 48) and im.n_frames == 4  # rows 0, 2, 4, 6


def test_compose_panels_holds_the_last_frame_of_a_shorter_panel():
    a = np.zeros((3, 4, 5, 3), np.uint8)
    b = np.stack([np.full((4, 2, 3), k, np.uint8) for k in range(1, 6)])
    out = compose_panels([a, b])
    assert out.shape == (5, 4, 7, 3)
    np.testing.assert_array_equal(out[4, :, :5], a[-1])
    np.testing.assert_array_equal(out[:, 0, 5, 0], [1, 2, 3, 4, 5])
    with pytest.raises(ValueError, match="^panels: "):
        compose_panels([a, np.zeros((3, 5, 5, 3), np.uint8)])


def test_bad_file_names_and_options_are_one_clear_error(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match=r"^path: '.*x\.avi': expected a \.gif or \.mp4 file name"):
        check_animation_path(tmp_path / "x.avi")
    with pytest.raises(ValueError, match=r"^--animate: .*expected a \.gif or \.mp4"):
        check_animation_path("noext", name="--animate")
    monkeypatch.setenv("PATH", str(tmp_path))  # no ffmpeg here
    with pytest.raises(ValueError, match=r"^path: .*\.mp4 needs ffmpeg on the PATH"):
        write_animation(tmp_path / "x.mp4", np.zeros((2, 32, 32, 3), np.uint8))
    assert check_animation_path(tmp_path / "x.GIF").name == "x.GIF"
    with pytest.raises(ValueError, match="^frames: "):
        write_animation(tmp_path / "x.gif", np.zeros((2, 32, 32), np.uint8))
    for bad in ({"width": 8}, {"height": 1.5}, {"every": 0}, {"fps": float("nan")}, {"distance": -1.0}):
        with pytest.raises(ValueError, match=f"^{next(iter(bad))}: "):
            AnimationOptions(**bad)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="needs ffmpeg on the PATH")
def test_an_mp4_where_ffmpeg_exists(tmp_path):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(6, 33, 47, 3), dtype=np.uint8)  # odd sizes are padded to even
    path = write_animation(tmp_path / "noise.mp4", frames, fps=12)
    head = path.read_bytes()[:12]
    assert head[4:8] == b"ftyp" and path.stat().st_size > 1000
