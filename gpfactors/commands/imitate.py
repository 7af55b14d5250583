"""``gpfactors imitate``: dynamic imitation of a demonstrated motion (imitation paper Sec. VI).

Bootstrap trials drawn from the beliefs given the human motion only (executed open loop),
then constrained trials inferred in the DBN with the balance evidence
(``gpfactors.control.imitation_loop``). ``--loop closed`` (the default) re-infers the
remaining slices' actions from the measured state every ``--replan-every`` slices while a
constrained trial runs (``gpfactors.control.closed_loop``; with ``--replan-gate P`` only
where the measured state is unlikely, at level P, under the forward model's one-step
prediction) and, once a trial has balanced
for the whole motion, executes that trial's actions again in the later constrained trials
(``--no-keep-balanced``: infer every one); its first bootstrap trial executes the beliefs'
mean instead of a draw (``--no-bootstrap-mean``: a draw) and the next 2 d that mean offset
by plus and minus ``--bootstrap-probes A`` (default 3) standard deviations along each action
component (0: draws). ``--loop open`` executes each
plan as it is and draws every bootstrap trial (the paper's). After learning,
``--push-test N`` (default 10, 0 skips) executes the final motion under N fixed torso
pushes in both loop modes.

``--motion`` is a built-in demonstration (``squat``, ``one-leg``, ``shallow-squat``,
``weight-shift``: 3-5 noisy repetitions, ``gpfactors.sim.demonstrations``), a DeepMimic
clip (path or shipped name) or a joint-trajectory file (``.json`` / ``.npz``); a clip or a
file is one repetition.

The kinematic baseline (``kinematic_replay_duration``) replays the human motion the
loop imitates: the mean of the demonstration's time-normalised repetitions, truncated to
a whole number of DBN slices (``--stride`` steps each), which ``gpfactors replay
--repetition mean`` replays too; plain ``gpfactors replay`` replays one repetition (the
first), whose balance duration differs. Text and JSON say which (``kinematic_replay_of``).

Outputs: ``--json FILE`` with ``trials`` (``index``, ``phase`` "bootstrap" |
"constrained", ``balance_duration``, ``balance_loglik``, ``rms_joint_error``, ``replans``,
``kept_from``: the trial whose actions it executed again, ...), ``motion_length``,
``loop``, ``constrained_full_balances`` (constrained trials balanced for the whole
motion), ``median_replan_seconds``, ``forward_model_error`` (``{"1": e1, "5": e5, "10":
e10}``: RMS k-slice prediction error on the last trials of their own actions, the model
refitted without them), ``push_test`` (``{"pushes": n, "open_loop_balanced": k1,
"closed_loop_balanced": k2, ...}``, null with ``--push-test 0``),
``kinematic_replay_duration``, ``kinematic_replay_of`` (in words: "the
mean of the 5 time-normalised repetitions of the squat demonstration (seed 0)", with
"first N steps of" where truncated), ``n_repetitions``, ``first_full_balance_trial`` (null
if none) and the run's settings; ``--out DIR`` also writes ``balance_duration.png`` (Fig. 4),
``balance_loglik.png`` (Fig. 5), ``trials.json`` and ``final_motion.json`` (a joint
trajectory that ``gpfactors replay --motion DIR/final_motion.json`` runs). ``--animate FILE``
writes an animation (``.gif``; ``.mp4`` where ffmpeg is on the PATH) of the kinematic replay
beside the final learned motion, each executed again from the standing state to its last
step (``gpfactors.sim.animation.animate_motions``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from gpfactors.commands.replay import MEAN, add_animate_argument, describe_replay
from gpfactors.commands.simulate import add_backend_arguments
from gpfactors.sim.motions import load_demonstrations

HELP = "learn a balanced imitation of a motion by inference in the DBN (bootstrap + constrained trials)"

#: ``--loop`` choices (``gpfactors.models.imitation.config.LOOP_MODES``, not imported here:
#: the verb's module stays light until it runs)
LOOP_MODES = ("closed", "open")

#: library argument names -> the flags that feed them (for error messages)
FLAGS = {"constrained": "--trials", "replan_every": "--replan-every", "replan_gate": "--replan-gate",
         "push_test": "--push-test", "mode": "--loop", "expected_balance": "--expected-balance",
         "bootstrap_probes": "--bootstrap-probes"}


def add_arguments(parser) -> None:
    parser.add_argument("--motion", default="squat",
                        help="squat | one-leg | shallow-squat | weight-shift | a DeepMimic clip | a joint-trajectory "
                             ".json/.npz file")
    parser.add_argument("--seed", type=int, default=0, help="seed of the demonstrations, exploration and inference")
    parser.add_argument("--trials", type=int, default=20, help="constrained trials")
    parser.add_argument("--bootstrap", type=int, default=20, help="bootstrap trials")
    parser.add_argument("--particles", type=int, default=100, help="NBP particles per message")
    parser.add_argument("--inference", choices=("map", "nbp"), default="map",
                        help="inference in the constrained trials (default: %(default)s; nbp: the paper's NBP, "
                             "executing the most probable action sequence over its beliefs' particles)")
    parser.add_argument("--stride", type=int, default=3, help="control steps per DBN slice")
    parser.add_argument("--loop", choices=LOOP_MODES, default="closed",
                        help="constrained trials: re-infer the remaining slices from the measured state while the "
                             "trial runs (closed, the default) or execute the plan as it is (open, the paper's)")
    parser.add_argument("--replan-every", type=int, default=1, metavar="K",
                        help="closed loop: slices executed between two re-inferences (default: %(default)s)")
    parser.add_argument("--replan-gate", type=float, default=0.0, metavar="P",
                        help="closed loop: re-infer only where the measured state's normalized innovation against "
                             "the forward model's one-step prediction exceeds the chi-square quantile 1 - P "
                             "(default: 0, off: at every --replan-every slice)")
    parser.add_argument("--keep-balanced", action=argparse.BooleanOptionalAction, default=True,
                        help="closed loop: once a trial has balanced for the whole motion, execute its actions again "
                             "in the later constrained trials instead of inferring new ones (default: on)")
    parser.add_argument("--bootstrap-mean", action=argparse.BooleanOptionalAction, default=True,
                        help="closed loop: the first bootstrap trial executes the mean of the beliefs the others are "
                             "drawn from (the human motion in the action space) instead of a draw (default: on)")
    parser.add_argument("--bootstrap-probes", type=float, default=3.0, metavar="A",
                        help="closed loop: the 2 d bootstrap trials after the beliefs' mean execute it offset by +A "
                             "and -A standard deviations along each action component, the same at every slice "
                             "(default: %(default)s; 0: draws)")
    parser.add_argument("--push-test", type=int, default=10, metavar="N",
                        help="after learning, execute the final motion under N fixed torso pushes, open and closed "
                             "loop (default: %(default)s; 0 skips)")
    parser.add_argument("--expected-balance", type=float, default=0.0, metavar="W",
                        help="MAP: add the balance cost of the forward model's predictive variance with weight W "
                             "(1: the expected cost; default: %(default)s, off)")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes for the bootstrap trials (default: one per trial, at most the CPUs)")
    add_backend_arguments(parser, workers=False)
    parser.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the trial log as JSON to FILE")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="write the plots of Figs. 4 and 5, the trial log and the final joint trajectory here")
    add_animate_argument(parser, "the kinematic replay beside the final learned motion")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar (it is shown only where stderr is a terminal)")


def plot_trials(summary: dict, out_dir: Path) -> list[Path]:
    """Figs. 4 and 5 of the paper from a summary: balance duration and summed balance
    log-likelihood per trial (bootstrap red, constrained blue). Returns the written paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gpfactors.files import save_figure_atomic

    trials = summary["trials"]
    paths = []
    for field, ylabel, name in (("balance_duration", "balanced time steps", "balance_duration.png"),
                                ("balance_loglik", "sum_t log P(b_t | d_t)", "balance_loglik.png")):
        fig, ax = plt.subplots(figsize=(9, 3.5))
        for phase, colour in (("bootstrap", "tab:red"), ("constrained", "tab:blue")):
            pts = [(t["index"], t[field]) for t in trials if t["phase"] == phase]
            if pts:
                x, y = zip(*pts)
                ax.plot(x, y, "o-", color=colour, label=phase, ms=4)
        if field == "balance_duration":
            ax.axhline(summary["motion_length"], color="k", lw=0.8, ls=":", label="motion length")
            label = ("kinematic replay (mean of the repetitions)" if summary.get("n_repetitions")
                     else "kinematic replay")
            ax.axhline(summary["kinematic_replay_duration"], color="gray", lw=0.8, ls="--", label=label)
        ax.set_xlabel("trial")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{summary.get('motion', '')}: {field.replace('_', ' ')} over trials")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)  # off the data
        fig.tight_layout()
        path = out_dir / name
        save_figure_atomic(fig, path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def kinematic_replay_of(motion: str, source: str, n_repetitions: int | None, seed: int, length: int,
                        used: int) -> str:
    """What the loop's kinematic baseline replays, in words: the human motion (the mean of
    the time-normalised repetitions of ``length`` steps), "the first ``used`` steps of" it
    where the loop truncated it to whole slices."""
    what = describe_replay(motion, source, MEAN, n_repetitions, seed)
    return what if used == length else f"the first {used} of {length} steps of {what}"


def run(args) -> int:
    from gpfactors.control.imitation_loop import run_imitation
    from gpfactors.files import write_json_atomic
    from gpfactors.models.imitation.config import (ImitationConfig, LoopSettings, MAPSettings, NBPSettings,
                                                   TrialSettings, motion_preset)

    # bad input raises ValueError naming its argument: gpfactors.cli reports it with the flag
    for name in ("trials", "bootstrap", "particles", "stride", "replan_every", "push_test"):
        v = getattr(args, name)
        nonneg = name in ("trials", "push_test")
        if v < (0 if nonneg else 1):
            raise ValueError(f"--{name.replace('_', '-')}: expected a {'non-negative' if nonneg else 'positive'} "
                             f"integer, got {v}")
    demos, source = load_demonstrations(args.motion, args.seed)
    config = ImitationConfig(inference=args.inference, stride=args.stride, noise=motion_preset(args.motion),
                             trials=TrialSettings(bootstrap=args.bootstrap, constrained=args.trials,
                                                  workers=args.workers),
                             nbp=NBPSettings(particles=args.particles),
                             map=MAPSettings(expected_balance=args.expected_balance),
                             loop=LoopSettings(mode=args.loop, replan_every=args.replan_every,
                                               keep_balanced=args.keep_balanced,
                                               bootstrap_mean=args.bootstrap_mean,
                                               replan_gate=args.replan_gate or None,
                                               bootstrap_probes=args.bootstrap_probes or None))
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=args.bootstrap + args.trials, desc=f"imitate {args.motion}", unit="trial")

    def progress(rec):
        if bar is not None:
            bar.update(1)
            bar.set_postfix(phase=rec.phase[0], balanced=rec.balance_duration)

    from gpfactors.models.gp.threads import limited_threads
    from gpfactors.sim.trials import use_backend

    use_backend(args.backend, ray_address=args.ray_address)  # the trials' executor, for this run
    try:
        # one BLAS / torch thread: the loop is made of small matrix operations (the re-inferences
        # of a closed-loop trial above all), which threads only slow down on a loaded machine
        with limited_threads(1):
            result = run_imitation(demos, config, seed=args.seed, progress=progress, push_test=args.push_test)
    finally:
        use_backend(None)
        if bar is not None:
            bar.close()
    n_repetitions = len(demos) if source == "demonstration" else None
    replayed = kinematic_replay_of(args.motion, source, n_repetitions, args.seed, demos[0].shape[0],
                                   result.motion_length)
    summary = {"motion": args.motion, "source": source, **result.to_dict(),
               "kinematic_replay_of": replayed, "n_repetitions": n_repetitions,
               "settings": {"bootstrap": args.bootstrap, "trials": args.trials, "particles": args.particles,
                            "inference": args.inference, "stride": args.stride, "loop": args.loop,
                            "replan_every": args.replan_every, "push_test": args.push_test,
                            "expected_balance": args.expected_balance, "keep_balanced": args.keep_balanced,
                            "bootstrap_mean": args.bootstrap_mean, "replan_gate": config.loop.replan_gate,
                            "bootstrap_probes": config.loop.bootstrap_probes}}
    first = summary["first_full_balance_trial"]
    print(f"{args.motion}: {result.motion_length} steps; kinematic replay of {replayed} balanced "
          f"{result.kinematic_replay_duration}; first full-balance trial: {first if first is not None else 'none'}; "
          f"final trial {result.final_trial} (RMS joint error {summary['final_rms_joint_error']:.3f} rad)")
    kept = [t["kept_from"] for t in summary["trials"] if t["kept_from"] is not None]
    print(f"{args.loop} loop: {summary['constrained_full_balances']} of {args.trials} constrained trials balanced for "
          f"the whole motion" + (f"; {len(kept)} executed the actions of trial "
                                 f"{', '.join(map(str, sorted(set(kept))))} again" if kept else "")
          + (f"; median re-inference {summary['median_replan_seconds']:.3f} s"
             if summary["median_replan_seconds"] is not None else ""))
    if summary["push_test"] is not None:
        pt = summary["push_test"]
        print(f"push test ({pt['pushes']} pushes of {pt['impulse']:g} N s): balanced open loop {pt['open_loop_balanced']}, "
              f"closed loop {pt['closed_loop_balanced']}")
    if args.json is not None:
        write_json_atomic(args.json, summary, indent=1)
        print(f"wrote {args.json}")
    if args.out is not None:
        from gpfactors.sim.joint_trajectory import save_joint_trajectory

        args.out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(args.out / "trials.json", summary, indent=1)
        written = plot_trials(summary, args.out)
        written.append(save_joint_trajectory(args.out / "final_motion.json", result.final_targets,
                                             name=f"{args.motion}-imitation",
                                             meta={"trial": result.final_trial, "seed": args.seed}))
        for p in written:
            print(f"wrote {p}")
    if args.animate is not None:
        from gpfactors.sim.animation import animate_motions

        animate_motions(args.animate, [("kinematic replay", result.human_motion),
                                       (f"learned motion (trial {result.final_trial})", result.final_targets)])
        print(f"wrote {args.animate}")
    return 0
