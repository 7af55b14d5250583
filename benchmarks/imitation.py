"""Dynamic imitation (imitation paper Fig. 4), closed vs open loop: trials until the inferred motion stays balanced.

For the squat and the one-legged balance (``--seeds``, default 0-5; ``--quick``: seed 0,
10 + 10 trials) and DeepMimic mocap clips (``--clip``, default ``kick,punch``), in each loop
mode of ``--loops`` (default ``closed,open``): the balance duration of kinematic replay,
the first trial balanced for the whole motion (overall and among the constrained trials),
the constrained trials balanced for the whole motion, the RMS joint error of the final
motion to the demonstration, the forward model's k-slice prediction error on the last 5
trials (refitted without them), the push test of the final motion (``--push-test`` pushes,
open and closed loop), the median time of one plan inference and of one closed-loop
re-inference. ``--runs squat:0,one-leg:7,kick:0:open`` runs only those (motion, seed[, loop])
jobs. Every loop runs with one BLAS and torch thread (``limited_threads(1)``).

Targets: closed loop balances the squat and one-leg in at least 18 of 20 constrained trials
on every seed, the first within the first 5 constrained trials; kick and punch in at least
10 of 20 with a final RMS joint error at most 1.5x the open loop's; the push test keeps the
balance in at least 80% of the pushes closed loop and at least twice as many as open loop
(squat and one-leg); median re-inference <= 0.1 s (MAP).

    python benchmarks/imitation.py [--quick] [--json PATH] [--loops closed,open] [--seeds 0,1,2]
        [--clip kick,punch] [--runs M:S,...] [--inference map|nbp] [--push-test N] [--nbp-timing]
        [--nbp-selection marginal|sequence] [--nbp-rounds R] [--nbp-variance-weight W] [--nbp-iterations N]
        [--phase-input] [--local-linear-width W] [--forward-variants] [--expected-balance W] [--stride K]
        [--no-keep-balanced] [--no-bootstrap-mean] [--replan-gate P] [--bootstrap-probes A] [--repeat-check N]
        [--rank-check N] [--push-oracle K] [--scale-check A1,A2,...] [--probe-check A1,A2,...]

``--phase-input`` / ``--local-linear-width W``: the forward model's slice settings
(``ForwardModelSettings``); ``--forward-variants``: after each loop, the k-slice errors of
the plain, phase-input and local-linear forward models refitted to the loop's data.
``--expected-balance W``: MAP plans and re-inferences add the balance cost of the forward
model's predictive variance with weight W (``MAPSettings.expected_balance``, 1 = the
expected cost). ``--stride K``: control steps per DBN slice (default 3).
``--no-keep-balanced``: the closed loop infers every constrained trial, also after one has
balanced for the whole motion (``LoopSettings.keep_balanced=False``; by default it executes
that trial's actions again). ``--no-bootstrap-mean``: the closed loop draws every bootstrap
trial (``LoopSettings.bootstrap_mean=False``; by default its first bootstrap trial executes
the beliefs' mean, the human motion in the action space). ``--replan-gate P``: the closed
loop re-infers a slice only where the measured state's normalized innovation against the
forward model's one-step prediction exceeds the chi-square quantile 1 - P
(``LoopSettings.replan_gate``). ``--bootstrap-probes A``: the closed loop's bootstrap trials
after the beliefs' mean execute the mean offset by +A and -A standard deviations along each
action component in turn (``LoopSettings.bootstrap_probes``). ``--repeat-check N``: the final
motion's joint targets executed N more times under sensor noise the loop never drew
(column ``repeat_balanced``).
``--rank-check N``: does the final forward model rank action sequences by the balance they
reach? N draws around the longest-balanced trial (its actions plus 0.3 times a deviation of
the beliefs), each scored by the balance log-likelihood of the forward GP's mean rollout and
executed (column ``rank_check``: Spearman correlation of score and balance duration, full
balances among all N and among the best-scored quarter; the same correlation over the loop's
own trials, ``in_sample``).
``--push-oracle K``: for every push of the push test (``closed_loop.push_schedule(10, T)``)
under which the final motion falls open loop, K random plans per scale (1 and 4 times the
beliefs' std) that change the final actions from the push's slice on, executed open loop
under the same push and sensor noise (column ``push_oracle``: of the pushes the open loop
falls under, how many any of these plans survives; the longest balance of each): a bound,
by search, on what re-planning in the DBN's action space can recover.
``--scale-check A1,A2,...``: instead of the loops, each clip of ``--clip`` replayed open
loop with its joint targets scaled towards the standing pose by each factor A (1: the
clip, 0: standing still), every joint and the legs alone (hips, knees, ankles; the upper
body keeps the clip's motion): the balance duration, the fall's cause and the RMS joint
error to the clip over the balanced steps (the loops' ``final_rms``). Whether attenuating
a clip's motion can keep the balance within the targets' RMS bound.
``--probe-check A1,A2,...``: instead of the loops, for every motion and seed of the run
the closed loop's bootstrap probes (``dbn.kinematic_probes``) at each amplitude A executed
open loop as the loop executes them (trials 2 to 2d+1): which of them balance for the
whole motion, and per amplitude the runs with at least one that does. Whether the probes'
result holds near the amplitude the loop uses (``LoopSettings.bootstrap_probes``).
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, replace

import numpy as np

from _harness import parse_args, print_table, write_json


def extra(parser):
    parser.add_argument("--inference", choices=("map", "nbp"), default=None,
                        help="constrained-trial inference (default: ImitationConfig's)")
    parser.add_argument("--loops", default="closed,open", help="comma-separated loop modes to run")
    parser.add_argument("--seeds", default=None, help="comma-separated seeds of squat and one-leg (default 0-5)")
    parser.add_argument("--clip", default="kick,punch",
                        help="comma-separated DeepMimic clips for the mocap rows ('' to skip)")
    parser.add_argument("--nbp-selection", choices=("marginal", "sequence"), default=None,
                        help="NBP: execute each belief's mode or the most probable sequence (default: ImitationConfig's)")
    parser.add_argument("--nbp-rounds", type=int, default=None,
                        help="NBP sequence selection: max-product particle rounds (default: ImitationConfig's)")
    parser.add_argument("--nbp-variance-weight", type=float, default=None,
                        help="NBP sequence selection: weight of the GP's predictive variance (default: ImitationConfig's)")
    parser.add_argument("--nbp-iterations", type=int, default=None, help="NBP forward-backward iterations")
    parser.add_argument("--nbp-timing", action="store_true",
                        help="time one NBP inference and one NBP re-inference on each loop's final model")
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--push-test", type=int, default=10, help="pushes of the push test (0 skips)")
    parser.add_argument("--runs", default="",
                        help="comma-separated motion:seed[:loop] jobs to run instead of the default set")
    parser.add_argument("--phase-input", action="store_true",
                        help="forward model: the slice's phase as a GP input (ForwardModelSettings.phase_input)")
    parser.add_argument("--local-linear-width", type=float, default=None,
                        help="forward model: time-varying local linear mean, Gaussian weights of this sd in slices")
    parser.add_argument("--expected-balance", type=float, default=None,
                        help="MAP: weight of the balance cost of the forward model's predictive variance "
                             "(MAPSettings.expected_balance; default: ImitationConfig's)")
    parser.add_argument("--repeat-check", type=int, default=0, metavar="N",
                        help="after each loop, execute the final motion's joint targets N more times under new "
                             "sensor-noise seeds and count the full balances (column repeat_balanced; 0 skips)")
    parser.add_argument("--rank-check", type=int, default=0, metavar="N",
                        help="after each loop, score N draws around the best trial by the forward GP's predicted "
                             "balance, execute them and correlate (column rank_check; 0 skips)")
    parser.add_argument("--push-oracle", type=int, default=0, metavar="K",
                        help="after each loop, K random plans per scale after each push the final motion falls "
                             "under, executed open loop (column push_oracle; 0 skips)")
    parser.add_argument("--probe-check", default="", metavar="A1,A2,...",
                        help="execute the bootstrap probes at each amplitude open loop for every run (no loops; "
                             "module docstring)")
    parser.add_argument("--scale-check", default="", metavar="A1,A2,...",
                        help="replay each --clip scaled towards standing by each factor (no loops; module docstring)")
    parser.add_argument("--no-keep-balanced", action="store_true",
                        help="closed loop: infer every constrained trial, also after one has balanced "
                             "(LoopSettings.keep_balanced=False)")
    parser.add_argument("--no-bootstrap-mean", action="store_true",
                        help="closed loop: draw every bootstrap trial, the first too (LoopSettings.bootstrap_mean="
                             "False; by default the first executes the beliefs' mean)")
    parser.add_argument("--replan-gate", type=float, default=None, metavar="P",
                        help="closed loop: re-infer only where the measured state's innovation exceeds the "
                             "chi-square quantile 1 - P (LoopSettings.replan_gate; default: off, every slice)")
    parser.add_argument("--bootstrap-probes", type=float, default=None, metavar="A",
                        help="closed loop: bootstrap trials 2..2d+1 execute the beliefs' mean offset by +-A standard "
                             "deviations along each action component (LoopSettings.bootstrap_probes; default: "
                             "LoopSettings'; 0: draws)")
    parser.add_argument("--stride", type=int, default=None,
                        help="control steps per DBN slice (ImitationConfig.stride; default: ImitationConfig's)")
    parser.add_argument("--forward-variants", action="store_true",
                        help="after each loop: k-slice errors of the plain, phase-input and local-linear forward "
                             "models refitted (hyperparameters optimised) on the loop's data")


def make_config(args, n_boot: int = 20, n_con: int = 20, motion: str | None = None, loop: str = "closed"):
    """The loop's ImitationConfig: the command line's settings, the rest the defaults
    (the motion's DBN variances, ``motion_preset``)."""
    from gpfactors.models.imitation.config import (ForwardModelSettings, ImitationConfig, LoopSettings, MAPSettings,
                                                   NBPSettings, SequenceSelection, TrialSettings, motion_preset)

    nbp = {k: v for k, v in (("selection", args.nbp_selection), ("iterations", args.nbp_iterations)) if v is not None}
    seq = {k: v for k, v in (("rounds", args.nbp_rounds), ("variance_weight", args.nbp_variance_weight))
           if v is not None}
    top = {"inference": args.inference} if args.inference is not None else {}
    fm = {k: v for k, v in (("phase_input", True if getattr(args, "phase_input", False) else None),
                            ("local_linear_width", getattr(args, "local_linear_width", None))) if v is not None}
    if getattr(args, "stride", None) is not None:
        top["stride"] = args.stride
    if getattr(args, "expected_balance", None) is not None:
        top["map"] = MAPSettings(expected_balance=args.expected_balance)
    gate = {} if getattr(args, "replan_gate", None) is None else {"replan_gate": args.replan_gate}
    if getattr(args, "bootstrap_probes", None) is not None:
        gate["bootstrap_probes"] = args.bootstrap_probes or None
    return ImitationConfig(**top, noise=motion_preset(motion or ""),
                           trials=TrialSettings(bootstrap=n_boot, constrained=n_con, workers=2),
                           forward_model=ForwardModelSettings(**fm),
                           nbp=NBPSettings(particles=args.particles, **nbp), sequence=SequenceSelection(**seq),
                           loop=LoopSettings(mode=loop, keep_balanced=not getattr(args, "no_keep_balanced", False),
                                             bootstrap_mean=not getattr(args, "no_bootstrap_mean", False), **gate))


def run_one(motion, demos, seed, args, n_boot, n_con, loop):
    from gpfactors.control.imitation_loop import run_imitation

    res = run_imitation(demos, make_config(args, n_boot, n_con, motion, loop), seed=seed, push_test=args.push_test)
    summary = res.to_dict()
    T = res.motion_length
    full = [t for t in res.trials if t.balance_duration >= T]
    full_con = [t for t in full if t.phase == "constrained"]
    con = [t for t in res.trials if t.phase == "constrained"]
    inferred = [t.inference_seconds for t in con if t.kept_from is None]
    pt = summary["push_test"] or {}
    fm = summary["forward_model_error"] or {}
    row = {
        "motion": motion, "seed": seed, "loop": loop, "T": T,
        "replay": res.kinematic_replay_duration,
        "first_full": res.first_full_balance_trial,
        "first_full_constrained": full_con[0].index if full_con else None,
        "full_bootstrap": len(full) - len(full_con),
        "full_constrained": len(full_con),
        "n_constrained": len(con),
        "median_con_duration": float(np.median([t.balance_duration for t in con])) if con else None,
        "rms_full_constrained": round(float(np.median([t.rms_joint_error for t in full_con])), 4) if full_con else None,
        "final_rms": round(summary["final_rms_joint_error"], 4),
        "push_open": pt.get("open_loop_balanced"), "push_closed": pt.get("closed_loop_balanced"),
        "pushes": pt.get("pushes"),
        "fm_1": None if fm.get("1") is None else round(fm["1"], 3),
        "fm_5": None if fm.get("5") is None else round(fm["5"], 3),
        "fm_10": None if fm.get("10") is None else round(fm["10"], 3),
        "wall_s": round(res.wall_seconds, 1),
        "inference_s": round(float(np.median(inferred)), 3) if inferred else None,
        "kept": sum(t.kept_from is not None for t in con),
        "replan_s": None if summary["median_replan_seconds"] is None else round(summary["median_replan_seconds"], 4),
        "durations": [t.balance_duration for t in res.trials],
        "push_test": pt,
    }
    if args.repeat_check and res.state is not None:
        row["repeat_balanced"] = repeat_check(res.state, args.repeat_check)
    if args.rank_check and res.state is not None:
        row["rank_check"] = rank_check(res.state, args.rank_check)
    if args.push_oracle and res.state is not None:
        row["push_oracle"] = push_oracle(res.state, args.push_oracle)
    if args.forward_variants and res.state is not None:
        row["forward_variants"] = forward_variants(res.state)
    if args.nbp_timing and res.state is not None and res.state.config.inference != "nbp":
        from gpfactors.models.imitation.planning import infer_actions, replan_actions

        st = res.state
        st.config = replace(st.config, inference="nbp")
        _, secs, _ = infer_actions(st, np.random.default_rng(0))
        row["nbp_inference_s"] = round(secs, 2)
        plan = st.actions[-1]
        t = st.n_slices // 2
        _, secs = replan_actions(st, t, st.start_state, st.start_joints, plan[t - 1], plan, np.random.default_rng(0))
        row["nbp_replan_s"] = round(secs, 2)
    return row, res


def repeat_check(state, n: int) -> int | None:
    """How many of ``n`` executions of the final motion's joint targets (``choose_final``,
    open loop, trial indices 1001..1000+n: sensor noise the loop never drew) balance for the
    whole motion; None where no trial balanced for the whole motion."""
    from gpfactors.control.imitation_loop import choose_final
    from gpfactors.control.imitation_trials import execute

    k = choose_final(state)
    if state.trials[k].balance_duration < state.motion_length:
        return None
    _, results = execute(state, [state.actions[k]] * n, list(range(1001, 1001 + n)))
    return sum(r.balance_duration >= state.motion_length for r in results)


def predicted_balance(state, actions) -> float:
    """Balance log-likelihood (Eq. 3, per slice) of the forward GP's mean rollout of the slice
    ``actions: (T, d)`` from the measured start state: the model's own view of their balance."""
    from gpfactors.models.imitation.records import balance_loglik

    S = state.models.rollout(state.start_state, actions)
    return balance_loglik(S[:, state.config.n_components:], state.config.noise.balance, S.shape[0] - 1)


def deviations(state, n: int, scale: float, seed) -> np.ndarray:
    """``n`` zero-mean draws ``(n, T, d)`` of the kinematic posterior's deviation, its std
    times ``scale``, from ``SeedSequence(seed)``: the perturbations of an action sequence."""
    from gpfactors.models.imitation.dbn import sample_kinematic_posterior

    rng = np.random.default_rng(np.random.SeedSequence(seed))
    return sample_kinematic_posterior(np.zeros_like(state.prior_mean), state.prior_chol, n, rng, scale=scale)


def rank_check(state, n: int, scale: float = 0.3) -> dict:
    """``--rank-check``: n draws around the longest-balanced trial (``best_trial``; its actions
    plus ``scale`` times a deviation of the kinematic posterior), scored by
    ``predicted_balance`` and executed open loop (trial indices 2001..2000+n). Returns the
    Spearman correlation of score and balance duration (``spearman``), the full balances
    among all draws (``full``) and among the best-scored quarter (``full_top_quarter``, of
    ``top``), and the Spearman correlation over the loop's own trials whose actions were
    inferred or drawn (``in_sample``)."""
    from scipy.stats import spearmanr

    from gpfactors.control.imitation_trials import execute
    from gpfactors.models.imitation.planning import best_trial

    b = best_trial(state.trials)
    draws = [state.actions[b] + d for d in deviations(state, n, scale, [state.seed, 98])]
    score = np.array([predicted_balance(state, a) for a in draws])
    _, results = execute(state, draws, list(range(2001, 2001 + n)))
    dur = np.array([r.balance_duration for r in results])
    top = max(1, n // 4)
    own = [i for i, t in enumerate(state.trials) if t.kept_from is None]
    own_score = [predicted_balance(state, state.actions[i]) for i in own]
    own_dur = [state.trials[i].balance_duration for i in own]
    return {"n": n, "around": state.trials[b].index, "spearman": round(float(spearmanr(score, dur).statistic), 3),
            "full": int(np.sum(dur >= state.motion_length)), "top": top,
            "full_top_quarter": int(np.sum(dur[np.argsort(-score)[:top]] >= state.motion_length)),
            "in_sample": round(float(spearmanr(own_score, own_dur).statistic), 3)}


def push_oracle(state, k: int, scales=(1.0, 4.0), n_pushes: int = 10) -> dict:
    """``--push-oracle``: the final motion (``choose_final``) under each push of
    ``push_schedule(n_pushes, T)`` open loop (sensor-noise seed ``trial_seed(seed, 1000 + i)``,
    as ``push_test``); under every push it falls under, ``k`` plans per scale: the final
    actions plus ``scale`` times a deviation of the kinematic posterior on the slices from
    the push's on (the slices before it unchanged), executed open loop under the same push
    and seed. Returns ``{"pushes", "open_loop_balanced", "falling", "recovered"}`` (pushes
    under which at least one plan balanced for the whole motion), ``"per_push"``: for each
    falling push its step, the open loop's balance duration and the longest of the plans'."""
    from gpfactors.control.closed_loop import push_schedule
    from gpfactors.control.imitation_loop import choose_final
    from gpfactors.control.imitation_trials import trial_seed
    from gpfactors.models.imitation.records import slice_targets
    from gpfactors.sim.trials import run_trial

    cfg, T = state.config, state.motion_length
    final = state.actions[choose_final(state)]

    def run(actions, push, seed):
        return run_trial(slice_targets(state.space, actions, state.start_pose, cfg.stride), seed=seed,
                         noise=cfg.trials.sensor_noise, stop_on_fall=True,
                         push=(push.step, np.asarray(push.force))).balance_duration

    per_push, held = [], 0
    for i, p in enumerate(push_schedule(n_pushes, T)):
        seed = trial_seed(state.seed, 1000 + i)
        base = run(final, p, seed)
        if base >= T:
            held += 1
            continue
        best = 0
        for j, scale in enumerate(scales):
            dev = deviations(state, k, scale, [state.seed, 77, i, j])
            dev[:, :p.step // cfg.stride + 1] = 0.0   # targets up to the push's slice are already executed
            best = max([best] + [run(final + d, p, seed) for d in dev])
        per_push.append({"step": p.step, "open_loop": int(base), "best_plan": int(best)})
    return {"pushes": n_pushes, "open_loop_balanced": held, "falling": len(per_push),
            "recovered": sum(r["best_plan"] >= T for r in per_push), "plans_per_push": k * len(scales),
            "per_push": per_push}


#: the forward models of ``--forward-variants``: ForwardModels.fit keywords
FORWARD_VARIANTS = {"plain": {}, "phase": {"phase": True}, "local_linear": {"local_linear": (2.0, 10.0)}}


def forward_variants(state) -> dict:
    """k-slice errors (``k_slice_errors``, k = 1, 5, 10) of each forward model of
    ``FORWARD_VARIANTS`` on two held-out sets of the loop's data: the last 5 trials (fitted
    to the others, a training subset drawn as ``held_out_error`` draws it) and bootstrap
    trials 16-20 (fitted to trials 1-15); every GP's hyperparameters optimised
    (``forward_model.gp_iterations``)."""
    from gpfactors.models.imitation.forward_models import ForwardModels, k_slice_errors
    from gpfactors.models.imitation.records import training_subset

    fm = state.config.forward_model
    data = state.data
    trials = [t.index for t in state.trials]
    splits = {"last5": (data, trials[-5:]),
              "boot16-20": (data.subset(np.nonzero(data.trial <= 20)[0]), [i for i in trials if 16 <= i <= 20])}
    out = {}
    for split, (d, test) in splits.items():
        keep = np.nonzero(~np.isin(d.trial, test))[0]
        if not test or keep.size == 0:
            continue
        rng = np.random.default_rng(np.random.SeedSequence([state.seed, 17]))
        train = training_subset(d.subset(keep), fm.max_points, rng)
        for name, kw in FORWARD_VARIANTS.items():
            m = ForwardModels.fit(train, state.config.n_components, None, True, fm.gp_iterations,
                                  n_slices=state.n_slices, **kw)
            out[f"{split}:{name}"] = {k: round(v, 3) for k, v in k_slice_errors(m, d, test).items()}
    return out


LEG_JOINTS = ("hip", "knee", "ankle")


def scale_check(clip: str, factors) -> list[dict]:
    """``--scale-check``: the clip's kinematic replay scaled towards the standing pose by
    each factor, all joints and the legs alone -> rows of ``clip, joints, scale,
    balance, T, fall_cause, rms``."""
    from gpfactors.sim.humanoid import JOINT_NAMES
    from gpfactors.sim.motions import load_motion
    from gpfactors.sim.trials import run_trial, standing_targets

    motion, _ = load_motion(clip)
    T = motion.shape[0]
    stand = standing_targets(T)
    legs = np.array([any(part in name for part in LEG_JOINTS) for name in JOINT_NAMES])
    rows = []
    for joints, mask in (("all", np.ones(len(JOINT_NAMES), bool)), ("legs", legs)):
        for a in factors:
            targets_ = np.where(mask, stand + a * (motion - stand), motion)
            r = run_trial(targets_, seed=0)
            n = r.balance_duration
            rms = float(np.sqrt(np.mean((r.q[1:n + 1] - motion[:n]) ** 2))) if n else float("nan")
            rows.append({"clip": clip, "joints": joints, "scale": float(a), "balance": n, "T": T,
                         "fall_cause": r.fall_cause, "rms": rms})
            print(rows[-1], flush=True)
    return rows


def probe_check(motion: str, demos, seed: int, args, amplitudes) -> list[dict]:
    """``--probe-check``: the loop's bootstrap probes at each amplitude, executed open loop as
    bootstrap trials 2..2d+1 of seed ``seed`` -> rows of ``motion, seed, amplitude, T,
    sd`` (the standard deviation of each component one unit of amplitude stands for),
    ``durations`` (per probe: component 1 +, component 1 -, component 2 +, ...) and
    ``balanced`` (the probes balanced for the whole motion, as "2+")."""
    from gpfactors.control.imitation_loop import imitation_init
    from gpfactors.control.imitation_trials import execute
    from gpfactors.models.imitation.dbn import kinematic_probes

    state = imitation_init(demos, make_config(args, motion=motion), seed=seed)
    T = state.motion_length
    rows = []
    for a in amplitudes:
        probes = kinematic_probes(state.prior_mean, state.prior_chol, a)
        _, results = execute(state, list(probes), list(range(2, 2 + len(probes))))
        durations = [int(r.balance_duration) for r in results]
        names = [f"{k // 2 + 1}{'+-'[k % 2]}" for k in range(len(probes))]
        sd = [round(float(probes[2 * k, 0, k] - state.prior_mean[0, k]) / a, 5) for k in range(len(probes) // 2)]
        rows.append({"motion": motion, "seed": seed, "amplitude": float(a), "T": T, "sd": sd, "durations": durations,
                     "balanced": " ".join(n for n, du in zip(names, durations) if du >= T) or "none"})
        print(rows[-1], flush=True)
    return rows


def targets(rows, n_boot):
    """The issue's targets from the rows (None where no row measures it)."""
    closed = [r for r in rows if r["loop"] == "closed"]
    demo = [r for r in closed if r["motion"] in ("squat", "one-leg")]
    clips = [r for r in closed if r["motion"] not in ("squat", "one-leg")]
    opens = {(r["motion"], r["seed"]): r for r in rows if r["loop"] == "open"}
    out = {}
    if demo:
        out["demo_18_of_20_every_seed"] = all(r["full_constrained"] >= 0.9 * r["n_constrained"] for r in demo)
        out["demo_first_within_5"] = all(r["first_full_constrained"] is not None
                                         and r["first_full_constrained"] <= n_boot + 5 for r in demo)
        pushed = [r for r in demo if r["pushes"]]
        if pushed:
            out["push_closed_80pct_and_2x_open"] = all(
                r["push_closed"] >= 0.8 * r["pushes"] and r["push_closed"] >= 2 * r["push_open"] for r in pushed)
            out["push_open_falls_in_half"] = all(r["push_open"] <= 0.5 * r["pushes"] for r in pushed)
    if clips:
        out["clips_10_of_20"] = all(r["full_constrained"] >= 0.5 * r["n_constrained"] for r in clips)
        paired = [(r, opens[(r["motion"], r["seed"])]) for r in clips if (r["motion"], r["seed"]) in opens]
        if paired:
            out["clips_rms_within_1.5x_open"] = all(c["final_rms"] <= 1.5 * o["final_rms"] for c, o in paired)
    replans = [r["replan_s"] for r in closed if r["replan_s"] is not None]
    if replans:
        out["median_replan_s"] = float(np.median(replans))
        out["replan_within_0.1s"] = out["median_replan_s"] <= 0.1
    return out


def main():
    args = parse_args("imitation", __doc__.splitlines()[0], extra)
    # the least count of each (a rank correlation needs 2 draws); 0 skips
    for flag, v, least in (("--repeat-check", args.repeat_check, 1), ("--rank-check", args.rank_check, 2),
                           ("--push-oracle", args.push_oracle, 1)):
        if v != 0 and v < least:
            print(f"benchmarks/imitation.py: {flag}: expected 0 or a count of at least {least}, got {v}",
                  file=sys.stderr)
            return 2
    from gpfactors.models.gp.threads import limited_threads
    from gpfactors.sim.motions import load_demonstrations

    if args.scale_check:
        try:
            factors = [float(a) for a in args.scale_check.split(",")]
        except ValueError:
            factors = []
        if not factors or not all(np.isfinite(a) and 0.0 <= a <= 1.0 for a in factors):
            print(f"benchmarks/imitation.py: --scale-check: expected comma-separated factors in [0, 1], "
                  f"got {args.scale_check!r}", file=sys.stderr)
            return 2
        rows = [row for clip in args.clip.split(",") if clip for row in scale_check(clip, factors)]
        print_table(rows, ["clip", "joints", "scale", "balance", "T", "fall_cause", "rms"])
        write_json(args.json, {"scale_check": rows})
        return 0

    seeds = [0] if args.quick else list(range(6))
    if args.seeds:
        seeds = [int(s) for s in args.seeds.split(",")]
    n_boot, n_con = (10, 10) if args.quick else (20, 20)
    loops = [m for m in args.loops.split(",") if m]
    jobs = [(m, s) for m in ("squat", "one-leg") for s in seeds]
    if args.clip:
        jobs += [(c, 0) for c in args.clip.split(",") if c]
    jobs = [(m, s, loops) for m, s in jobs]
    if args.runs:
        # motion:seed (every loop of --loops) or motion:seed:loop
        jobs = [(r.split(":")[0], int(r.split(":")[1]), r.split(":")[2:] or loops) for r in args.runs.split(",")]
    if args.probe_check:
        try:
            amplitudes = [float(a) for a in args.probe_check.split(",")]
        except ValueError:
            amplitudes = []
        if not amplitudes or not all(np.isfinite(a) and a > 0 for a in amplitudes):
            print(f"benchmarks/imitation.py: --probe-check: expected comma-separated amplitudes > 0, "
                  f"got {args.probe_check!r}", file=sys.stderr)
            return 2
        rows = []
        for motion, seed, _ in jobs:
            with limited_threads(1):
                rows += probe_check(motion, load_demonstrations(motion, seed)[0], seed, args, amplitudes)
        print_table(rows, ["motion", "seed", "amplitude", "T", "sd", "balanced"])
        per: dict = {}  # (motion, amplitude) -> [runs with a balanced probe, runs]
        for r in rows:
            count = per.setdefault((r["motion"], r["amplitude"]), [0, 0])
            count[0] += r["balanced"] != "none"
            count[1] += 1
        summary = [{"motion": m, "amplitude": a, "runs_with_a_balanced_probe": k, "runs": n}
                   for (m, a), (k, n) in per.items()]
        print_table(summary, ["motion", "amplitude", "runs_with_a_balanced_probe", "runs"])
        write_json(args.json, {"probe_check": rows, "summary": summary})
        return 0
    rows = []
    t0 = time.perf_counter()
    for motion, seed, job_loops in jobs:
        demos, _ = load_demonstrations(motion, seed)
        for loop in job_loops:
            with limited_threads(1):
                row, _ = run_one(motion, demos, seed, args, n_boot, n_con, loop)
            rows.append(row)
            print({k: v for k, v in row.items() if k not in ("durations", "push_test", "forward_variants")}, flush=True)
            for key, err in row.get("forward_variants", {}).items():
                print(f"  forward model {key}: k-slice RMS {err}", flush=True)
            write_json(args.json, {"rows": rows, "partial": True})
    total = time.perf_counter() - t0
    cols = ["motion", "seed", "loop", "T", "replay", "first_full", "first_full_constrained", "full_bootstrap",
            "full_constrained", "median_con_duration", "final_rms", "push_open", "push_closed", "fm_1", "fm_5",
            "fm_10", "wall_s", "inference_s", "replan_s"]
    if args.nbp_timing:
        cols += ["nbp_inference_s", "nbp_replan_s"]
    print_table(rows, cols)
    met = targets(rows, n_boot)
    for k, v in met.items():
        print(f"target {k}: {v}")
    print(f"whole benchmark {total:.0f} s")
    config = make_config(args, n_boot, n_con)
    cfg = {k: v for k, v in asdict(config).items() if k not in ("noise", "loop")}
    cfg["loop"] = {k: v for k, v in asdict(config.loop).items() if k != "mode"}  # the mode is per row
    write_json(args.json, {"rows": rows, "bootstrap_trials": n_boot, "constrained_trials": n_con,
                           "inference": config.inference, "loops": loops, "config": cfg, "targets": met,
                           "total_seconds": total})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
