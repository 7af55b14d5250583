"""``gpfactors mpc``: control the PyBullet cloth with a trained model, closed loop.

    gpfactors mpc --model MODEL --task track|reach --reference DIR --trajectory K
                  [--mismatch mass=1.3,stiffness=0.7,damping=1.0] [--obs-noise SIGMA]
                  [--horizon H] [--solver graph|sampling] [--samples K] [--iterations N]
                  [--refine N] --json F [--out DIR]

MODEL is a CGPDM or MoCGPDM saved by ``gpfactors train``; DIR a dataset folder in the
real layout, K the reference trajectory in it. The world's cloth is the default
``ClothParams`` with mass, stiffness and damping scaled by ``--mismatch``. *track*: the
lower corners follow the reference's; *reach*: they go to the reference's final
lower-corner positions and stay. Decisions run with one BLAS thread (many small matrix
products, which extra threads only slow down). JSON keys (see
:mod:`gpfactors.control.cloth_mpc_tasks`): ``corner_rms_m``, ``replay_corner_rms_m``,
``open_loop_plan_corner_rms_m``, ``tracking_error``, ``replay_error``, ``step_ms``,
``solver``, ``horizon``, ``mismatch`` (and ``open_loop_plan_model_corner_rms_m``,
``step_cpu_ms``, ``plan_cost``, ``task``, ``model_type``, ``trajectory``, ``observe``,
``obs_noise``). ``--out DIR`` holds ``mpc.gif`` (the executed cloth against the
reference), ``executed.npz`` (the three runs' states and controls) and ``mpc.json``.
A cloth that blows up under control is reported as an error (status 1), never as
numbers.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "control the simulated cloth with a trained model (model predictive control, closed loop)"

#: library argument names -> the flags that feed them (for error messages)
FLAGS = {"reference": "--reference", "mismatch": "--mismatch", "obs_noise": "--obs-noise",
         "horizon": "--horizon", "samples": "--samples", "iterations": "--iterations", "refine": "--refine",
         "observed": "--observe",
         "observe": "--observe", "trajectory": "--trajectory", "trajectories": "--trajectory",
         "model": "--model"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, required=True, help="a CGPDM or MoCGPDM saved by 'gpfactors train'")
    parser.add_argument("--task", choices=["track", "reach"], required=True,
                        help="track: lower corners follow the reference's; reach: go to its final ones and hold")
    parser.add_argument("--reference", type=Path, required=True, metavar="DIR",
                        help="dataset folder (state_samples_*/input_samples_* CSV files) holding the reference")
    parser.add_argument("--trajectory", type=int, required=True, metavar="K", help="the reference trajectory's index")
    parser.add_argument("--mismatch", default="mass=1.0,stiffness=1.0,damping=1.0",
                        help="factors of the world's cloth parameters against the default cloth, e.g. "
                             "mass=1.3,stiffness=0.7 (default: %(default)s)")
    parser.add_argument("--obs-noise", type=float, default=0.0, metavar="SIGMA",
                        help="Gaussian noise (metres) on the observed node positions (default: 0)")
    parser.add_argument("--observe", choices=["all", "lower_edge"], default="all",
                        help="observed nodes: all, or the lower edge's only (default: %(default)s)")
    parser.add_argument("--horizon", type=int, default=10, metavar="H", help="control steps planned ahead (default: 10)")
    parser.add_argument("--solver", choices=["graph", "sampling"], default="sampling",
                        help="factor graph (LM) or MPPI sampling (default: %(default)s)")
    parser.add_argument("--samples", type=int, default=None, help="MPPI rollouts per iteration (default: the options')")
    parser.add_argument("--iterations", type=int, default=None,
                        help="LM iterations / MPPI re-weightings per decision (default: the options')")
    parser.add_argument("--refine", type=int, default=None, metavar="N",
                        help="Gauss-Newton iterations on each MPPI plan, 0 for none (default: the options')")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise and of MPPI (default: 0)")
    parser.add_argument("--json", type=Path, required=True, metavar="F", help="write the figures as JSON")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="also write the animation, the runs' states and the JSON here")


def _load(args):
    from gpfactors.control.cloth_mpc_plant import ClothPlant
    from gpfactors.errors import BadFileError
    from gpfactors.models.cloth.model_io import load_model
    from gpfactors.sim.dataset import load_cloth_dataset

    try:
        model = load_model(args.model)
    except BadFileError as err:
        raise ValueError(f"model: {err}") from None
    plant = ClothPlant.from_model(model)
    if not args.reference.is_dir():
        raise ValueError(f"reference: {str(args.reference)!r} is not a dataset folder")
    try:
        trajectories = load_cloth_dataset(args.reference, str(args.trajectory))
    except BadFileError as err:
        raise ValueError(f"reference: {err}") from None
    if not trajectories:
        raise ValueError(f"trajectory: no trajectory {args.trajectory} in {args.reference}")
    ref = trajectories[0]
    if ref.states.shape[1] != plant.D:
        raise ValueError(f"reference: trajectory {args.trajectory} has {ref.states.shape[1]} state columns, "
                         f"the model was trained on {plant.D}")
    return model, plant, ref


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from gpfactors.control.cloth_mpc import MPCOptions
    from gpfactors.control.cloth_mpc_tasks import lower_corners, parse_mismatch, run_task
    from gpfactors.files import write_json_atomic
    from gpfactors.models.gp.threads import limited_threads

    mismatch = parse_mismatch(args.mismatch)  # bad keys fail before anything loads
    if args.obs_noise < 0:
        raise ValueError(f"obs_noise: expected a number >= 0, got {args.obs_noise}")
    changes = {"horizon": args.horizon, "solver": args.solver, "seed": args.seed}
    if args.samples is not None:
        changes["samples"] = args.samples
    if args.iterations is not None:
        changes["iterations"] = args.iterations
    if args.refine is not None:
        changes["refine"] = args.refine
    options = MPCOptions(**changes)
    _, plant, ref = _load(args)
    observe = None if args.observe == "all" else args.observe
    with limited_threads(1):
        result = run_task(plant, ref.states, ref.controls, args.task, options, mismatch=mismatch,
                          obs_noise=args.obs_noise, observe=observe, seed=args.seed)
    episodes = result.pop("episodes")
    payload = {**result, "task": args.task, "model_type": plant.name, "trajectory": int(args.trajectory),
               "observe": args.observe, "obs_noise": float(args.obs_noise)}
    print(f"{args.task} with {plant.name} ({args.solver}, H={args.horizon}), mismatch {args.mismatch}: "
          f"lower corners {1000 * result['corner_rms_m']:.1f} mm RMS (replay {1000 * result['replay_corner_rms_m']:.1f},"
          f" open-loop plan {1000 * result['open_loop_plan_corner_rms_m']:.1f}); Eq. 21 "
          f"{result['tracking_error']:.2f} % (replay {result['replay_error']:.2f} %); "
          f"{result['step_ms']:.1f} ms per decision (median)")
    write_json_atomic(args.json, payload)
    print(f"wrote {args.json}")
    if args.out is not None:
        from gpfactors.control.cloth_mpc_plots import animate_against_reference

        args.out.mkdir(parents=True, exist_ok=True)
        n = plant.n_side
        ref_lower = lower_corners(ref.states, n)
        targets = ref_lower if args.task == "track" else np.repeat(ref_lower[-1:], len(ref_lower), 0)
        animate_against_reference(episodes["mpc"].states, ref.states, args.out / "mpc.gif", targets=targets)
        np.savez(args.out / "executed.npz", reference=ref.states,
                 **{f"{k}_states": e.states for k, e in episodes.items()},
                 **{f"{k}_controls": e.controls for k, e in episodes.items()})
        write_json_atomic(args.out / "mpc.json", payload)
        print(f"wrote {args.out / 'mpc.gif'}, {args.out / 'executed.npz'}, {args.out / 'mpc.json'}")
    return 0
