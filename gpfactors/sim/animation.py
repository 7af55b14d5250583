"""Animations of humanoid trials: PyBullet's CPU renderer, labelled panels side by side, GIF or MP4.

What ``gpfactors replay --animate FILE`` and ``gpfactors imitate --animate FILE`` write::

    from gpfactors.sim.animation import AnimationOptions, animate_motions, animate_trials
    animate_motions("squat.gif", [("kinematic replay", human_motion),      # (T, 21) rad each
                                  ("learned motion", learned_targets)])
    animate_trials("replay.gif", [("kinematic replay", trial_result)])    # TrialResults

``animate_motions`` executes each joint-target array open loop from the standing state
(``trials.run_trial``, never stopped at a fall, so a fall is seen to its end), then
``animate_trials`` renders the recorded states: for every ``every``-th row of a trial
(and its last row) the humanoid is posed as recorded (joint angles, torso position and
orientation) in a world of its own and drawn by ``p.getCameraImage`` with
``ER_TINY_RENDERER`` in a DIRECT client (no display, no GPU), from a camera that follows
the torso over the floor. Each trial is one panel (``width`` x ``height`` px, the robot
in the panel's colour), with its label at the top and, at the bottom, the control step
and, once it has fallen, "fell at step K (cause)" in red (the first fallen row is
``fall_step + 1``); a trial that never falls ends with "balanced T/T" in green. Panels
are placed left to right; a shorter trial holds its last frame.

The file: the suffix picks the format. ``.gif`` through Pillow (one palette for the
whole animation, looping), ``.mp4`` through ``ffmpeg`` on the PATH (H.264 where the
build has it), written atomically (``gpfactors.files``). A frame count of N rows per
panel gives ``ceil(N / every)`` frames, plus one where the last row is not among them.

Time: at the defaults, a two-panel animation of a 63-step motion (2 x 33 rendered frames
of 320 x 240 px with shadows) takes under 15 s on one core, the two trials' execution
included; ``shadows=False`` saves about a third of it.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gpfactors.files import atomic_write, write_bytes_atomic

__all__ = ["AnimationOptions", "animate_motions", "animate_trials", "check_animation_path", "compose_panels",
           "render_trial", "write_animation"]

#: the file formats, by suffix
SUFFIXES = (".gif", ".mp4")
#: robot colours (RGBA) of the panels, in turn (orange, green, purple: apart from the blue floor)
PANEL_COLOURS = ((0.90, 0.50, 0.30, 1.0), (0.30, 0.70, 0.40, 1.0), (0.60, 0.40, 0.80, 1.0))
_RED = (200, 30, 30)
_GREEN = (20, 130, 40)
_INK = (20, 20, 20)


@dataclass(frozen=True)
class AnimationOptions:
    """How an animation looks and plays.

    width, height : px of one panel (the file is ``n_panels * width`` x ``height``).
    every : render every ``every``-th control step (and the last); 1 renders all.
    fps : frames per second of the file; ``30 / every`` plays in real time (control at 30 Hz).
    distance : m from the camera to the point it follows; yaw, pitch : degrees, the
        camera's azimuth about the vertical (0 looks at the humanoid's right side, 90 at
        its front) and elevation (negative looks down).
    target_height : m, height of the followed point (above the torso's ground position).
    shadows : cast the robot's shadow on the floor (shows a lifted foot; about 1.8x the
        rendering time).
    """

    width: int = 320
    height: int = 240
    every: int = 2
    fps: float = 15.0
    distance: float = 2.6
    yaw: float = 50.0
    pitch: float = -12.0
    target_height: float = 0.8
    shadows: bool = True

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 32 <= v <= 4096:
                raise ValueError(f"{name}: expected an integer number of pixels in [32, 4096], got {v!r}")
        if isinstance(self.every, bool) or not isinstance(self.every, (int, np.integer)) or self.every < 1:
            raise ValueError(f"every: expected an integer >= 1 (render every n-th control step), got {self.every!r}")
        for name in ("fps", "distance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.number)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a finite number > 0, got {v!r}")
        for name in ("yaw", "pitch", "target_height"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.number)) and math.isfinite(v)):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")


def check_animation_path(path, name: str = "path") -> Path:
    """``path`` as a ``Path`` if an animation can be written there: a ``.gif``, or an
    ``.mp4`` with ``ffmpeg`` on the PATH; else ``ValueError`` starting with ``name``."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"{name}: {str(path)!r}: expected a .gif or .mp4 file name")
    if suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise ValueError(f"{name}: {str(path)!r}: writing .mp4 needs ffmpeg on the PATH, which has none; "
                         "use a .gif instead")
    if path.is_dir():
        raise ValueError(f"{name}: {str(path)!r} is a folder, not a file name")
    return path


def _pil():
    """``(Image, ImageDraw, ImageFont)`` of Pillow, or ``ModuleNotFoundError`` naming the ``sim`` extra."""
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError('gpfactors.sim.animation needs Pillow, which is not installed: '
                                  'pip install "gpfactors[sim]"', name="PIL") from err
    return Image, ImageDraw, ImageFont


def _rows(n_rows: int, every: int) -> list[int]:
    rows = list(range(0, n_rows, every))
    if rows[-1] != n_rows - 1:
        rows.append(n_rows - 1)
    return rows


def _font(ImageFont, size: int):
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # a Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _fit(draw, text: str, font, width: float) -> str:
    """``text``, shortened with an ellipsis to fit ``width`` px."""
    if draw.textlength(text, font=font) <= width:
        return text
    while text and draw.textlength(text + "...", font=font) > width:
        text = text[:-1]
    return text + "..."


def _caption(frame: np.ndarray, label: str, status: str, colour, ImageDraw, ImageFont, Image) -> np.ndarray:
    """``frame`` (H, W, 3) with ``label`` at the top and ``status`` (in ``colour``) at the bottom."""
    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    h, w = frame.shape[:2]
    font = _font(ImageFont, max(10, h // 17))
    pad = max(2, h // 80)
    for text, y, fill in ((label, pad, _INK), (status, None, colour)):
        text = _fit(draw, text, font, w - 4 * pad)
        left, top, right, bottom = draw.textbbox((0, 0), text, font=font)
        y = h - (bottom - top) - 3 * pad if y is None else y
        draw.rectangle([pad, y, pad + right - left + 2 * pad, y + bottom - top + 2 * pad], fill=(255, 255, 255))
        draw.text((2 * pad - left, y + pad - top), text, font=font, fill=fill)
    draw.line([(w - 1, 0), (w - 1, h - 1)], fill=(90, 90, 90), width=2)  # the panels' border
    return np.asarray(img)


def _status(trial, row: int) -> tuple[str, tuple]:
    T = int(trial.joint_targets.shape[0])
    if trial.fall_step is not None and row >= trial.fall_step + 1:
        return f"fell at step {trial.fall_step} ({trial.fall_cause})", _RED
    if trial.fall_step is None and row == T:
        return f"balanced {T}/{T} steps", _GREEN
    return f"step {row}/{T}", _INK


class _RenderWorld:
    """The plane and the humanoid in a DIRECT client, posed (never stepped) for pictures."""

    def __init__(self, solver_iterations: int = 50):
        from gpfactors.sim.humanoid import HumanoidWorld

        self.world = HumanoidWorld(solver_iterations=solver_iterations)
        self.p = self.world._p
        self.links = list(range(-1, self.p.getNumJoints(self.world.body, physicsClientId=self.world.client)))

    def tint(self, rgba) -> None:
        p, w = self.p, self.world
        for link in self.links:
            p.changeVisualShape(w.body, link, rgbaColor=list(rgba), physicsClientId=w.client)

    def pose(self, q: np.ndarray, base_pos: np.ndarray, base_quat: np.ndarray) -> None:
        p, w = self.p, self.world
        for j, qj in zip(w.joint_ids, q):
            p.resetJointState(w.body, j, float(qj), 0.0, physicsClientId=w.client)
        p.resetBasePositionAndOrientation(w.body, list(map(float, base_pos)), list(map(float, base_quat)),
                                          physicsClientId=w.client)

    def picture(self, base_pos: np.ndarray, options: AnimationOptions) -> np.ndarray:
        p, w = self.p, self.world
        target = [float(base_pos[0]), float(base_pos[1]), options.target_height]
        view = p.computeViewMatrixFromYawPitchRoll(target, options.distance, options.yaw, options.pitch, 0.0, 2,
                                                   physicsClientId=w.client)
        proj = p.computeProjectionMatrixFOV(45.0, options.width / options.height, 0.05, 30.0,
                                            physicsClientId=w.client)
        img = p.getCameraImage(options.width, options.height, view, proj, shadow=int(bool(options.shadows)),
                               lightDirection=[1.0, -1.0, 3.0], renderer=p.ER_TINY_RENDERER,
                               physicsClientId=w.client)
        rgba = np.asarray(img[2], dtype=np.uint8).reshape(options.height, options.width, 4)
        return np.ascontiguousarray(rgba[..., :3])

    def close(self) -> None:
        self.world.close()


def render_trial(trial, label: str, options: AnimationOptions = AnimationOptions(), colour=PANEL_COLOURS[0],
                 world: _RenderWorld | None = None) -> np.ndarray:
    """The frames of one panel: ``(N, height, width, 3)`` uint8, one per rendered row.

    trial : a ``trials.TrialResult`` (uses ``q`` (R, 21), ``base_pos`` (R, 3),
        ``base_quat`` (R, 4), ``joint_targets``, ``fall_step``, ``fall_cause``).
    label : the panel's caption; colour : the robot's RGBA (floats in [0, 1]).
    Rows 0, every, 2 every, ... and the last one are rendered (N of them).
    """
    Image, ImageDraw, ImageFont = _pil()
    q, pos, quat = (np.asarray(a, dtype=np.float64) for a in (trial.q, trial.base_pos, trial.base_quat))
    if q.ndim != 2 or q.shape[0] < 1 or pos.shape != (q.shape[0], 3) or quat.shape != (q.shape[0], 4):
        raise ValueError(f"trial: expected q (R, 21), base_pos (R, 3), base_quat (R, 4), got {q.shape}, "
                         f"{pos.shape}, {quat.shape}")
    own = world is None
    world = world or _RenderWorld()
    try:
        world.tint(colour)
        frames = []
        for r in _rows(q.shape[0], options.every):
            world.pose(q[r], pos[r], quat[r])
            status, ink = _status(trial, r)
            frames.append(_caption(world.picture(pos[r], options), label, status, ink, ImageDraw, ImageFont, Image))
    finally:
        if own:
            world.close()
    return np.stack(frames)


def compose_panels(panels: Sequence[np.ndarray]) -> np.ndarray:
    """Panels ``(N_i, H, W_i, 3)`` side by side: ``(max N_i, H, sum W_i, 3)``; a panel with
    fewer frames holds its last one."""
    if not panels:
        raise ValueError("panels: expected at least one panel")
    heights = {p.shape[1] for p in panels}
    if len(heights) != 1 or any(p.ndim != 4 or p.shape[3] != 3 for p in panels):
        raise ValueError(f"panels: expected (N_i, H, W_i, 3) frames of one height, got "
                         f"{[tuple(p.shape) for p in panels]}")
    n = max(p.shape[0] for p in panels)
    held = [np.concatenate([p, np.repeat(p[-1:], n - p.shape[0], axis=0)]) if p.shape[0] < n else p
            for p in panels]
    return np.concatenate(held, axis=2)


def _write_gif(path: Path, frames: np.ndarray, fps: float) -> None:
    Image, _, _ = _pil()
    # one palette for every frame (from the first, middle and last), so colours do not flicker
    ref = np.concatenate([frames[0], frames[len(frames) // 2], frames[-1]], axis=0)
    palette = Image.fromarray(ref).quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    with atomic_write(path, "wb") as fh:
        images[0].save(fh, format="GIF", save_all=True, append_images=images[1:],
                       duration=max(20, round(1000.0 / fps)), loop=0, disposal=1)


def _write_mp4(path: Path, frames: np.ndarray, fps: float) -> None:
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        raise ValueError(f"path: {str(path)!r}: writing .mp4 needs ffmpeg on the PATH, which has none; "
                         "use a .gif instead")
    _, h, w, _ = frames.shape
    with tempfile.TemporaryDirectory(prefix="gpfactors_animation_") as tmp:
        out = os.path.join(tmp, "animation.mp4")
        cmd = [ffmpeg, "-hide_banner", "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24",
               "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
               "-pix_fmt", "yuv420p", "-movflags", "+faststart", out]
        done = subprocess.run(cmd, input=np.ascontiguousarray(frames, dtype=np.uint8).tobytes(),
                              capture_output=True, check=False)
        if done.returncode != 0 or not os.path.exists(out):
            why = (done.stderr.decode(errors="replace").strip().splitlines() or ["no message"])[-1]
            raise OSError(f"{path}: ffmpeg could not write the animation (exit {done.returncode}: {why})")
        with open(out, "rb") as fh:
            write_bytes_atomic(path, fh.read())


def write_animation(path, frames: np.ndarray, fps: float = 15.0) -> Path:
    """Write ``frames`` ``(N, H, W, 3)`` uint8 to ``path`` (``.gif``; ``.mp4`` with ffmpeg),
    atomically, at ``fps`` frames per second; returns the path.

    A GIF stores frame times in 10 ms steps (fps above 50 play at 50); Pillow merges
    consecutive identical frames into one (adding their times), which a rendered trial
    never has (each frame names its step).
    """
    path = check_animation_path(path)
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[3] != 3 or frames.shape[0] < 1 or frames.dtype != np.uint8:
        raise ValueError(f"frames: expected (N, H, W, 3) uint8 with N >= 1, got {frames.shape} {frames.dtype}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected a finite number > 0, got {fps!r}")
    if path.suffix.lower() == ".gif":
        _write_gif(path, frames, fps)
    else:
        _write_mp4(path, frames, fps)
    return path


def animate_trials(path, trials: Sequence[tuple[str, object]], options: AnimationOptions = AnimationOptions(),
                   solver_iterations: int = 50) -> Path:
    """Render labelled trials ``[(label, TrialResult), ...]`` as panels side by side and write
    them to ``path`` (see the module docstring); returns the path.

    The file is ``len(trials) * options.width`` x ``options.height`` px, with as many frames
    as the longest trial's panel (``render_trial``).
    """
    path = check_animation_path(path)
    if not trials:
        raise ValueError("trials: expected at least one (label, TrialResult) pair")
    world = _RenderWorld(solver_iterations)
    try:
        panels = [render_trial(trial, str(label), options, PANEL_COLOURS[k % len(PANEL_COLOURS)], world)
                  for k, (label, trial) in enumerate(trials)]
    finally:
        world.close()
    return write_animation(path, compose_panels(panels), options.fps)


def animate_motions(path, motions: Sequence[tuple[str, np.ndarray]], options: AnimationOptions = AnimationOptions(),
                    solver_iterations: int = 50) -> list:
    """Execute each labelled joint-target array ``[(label, (T_i, 21) rad), ...]`` open loop
    from the standing state (noise-free sensors, not stopped at a fall) and write their
    animation to ``path`` (``animate_trials``). Returns the ``TrialResult`` s, in order.

    A trial depends only on its targets (``trials`` module), so each panel shows what
    ``run_trial`` of those targets gave wherever it ran.
    """
    from gpfactors.sim.trials import check_joint_targets, run_trial

    path = check_animation_path(path)
    if not motions:
        raise ValueError("motions: expected at least one (label, joint_targets) pair")
    targets = [check_joint_targets(m, f"motions[{k}]") for k, (_, m) in enumerate(motions)]
    results = [run_trial(t, seed=0, noise=0.0, solver_iterations=solver_iterations) for t in targets]
    animate_trials(path, [(label, r) for (label, _), r in zip(motions, results)], options, solver_iterations)
    return results
