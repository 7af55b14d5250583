"""Held-out accuracy (Eq. 21 eps_mean, 95% intervals) per setting and on a mixed set, CGPDM vs MoCGPDM vs baselines (the cloth paper's Fig. 2).

    python benchmarks/cloth_accuracy.py [--quick] [--json PATH] [--sizes 5,10,20] [--setups ...]
                                        [--models cgpdm,mocgpdm,baselines] [--max-dyn-points N]
                                        [--dyn-segment-length L|none|model]

Setups: every setting folder of ../shared/data/cloth (large swings at 60 and 120
degrees, small swings at 30, 60, 90 and 120 degrees), and ``mixed`` — the paper's
"disparate movement ranges": large swings of both angles plus small swings at 30 and 90
degrees, the n training trajectories split evenly over the four (first indices of each).
For n in 5, 10, 20 training trajectories (indices 0..n-1 of a setting), every model is
evaluated open loop (from the first two observations, on the trajectory's own
controls) on held-out trajectories 41-50 of the setting (mixed: 41-45 of each of the
four components, 20 trajectories). Models: CGPDM (default schedule), MoCGPDM (default
settings, 8 loops at most), and the baselines "linear_latent" and "repeat_last" fitted on
the same training trajectories. Errors in %, data frame. Single-threaded BLAS/torch.

``--dyn-segment-length`` sets MoCGPDM's dynamics Gibbs blocks (an int L: segments of L
triples; ``none``: whole trajectories, the paper's; default: the model's, 8). For every
MoCGPDM row the JSON also holds ``mocgpdm_gates_above_1e-4`` (mean number of experts with
gate >= 1e-4 along the held-out rollouts) and ``mocgpdm_step_ms`` (per-step prediction
times of the trained model, ``cloth_scaling.prediction_times``).

Each (setup, size) is one task of :mod:`gpfactors.executors` (``--backend
serial|process|ray``, ``--workers N``, ``--ray-address ADDR``; default serial, so that
the training times are those of one process): the parent loads the trajectories and
ships them with the options, so workers need no data folder; with Ray, this folder is
shipped as the job's working directory.

``--models`` runs a subset (e.g. the slow CGPDM trainings of one grid in one process and
MoCGPDM in another; rows of runs with the same data split combine by (setup, n)).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _harness import parse_args, print_table, write_json  # noqa: E402
from cloth_scaling import prediction_times  # noqa: E402

from gpfactors.executors import BACKENDS, ExecutorOptions, make_executor  # noqa: E402
from gpfactors.models.cloth.cgpdm import CGPDM  # noqa: E402
from gpfactors.models.cloth.evaluation import evaluate_model  # noqa: E402
from gpfactors.models.cloth.baselines import fit_baselines  # noqa: E402
from gpfactors.models.cloth.mocgpdm import MoCGPDM  # noqa: E402
from gpfactors.models.gp.threads import limited_threads  # noqa: E402
from gpfactors.sim.dataset import find_cloth_data, load_cloth_dataset  # noqa: E402

SETTINGS = ["8x8_rng_swing_60_deg", "8x8_rng_swing_120_deg", "8x8_small_swing_30_deg", "8x8_small_swing_60_deg",
            "8x8_small_swing_90_deg", "8x8_small_swing_120_deg"]
MIXED = ["8x8_rng_swing_60_deg", "8x8_rng_swing_120_deg", "8x8_small_swing_30_deg", "8x8_small_swing_90_deg"]


def split(root: Path, setup: str, n: int, n_test: int):
    if setup != "mixed":
        train = load_cloth_dataset(root / setup, list(range(n)))
        test = load_cloth_dataset(root / setup, list(range(41, 41 + n_test)))
        return train, test
    counts = [n // len(MIXED) + (1 if k < n % len(MIXED) else 0) for k in range(len(MIXED))]
    train, test = [], []
    for folder, c in zip(MIXED, counts):
        if c:
            train += load_cloth_dataset(root / folder, list(range(c)))
        test += load_cloth_dataset(root / folder, list(range(41, 41 + max(1, n_test // 2))))
    return train, test


def summary(ev) -> dict:
    e = ev.eps_mean
    return {"eps_mean": float(e.mean), "ci95": [float(e.ci95[0]), float(e.ci95[1])],
            "predict_ms_per_step": ev.predict_ms_per_step}


def gate_locality(model, test) -> dict:
    """Mean number of experts selected (gate >= the model's ``min_gate``; those :class:`MixtureGPPredictor`
    evaluates) along the open-loop rollouts of ``test`` (dynamics inputs
    ``[x_{t-1}, x_t, v_t]`` and latent states the rollout visits), and at the training
    dynamics inputs: ``{"dyn_rollout", "map_rollout", "dyn_train", "n_dyn", "n_map"}``."""
    dyn, mp = [], []
    for tr in test:
        X0 = model.observations_to_latent(tr.states[:2])
        X = model.rollout(X0[0], X0[1], tr.controls)
        V = model.controls.transform(tr.controls)
        Z = np.hstack([X[:-2], X[1:-1], V[1:-1]])
        dyn.append((model.dynamics.gates(Z) > 0).sum(1))
        mp.append((model.mapping.gates(X) > 0).sum(1))
    return {"dyn_rollout": float(np.concatenate(dyn).mean()), "map_rollout": float(np.concatenate(mp).mean()),
            "dyn_train": float((model.dynamics.gates(model.Z) > 0).sum(1).mean()),
            "n_dyn": int(model.dynamics.n_experts), "n_map": int(model.mapping.n_experts)}


def evaluate_setup(task: dict) -> tuple[dict, dict]:
    """One (setup, size) of the grid: train the models on ``task["train"]``, evaluate them
    on ``task["test"]`` (ClothTrajectory lists); returns ``(result, table row)``. A task is
    plain data (trajectories and options), so it runs on any executor backend."""
    setup, n, opts = task["setup"], task["n"], task["options"]
    train, test = task["train"], task["test"]
    with limited_threads(1):
        res = {"setup": setup, "n_train": n, "n_test": len(test), "models": {}}
        wanted = set(opts["models"])
        models = {}
        if "cgpdm" in wanted:
            t0 = time.perf_counter()
            cg = CGPDM(latent_dim=5)
            if opts["quick"]:
                cg.fit(train, adam_steps=50, lbfgs_steps=20)
            else:
                cg.fit(train)
            res["cgpdm_train_s"] = time.perf_counter() - t0
            models["cgpdm"] = cg
        if "mocgpdm" in wanted:
            t0 = time.perf_counter()
            moe = MoCGPDM(seed=0, **opts["mocgpdm"])
            rep = moe.fit(train, loops=2 if opts["quick"] else opts["loops"], adam_steps=30 if opts["quick"] else 100)
            res["mocgpdm_train_s"] = time.perf_counter() - t0
            res["mocgpdm_loops"] = rep.loops
            res["mocgpdm_experts"] = list(moe.n_experts)
            res["mocgpdm_max_dyn_points"] = moe.max_dyn_points
            res["mocgpdm_dyn_segment_length"] = moe.dyn_segment_length
            res["mocgpdm_dyn_sizes"] = np.bincount(moe.z_dyn).tolist()
            res["mocgpdm_gates_above_1e-4"] = gate_locality(moe, test)
            res["mocgpdm_step_ms"] = prediction_times({"mocgpdm": moe})["mocgpdm"]
            models["mocgpdm"] = moe
        if "baselines" in wanted:
            models.update(fit_baselines(train, latent_dim=5))
        for name, m in models.items():
            res["models"][name] = summary(evaluate_model(m, test, name=name))
        if "mocgpdm" in models and opts["min_gates"]:
            own = moe.min_gate
            for g in opts["min_gates"]:
                moe.set_min_gate(g)
                name = f"mocgpdm@{g:g}"
                res["models"][name] = summary(evaluate_model(moe, test, name=name))
                res["models"][name]["selected"] = gate_locality(moe, test)
            moe.set_min_gate(own)
    row = {"setup": setup, "n": n}
    for name in ("cgpdm", "mocgpdm", "linear_latent", "repeat_last") + tuple(
            k for k in res["models"] if k.startswith("mocgpdm@")):
        if name in res["models"]:
            s = res["models"][name]
            row[name] = f"{s['eps_mean']:.2f} [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]"
    row["cg_s"], row["moe_s"] = res.get("cgpdm_train_s", ""), res.get("mocgpdm_train_s", "")
    if "mocgpdm_gates_above_1e-4" in res:
        g = res["mocgpdm_gates_above_1e-4"]
        row["dyn gates>1e-4"] = f"{g['dyn_rollout']:.2f}/{g['n_dyn']}"
        row["map gates>1e-4"] = f"{g['map_rollout']:.2f}/{g['n_map']}"
        row["moe pv ms"] = res["mocgpdm_step_ms"]["predict_var_ms"]
    return res, row


def main() -> int:
    args = parse_args("cloth_accuracy", __doc__.splitlines()[0], extra=lambda p: (
        p.add_argument("--sizes", default=None, help="comma-separated numbers of training trajectories"),
        p.add_argument("--setups", default=None, help="comma-separated setups (setting folders and/or 'mixed')"),
        p.add_argument("--loops", type=int, default=8, help="MoCGPDM loops at most (default: %(default)s)"),
        p.add_argument("--max-dyn-points", type=int, default=None,
                       help="MoCGPDM's dynamics N_max (default: the model's default)"),
        p.add_argument("--dyn-segment-length", default="model",
                       help="MoCGPDM's dyn_segment_length: an int L, 'none' (whole trajectories) or 'model' "
                            "(the model's default; default: %(default)s)"),
        p.add_argument("--min-gates", default=None,
                       help="comma-separated MoCGPDM min_gate values to evaluate the same trained model at "
                            "(rows mocgpdm@G; default: the model's own only)"),
        p.add_argument("--models", default="cgpdm,mocgpdm,baselines",
                       help="comma-separated subset of cgpdm, mocgpdm, baselines (default: %(default)s)"),
        p.add_argument("--backend", choices=BACKENDS, default="serial",
                       help="where the (setup, size) tasks run (default: %(default)s, one after the other, so that "
                            "the training times are those of one process on the machine)"),
        p.add_argument("--workers", type=int, default=None,
                       help="process workers / Ray tasks in flight (default: the cores / the cluster's CPUs)"),
        p.add_argument("--ray-address", default=None, help="the Ray cluster (default: $RAY_ADDRESS or a local Ray)")))
    root = find_cloth_data()
    if root is None:
        print("benchmarks/cloth_accuracy.py: real cloth data not found; skipped")
        return 0
    sizes = [5] if args.quick else [5, 10, 20]
    if args.sizes:
        sizes = [int(s) for s in args.sizes.split(",")]
    setups = ["8x8_rng_swing_60_deg", "mixed"] if args.quick else SETTINGS + ["mixed"]
    if args.setups:
        setups = args.setups.split(",")
    n_test = 4 if args.quick else 10
    wanted = args.models.split(",")
    unknown = set(wanted) - {"cgpdm", "mocgpdm", "baselines"}
    if unknown:
        raise SystemExit(f"--models: unknown {sorted(unknown)}")
    kw = {} if args.max_dyn_points is None else {"max_dyn_points": args.max_dyn_points}
    if args.dyn_segment_length != "model":
        kw["dyn_segment_length"] = (None if args.dyn_segment_length.lower() == "none"
                                    else int(args.dyn_segment_length))
    options = {"models": wanted, "quick": args.quick, "loops": args.loops, "mocgpdm": kw,
               "min_gates": [float(v) for v in args.min_gates.split(",")] if args.min_gates else []}
    tasks = []
    for setup in setups:
        for n in sizes:
            train, test = split(root, setup, n, n_test)
            tasks.append({"setup": setup, "n": n, "options": options, "train": train, "test": test})
    names = [f"{t['setup']} n={t['n']}" for t in tasks]
    out_path = Path(args.json)
    done: dict[int, tuple] = {}

    def on_result(i, value):  # rows as they arrive; the JSON in grid order, of what is done
        done[i] = value
        print_table([value[1]])
        sys.stdout.flush()
        write_json(out_path, {"results": [done[k][0] for k in sorted(done)],
                              "test": "41-50 (mixed: 41-45 of each component)"})

    here = str(Path(__file__).resolve().parent)
    exec_options = ExecutorOptions(backend=args.backend, workers=args.workers, ray_address=args.ray_address,
                                   ray_runtime_env={"working_dir": here})
    with make_executor(exec_options) as executor:
        out = executor.map(evaluate_setup, tasks, names=names, on_result=on_result)
    results, rows = [r for r, _ in out], [row for _, row in out]
    print()
    print_table(rows)
    write_json(out_path, {"results": results, "test": "41-50 (mixed: 41-45 of each component)"})
    return 0


if __name__ == "__main__":
    sys.exit(main())
