"""``gpfactors replay``: kinematic replay of a motion on the humanoid (the paper's "purely
kinematic imitation", Fig. 3 second row): the demonstrated joint angles are sent open-loop
as PD targets, and the balance duration, fall and sensor traces are reported.

``--motion`` is one of the built-in demonstrations (``squat``, ``shallow-squat``,
``one-leg``, ``weight-shift``; see ``gpfactors.sim.demonstrations``), a DeepMimic clip (a
path to a ``humanoid3d_*.txt`` file or a shipped name such as ``walk``), or a
joint-trajectory file (``.json`` / ``.npz``, format in ``gpfactors.sim.joint_trajectory``,
as written by ``gpfactors imitate``); ``gpfactors.sim.motions.load_motion`` reads them.

A built-in demonstration has several noisy repetitions: ``--repetition K`` replays the
K-th (default 0), ``--repetition mean`` their mean after time normalisation, the human
motion that ``gpfactors imitate`` replays as its kinematic baseline (there truncated to a
whole number of DBN slices). Their balance durations differ, so both commands say what
they replay.

JSON output (``--json FILE``): ``motion``, ``source`` ("demonstration", "mocap" or
"joint_trajectory"), ``replayed`` (what was replayed, in words: "repetition 0 of 5 of the
squat demonstration (seed 0)"), ``n_repetitions`` (of a demonstration; null otherwise),
``motion_length`` (control steps), ``balance_duration``, ``fell``,
``fall_step`` (null if none), ``fall_cause`` (null, "tilt", "torso_height" or
"contact:<link>"), ``seed``, ``repetition`` (K, "mean", or null for a clip or a file),
``control_dt`` (s), ``body_weight_N``,
``d_names``, ``d_units``, ``pressure_names`` and ``traces``: ``time`` (T+1,), ``d``
(T+1, 6), ``pressures`` (T+1, 8) in N, ``torso_height`` (T+1,) in m, ``joint_angles``
(T+1, 21) in rad.

``--animate FILE`` writes the replay as an animation (``.gif``, or ``.mp4`` where ffmpeg
is on the PATH), rendered by PyBullet's CPU renderer with a camera that follows the
torso, every step to the end of the motion (a fall included): ``gpfactors replay --motion
squat --animate squat.gif`` (``gpfactors.sim.animation``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from gpfactors.sim.motions import load_demonstrations, load_motion

HELP = "replay a demonstration, mocap clip or joint trajectory kinematically on the humanoid"

#: ``--repetition mean``: the mean of a demonstration's time-normalised repetitions
MEAN = "mean"


def _repetition(text: str):
    """``--repetition``: a non-negative integer or ``mean``."""
    if text == MEAN:
        return MEAN
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a repetition number >= 0 or {MEAN!r}, got {text!r}")
    return value


def describe_replay(motion: str, source: str, repetition, n_repetitions: int | None, seed: int) -> str:
    """What a kinematic replay replays, in words, e.g. "repetition 0 of 5 of the squat
    demonstration (seed 0)" or "the mean of the 5 time-normalised repetitions of the squat
    demonstration (seed 0)"; for a clip or a file, "the mocap clip walk"."""
    if source != "demonstration":
        return f"the {'mocap clip' if source == 'mocap' else 'joint-trajectory file'} {motion}"
    if repetition == MEAN:
        return (f"the mean of the {n_repetitions} time-normalised repetitions of the {motion} demonstration "
                f"(seed {seed})")
    return f"repetition {repetition} of {n_repetitions} of the {motion} demonstration (seed {seed})"


def animation_path(text: str) -> Path:
    """``--animate``: a ``.gif``, or an ``.mp4`` where ffmpeg is on the PATH (checked before anything runs)."""
    from gpfactors.sim.animation import check_animation_path

    try:
        return check_animation_path(text, name="--animate")
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err).removeprefix("--animate: ")) from None


def add_animate_argument(parser, what: str) -> None:
    """The ``--animate FILE`` option of replay and imitate; ``what``: what the animation shows."""
    parser.add_argument("--animate", type=animation_path, default=None, metavar="FILE",
                        help=f"write an animation of {what} to FILE (.gif, or .mp4 where ffmpeg is on the PATH), "
                             "rendered by PyBullet's CPU renderer")


def add_arguments(parser) -> None:
    parser.add_argument("--motion", default="squat",
                        help="squat | shallow-squat | one-leg | weight-shift | a DeepMimic clip (path or shipped "
                             "name, e.g. walk) | a joint-trajectory .json/.npz file")
    parser.add_argument("--seed", type=int, default=0, help="seed of the demonstration and sensor noise")
    parser.add_argument("--repetition", type=_repetition, default=0, metavar="K|mean",
                        help=f"which repetition of a demonstration to replay; {MEAN!r}: the mean of the "
                             "time-normalised repetitions, which 'gpfactors imitate' replays as its kinematic "
                             "baseline")
    parser.add_argument("--noise", type=float, default=1.0, help="sensor-noise scale (0: noise-free)")
    parser.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the result as JSON to FILE")
    parser.add_argument("--plot", type=Path, default=None, metavar="PATH", help="save a plot of the sensor traces")
    add_animate_argument(parser, "the replay (to its last step, a fall included)")


def load_replay(motion: str, seed: int, repetition) -> tuple:
    """``(joint_targets (T, 21) rad, source, n_repetitions)`` of ``--motion`` / ``--repetition``
    (n_repetitions: of a demonstration; None for a clip or a file)."""
    if repetition == MEAN:
        from gpfactors.models.imitation.records import human_motion

        demos, source = load_demonstrations(motion, seed)
        return human_motion(demos), source, (len(demos) if source == "demonstration" else None)
    targets, source = load_motion(motion, seed=seed, repetition=repetition)
    n = len(load_demonstrations(motion, seed)[0]) if source == "demonstration" else None
    return targets, source, n


def result_summary(motion: str, source: str, res, seed: int, repetition, n_repetitions: int | None = None) -> dict:
    """The JSON-ready summary of a replay ``TrialResult``."""
    from gpfactors.sim.humanoid import CONTROL_DT
    from gpfactors.sim.humanoid_sensors import D_NAMES, D_UNITS, PRESSURE_NAMES

    return {
        "motion": motion,
        "source": source,
        "replayed": describe_replay(motion, source, repetition, n_repetitions, seed),
        "n_repetitions": n_repetitions,
        "motion_length": res.motion_length,
        "balance_duration": int(res.balance_duration),
        "fell": bool(res.fell),
        "fall_step": None if res.fall_step is None else int(res.fall_step),
        "fall_cause": res.fall_cause,
        "seed": seed,
        "repetition": repetition if source == "demonstration" else None,
        "n_clipped_targets": int(res.n_clipped_targets),
        "control_dt": CONTROL_DT,
        "body_weight_N": float(res.body_weight),
        "d_names": list(D_NAMES),
        "d_units": list(D_UNITS),
        "pressure_names": list(PRESSURE_NAMES),
        "traces": {
            "time": res.times.tolist(),
            "d": res.d.tolist(),
            "pressures": res.pressures.tolist(),
            "torso_height": res.base_pos[:, 2].tolist(),
            "joint_angles": res.q.tolist(),
        },
    }


def plot_traces(summary: dict, path: Path) -> None:
    """Save the gyro, pressure-feature and torso-height traces of ``summary`` to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from gpfactors.files import save_figure_atomic

    tr = summary["traces"]
    t = np.asarray(tr["time"])
    d = np.asarray(tr["d"])
    fig, axes = plt.subplots(3, 1, figsize=(9.5, 7), sharex=True)
    for k in range(2):
        axes[0].plot(t, d[:, k], label=summary["d_names"][k])
    axes[0].set_ylabel("torso gyro (rad/s)")
    for k in range(2, 6):
        axes[1].plot(t, d[:, k], label=summary["d_names"][k])
    axes[1].set_ylabel("pressure features (body weights)")
    axes[2].plot(t, tr["torso_height"], color="k")
    axes[2].set_ylabel("torso height (m)")
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        if summary["fall_step"] is not None:
            ax.axvline((summary["fall_step"] + 1) * summary["control_dt"], color="r", ls="--", lw=1)
        ax.grid(alpha=0.3)
    for ax in axes[:2]:  # beside the traces, not over them
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8)
    status = f"fell at step {summary['fall_step']} ({summary['fall_cause']})" if summary["fell"] else "balanced"
    rep, n = summary.get("repetition"), summary.get("n_repetitions")
    which = "" if n is None else (f", mean of {n} repetitions" if rep == MEAN else f", repetition {rep} of {n}")
    fig.suptitle(f"kinematic replay of {summary['motion']}{which}: {summary['balance_duration']}/"
                 f"{summary['motion_length']} steps balanced, {status}")
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=100)
    plt.close(fig)


def run(args) -> int:
    from gpfactors.files import write_json_atomic
    from gpfactors.sim.trials import run_trial

    # bad input raises ValueError naming its argument (motion:, repetition:, noise:): gpfactors.cli reports it
    targets, source, n_repetitions = load_replay(args.motion, args.seed, args.repetition)
    res = run_trial(targets, seed=args.seed, noise=args.noise)
    summary = result_summary(args.motion, source, res, args.seed, args.repetition, n_repetitions)
    status = (f"fell at step {res.fall_step} ({res.fall_cause})" if res.fell else "stayed balanced")
    print(f"{args.motion} ({source}): kinematic replay of {summary['replayed']}: {res.motion_length} steps, "
          f"balance duration {res.balance_duration}, {status}")
    if args.json is not None:
        write_json_atomic(args.json, summary, indent=None)
        print(f"wrote {args.json}")
    if args.plot is not None:
        plot_traces(summary, args.plot)
        print(f"wrote {args.plot}")
    if args.animate is not None:
        from gpfactors.sim.animation import animate_trials

        print(f"wrote {animate_trials(args.animate, [(f'kinematic replay: {Path(args.motion).name}', res)])}")
    return 0
