"""``gpfactors simulate cloth``: make a swing dataset in the real data's layout.

Example::

    gpfactors simulate cloth --angle 60 --amplitude small --trajectories 20 --seed 0 --out data/sim60

writes ``data/sim60/state_samples_sim_swing_<k>.csv`` and
``data/sim60/input_samples_sim_swing_<k>.csv`` for ``k = 0 .. 19`` (read them back with
``gpfactors.sim.dataset.load_cloth_dataset``). ``--json FILE`` also writes a summary:
``out``, ``tag``, ``trajectories``, ``steps``, ``state_dim``, ``angle``, ``amplitude``,
``seed``, ``max_stretch`` (the largest edge stretch ratio) and ``wall_s``.

Each trajectory is one task (``--backend serial|process|ray``, ``--workers N``,
``--ray-address ADDR``; see ``gpfactors.executors``): the files are the same for every
backend and worker count. The files are written after every trajectory is simulated,
the folder's manifest last, so a run stopped part way never leaves a dataset that loads
as complete.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HELP = "Simulate datasets in the PyBullet worlds (cloth swings, in the real data's layout)."

#: library argument names -> the flags that feed them (for error messages)
FLAGS = {"n_side": "--nodes", "n_trajectories": "--trajectories", "n_steps": "--steps", "path": "--animate",
         "backend": "--backend", "workers": "--workers", "ray_address": "--ray-address"}

#: the value of a bare ``--json`` (deprecated; the summary goes to stdout, as with ``--json -``)
BARE_JSON = object()


def add_backend_arguments(parser: argparse.ArgumentParser, workers: bool = True) -> None:
    """``--backend``, ``--workers`` (unless ``workers`` is False), ``--ray-address`` (see
    ``gpfactors.executors``)."""
    parser.add_argument("--backend", choices=("serial", "process", "ray"), default="process",
                        help="where the tasks run: this process, local worker processes, or a Ray cluster "
                             "(pip install \"gpfactors[ray]\"; default: %(default)s)")
    if workers:
        parser.add_argument("--workers", type=int, default=None,
                            help="worker processes (default: the number of cores); with --backend ray, the most "
                                 "tasks in flight (default: as many as the cluster runs)")
    parser.add_argument("--ray-address", default=None, metavar="ADDR",
                        help="the Ray cluster to join (default: $RAY_ADDRESS, else a local Ray started here)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="world", metavar="WORLD", required=True)
    cloth = sub.add_parser("cloth", help="swing a square cloth held by its two upper corners",
                           description="Swing a square cloth by its two upper corners in butterfly strokes; "
                                       "write state_samples_<tag>_<k>.csv / input_samples_<tag>_<k>.csv under --out.")
    cloth.add_argument("--angle", type=float, default=60.0,
                       help="inclination of the diagonal strokes, degrees from the horizontal (presets: 30, 60, 90, "
                            "120; default: %(default)s)")
    cloth.add_argument("--amplitude", choices=("small", "large"), default="small",
                       help="swing size preset (default: %(default)s)")
    cloth.add_argument("--trajectories", type=int, default=20, help="how many trajectories (default: %(default)s)")
    cloth.add_argument("--first-index", type=int, default=0, help="number of the first trajectory (default: 0)")
    cloth.add_argument("--seed", type=int, default=0, help="dataset seed (default: %(default)s)")
    cloth.add_argument("--steps", type=int, default=None,
                       help="control steps per trajectory at 30 Hz (default: 62 small, 102 large, like the real data)")
    cloth.add_argument("--out", type=Path, required=True, help="output folder (created)")
    cloth.add_argument("--tag", default="sim_swing", help="file tag (default: %(default)s)")
    cloth.add_argument("--npz", type=Path, default=None, help="also save all trajectories to this .npz")
    add_backend_arguments(cloth)
    cloth.add_argument("--nodes", type=int, default=8, help="nodes per side (default: %(default)s -> 192-dim state)")
    cloth.add_argument("--size", type=float, default=0.3, help="side length, m (default: %(default)s)")
    cloth.add_argument("--mass", type=float, default=0.1, help="total mass, kg (default: %(default)s)")
    cloth.add_argument("--stiffness", type=float, default=80.0, help="spring stiffness (default: %(default)s)")
    cloth.add_argument("--damping", type=float, default=0.2, help="spring damping (default: %(default)s)")
    cloth.add_argument("--substeps", type=int, default=6, help="physics steps per 30 Hz control step (default: %(default)s)")
    cloth.add_argument("--animate", type=Path, default=None,
                       help="write an animation of the first trajectory (.gif, or .mp4 where ffmpeg exists)")
    cloth.add_argument("--no-progress", action="store_true",
                       help="no progress bar (it is shown only where stderr is a terminal)")
    cloth.add_argument("--json", nargs="?", const=BARE_JSON, default=None, metavar="FILE",
                       help="write a JSON summary to FILE ('-': print it on stdout; a bare --json, deprecated, "
                            "prints it too)")


def run(args: argparse.Namespace) -> int:
    if args.world != "cloth":  # pragma: no cover - argparse restricts the choice
        raise ValueError(f"WORLD: unknown world {args.world!r}")
    from gpfactors.sim.cloth import ClothParams
    from gpfactors.sim.dataset import save_npz, write_cloth_dataset
    from gpfactors.sim.swing_dataset import make_swing_dataset

    if args.json is BARE_JSON:
        print("gpfactors simulate: warning: --json without FILE is deprecated; give a file name, or '-' for "
              "stdout (--json FILE)", file=sys.stderr)
    # bad values raise ValueError (status 2), a blow-up ClothBlowUpError (status 1): gpfactors.cli reports them
    params = ClothParams(n_side=args.nodes, size=args.size, mass=args.mass, stiffness=args.stiffness,
                         damping=args.damping, substeps=args.substeps)
    t0 = time.perf_counter()
    trajs = make_swing_dataset(args.angle, args.amplitude, args.trajectories, args.seed, n_steps=args.steps,
                               params=params, workers=args.workers, progress=not args.no_progress,
                               first_index=args.first_index, backend=args.backend, ray_address=args.ray_address)
    wall = time.perf_counter() - t0
    write_cloth_dataset(args.out, trajs, tag=args.tag)
    if args.npz is not None:
        save_npz(args.npz, trajs)
    if args.animate is not None:
        from gpfactors.sim.cloth_plot import animate_trajectory

        animate_trajectory(trajs[0], args.animate)
    summary = {
        "out": str(args.out), "tag": args.tag, "trajectories": len(trajs), "steps": trajs[0].n_steps,
        "state_dim": trajs[0].states.shape[1], "angle": args.angle, "amplitude": args.amplitude, "seed": args.seed,
        "max_stretch": max(t.meta["max_stretch"] for t in trajs), "wall_s": wall,
    }
    if args.json is BARE_JSON or args.json == "-":
        print(json.dumps(summary))
        return 0
    print(f"wrote {len(trajs)} trajectories x {summary['steps']} steps ({summary['state_dim']}-dim states) "
          f"to {args.out} in {wall:.1f} s; largest edge stretch {summary['max_stretch']:.2f}")
    if args.json is not None:
        from gpfactors.files import write_json_atomic

        print(f"wrote {write_json_atomic(args.json, summary)}")
    return 0
