"""Model predictive control of the PyBullet cloth with learned models, under model mismatch.

    python benchmarks/cloth_mpc.py [--quick] [--json PATH] [--cache DIR] [--references N] [--reference-seed S]
        [--episodes N] [--samples K] [--iterations N] [--refine N] [--only-track] [--limits]

Training data (simulated in the nominal world, ``ClothParams()``: 8x8 nodes, 0.3 m,
0.1 kg): random three-dimensional waypoint paths of both upper corners with holds
(``simulate_paths("waypoints")``, 8 x 90 steps, seed 1) and large butterfly swings at 60
degrees that end in a hold (``simulate_paths("swing", amplitude="large")``: 2 s of swing,
then 1.5 s still; 6 x 105 steps, seed 2): the swing presets alone never
move the corners along x nor let the cloth come to rest, which *reach* needs. Models:
CGPDM (100 Adam steps + 50 L-BFGS iterations), MoCGPDM (3 loops of 50 Adam steps) and,
as the same controller's model for comparison, the linear latent baseline, each fitted
twice: on those trajectories, then on those plus 12 *track* runs of its own controller
(the first fit's, MPPI with 64 rollouts x 2 re-weightings and no Gauss-Newton refinement)
on large swings of seed 11 in the nominal world
(:func:`~gpfactors.control.cloth_mpc_tasks.controller_episodes`; the corner motions a
controller makes, which the paths above never show; ``--episodes N`` runs, 0: the first fit
alone). The trained models are cached under
``--cache`` (default: a folder in the system's temp directory) and reused by later runs
with the same settings.

References: large swings that end in a hold, seed 3 (``--reference-seed``; training uses
seeds 1, 2 and 11, so a reference is never seen in training), 105 steps
(3.5 s). World: mass x1.3, stiffness x0.7 (damping x1). For each reference: *track* and
*reach* (:mod:`gpfactors.control.cloth_mpc_tasks`) with CGPDM and both solvers (H = 10),
with MoCGPDM and linear_latent (sampling solver), and partial observation (the 8 nodes
of the lower edge, 2 mm noise) with CGPDM and both solvers. Decisions run with one BLAS
thread. The controller measured: MPPI with 64 rollouts (``--samples``) x 1 weighting
(``--iterations``) and one Gauss-Newton iteration on each plan (``--refine``,
``MPCOptions.refine``). ``--amplitude small``: the same with the small swing preset. ``step_ms`` is the
median wall time of a decision, ``step_cpu_ms`` its process CPU time (the machine's other
jobs slow the wall time, much less the CPU time); ``plan_cost`` the median cost of the
plans under the model (the same formula for both solvers).
``--quick``: 4 + 3 shorter training trajectories, one reference of 60 steps,
one episode per refit.

``--only-track``: only *track* with the sampling solver and every model, fully observed.
``--limits``: instead, what limits *track* (CGPDM and MoCGPDM, sampling solver): the
closed loop in the mismatched world and in the nominal one (the model's own cloth), the
controller's plan in the model's own world (``open_loop_plan_model_corner_rms_m``: the
model as the world, where the model is exact), and each model's k-step prediction of the
reference's lower corners under the reference's own controls (``prediction_corner_rms``,
k = 1, 5, 10).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _harness import parse_args, print_table, write_json  # noqa: E402

import numpy as np  # noqa: E402

from gpfactors.control.cloth_mpc import MPCOptions  # noqa: E402
from gpfactors.control.cloth_mpc_data import simulate_paths  # noqa: E402
from gpfactors.control.cloth_mpc_plant import ClothPlant  # noqa: E402
from gpfactors.control.cloth_mpc_tasks import controller_episodes, prediction_corner_rms, run_task  # noqa: E402
from gpfactors.models.gp.threads import limited_threads  # noqa: E402

MISMATCH = {"mass": 1.3, "stiffness": 0.7, "damping": 1.0}


def _extra(parser):
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "gpfactors_cloth_mpc",
                        help="folder of cached trained models (default: %(default)s)")
    parser.add_argument("--references", type=int, default=None, help="reference trajectories (default 2, quick 1)")
    parser.add_argument("--reference-seed", type=int, default=3,
                        help="seed of the reference swings (default: %(default)s; training uses seeds 1 and 2, the "
                             f"controllers' training episodes {EPISODE_SEED})")
    parser.add_argument("--amplitude", choices=["large", "small"], default="large",
                        help="swing preset of the training swings and the references (default: %(default)s)")
    parser.add_argument("--episodes", type=int, default=None, metavar="N",
                        help="own-controller track runs each model is refitted on (default 12, quick 1; 0: the "
                             "first fit alone)")
    parser.add_argument("--only-track", action="store_true",
                        help="only the track rows of the sampling solver with every model, fully observed")
    parser.add_argument("--refine", type=int, default=None, metavar="N",
                        help="Gauss-Newton iterations on each MPPI plan of the controllers measured "
                             "(MPCOptions.refine; default 1; the refit's episodes use none)")
    parser.add_argument("--samples", type=int, default=None, metavar="K",
                        help="MPPI rollouts per iteration of the controllers measured (default 64)")
    parser.add_argument("--iterations", type=int, default=None, metavar="N",
                        help="MPPI re-weightings per decision of the controllers measured (default 1)")
    parser.add_argument("--limits", action="store_true",
                        help="measure what limits track instead (module docstring): both worlds, the plan in the "
                             "model's own world, the models' k-step predictions")


#: seed of the swings the controllers track for their training episodes (training data
#: uses seeds 1 and 2; the references of the figures seed 3 by default)
EPISODE_SEED = 11


def settings(quick: bool, amplitude: str = "large") -> dict:
    """The benchmark's settings; ``episodes``: (count, seed, steps) of the swings each
    model's own controller tracks for its refit (:func:`train_models`), with MPPI of
    ``episode_mppi``: (samples, iterations) and no refinement; ``controller``: the
    sampling solver's settings of the rows measured."""
    controller = {"samples": 64, "iterations": 1, "refine": 1}
    if quick:
        return {"waypoints": (4, 90), "swings": (3, 105, amplitude), "ref_steps": 60, "cgpdm": (60, 30),
                "mocgpdm": (2, 30), "episode_mppi": (64, 2), "episodes": (1, EPISODE_SEED, 60),
                "controller": controller}
    return {"waypoints": (8, 90), "swings": (6, 105, amplitude), "ref_steps": 105, "cgpdm": (100, 50),
            "mocgpdm": (3, 50), "episode_mppi": (64, 2), "episodes": (12, EPISODE_SEED, 105),
            "controller": controller}


def training_data(s: dict):
    return (simulate_paths("waypoints", s["waypoints"][0], seed=1, n_steps=s["waypoints"][1])
            + simulate_paths("swing", s["swings"][0], seed=2, n_steps=s["swings"][1], amplitude=s["swings"][2]))


def _cached(cache: Path, name: str, s: dict, fit):
    from gpfactors.models.cloth.model_io import load_model

    key = hashlib.sha256(json.dumps([name, s], sort_keys=True, default=str).encode()).hexdigest()[:12]
    path = cache / f"{name}_{key}.npz"
    if path.is_file():
        return load_model(path), 0.0, str(path)
    t0 = time.perf_counter()
    model = fit()
    seconds = time.perf_counter() - t0
    cache.mkdir(parents=True, exist_ok=True)
    model.save(path)
    return model, seconds, str(path)


def train_models(s: dict, cache: Path, data) -> tuple[dict, dict]:
    """Each model in two fits: on ``data``, then on ``data`` plus its own controller's
    episodes (:func:`gpfactors.control.cloth_mpc_tasks.controller_episodes`: the first
    fit's controller tracks ``s["episodes"]`` swings in the nominal world). Returns the
    refitted plants and, per model, the fits' times, files and the episodes' corner RMS."""
    from gpfactors.models.cloth.cgpdm import CGPDM
    from gpfactors.models.cloth.mocgpdm import MoCGPDM

    def fit_cgpdm(trajectories):
        m = CGPDM(latent_dim=5)
        m.fit(trajectories, adam_steps=s["cgpdm"][0], lbfgs_steps=s["cgpdm"][1])
        return m

    def fit_mocgpdm(trajectories):
        m = MoCGPDM(latent_dim=5, seed=0)
        m.fit(trajectories, loops=s["mocgpdm"][0], adam_steps=s["mocgpdm"][1])
        return m

    n_ep, ep_seed, ep_steps = s["episodes"]
    episode_refs = (simulate_paths("swing", n_ep, seed=ep_seed, n_steps=ep_steps, amplitude=s["swings"][2])
                    if n_ep else [])
    ep_samples, ep_iterations = s["episode_mppi"]
    options = MPCOptions(horizon=10, samples=ep_samples, iterations=ep_iterations, refine=0)
    plants, info = {}, {}
    for name, fit, cached in (("cgpdm", fit_cgpdm, True), ("mocgpdm", fit_mocgpdm, True),
                              ("linear_latent", ClothPlant.linear_latent, False)):
        with limited_threads(1):
            if cached:
                key = {k: s[k] for k in ("waypoints", "swings", name)}
                model, seconds, path = _cached(cache, name, key, lambda: fit(data))
                first = ClothPlant.from_model(model)
            else:
                first, seconds, path = fit(data), 0.0, None
            episodes = []  # collected only where the refit is not cached

            def refit():
                episodes.extend(controller_episodes(first, episode_refs, options))
                return fit(data + episodes)
            if not episode_refs:  # --episodes 0: the first fit alone
                plants[name], seconds2, path2 = first, 0.0, path
            elif not cached:
                plants[name], seconds2, path2 = refit(), 0.0, None
            else:
                key2 = {**key, "episodes": s["episodes"], "samples": ep_samples, "iterations": ep_iterations}
                model2, seconds2, path2 = _cached(cache, f"{name}_refit", key2, refit)
                plants[name] = ClothPlant.from_model(model2)
        info[name] = {"train_seconds": seconds + seconds2, "file": path2, "first_fit_file": path,
                      "episode_corner_rms_m": [ep.meta["corner_rms_m"] for ep in episodes] or None}
    return plants, info


def main() -> int:
    args = parse_args("cloth_mpc", __doc__.splitlines()[0], _extra)
    s = settings(args.quick, args.amplitude)
    if args.episodes is not None:
        if args.episodes < 0:
            print(f"benchmarks/cloth_mpc.py: --episodes: expected a count >= 0, got {args.episodes}", file=sys.stderr)
            return 2
        s["episodes"] = (args.episodes,) + tuple(s["episodes"][1:])
    n_refs = args.references or (1 if args.quick else 2)
    t_start = time.perf_counter()
    data = training_data(s)
    plants, train_info = train_models(s, args.cache, data)
    refs = simulate_paths("swing", n_refs, seed=args.reference_seed, n_steps=s["ref_steps"], amplitude=s["swings"][2])
    for key in ("samples", "iterations", "refine"):
        if getattr(args, key) is not None:
            s["controller"][key] = getattr(args, key)
    base = MPCOptions(horizon=10, **s["controller"])
    if args.limits:
        rows = limit_rows(plants, refs, base)
        write_json(args.json, {"quick": args.quick, "settings": s, "mismatch": MISMATCH, "references": n_refs,
                               "reference_seed": args.reference_seed, "training": train_info, "limits": rows,
                               "loadavg": os.getloadavg()[0], "wall_s": time.perf_counter() - t_start})
        return 0
    cases = []
    for task in ("track", "reach"):
        for model, solver, observe, noise in (("cgpdm", "sampling", None, 0.0), ("cgpdm", "graph", None, 0.0),
                                              ("mocgpdm", "sampling", None, 0.0),
                                              ("linear_latent", "sampling", None, 0.0),
                                              ("cgpdm", "sampling", "lower_edge", 0.002),
                                              ("cgpdm", "graph", "lower_edge", 0.002)):
            if not args.only_track or (task, solver, observe) == ("track", "sampling", None):
                cases.append((task, model, solver, observe, noise))
    rows = []
    for task, model, solver, observe, noise in cases:
        per_ref = []
        for ref in refs:
            options = base.replace(solver=solver, iterations=3 if solver == "graph" else base.iterations)
            with limited_threads(1):
                r = run_task(plants[model], ref.states, ref.controls, task, options, mismatch=MISMATCH,
                             obs_noise=noise, observe=observe, seed=ref.index)
            r.pop("episodes")
            per_ref.append(r)
        row = {"task": task, "model": model, "solver": solver, "observe": observe or "all", "obs_noise_m": noise}
        for key in ("corner_rms_m", "replay_corner_rms_m", "open_loop_plan_corner_rms_m", "tracking_error",
                    "replay_error", "step_ms", "step_cpu_ms", "plan_cost"):
            row[key] = float(np.mean([r[key] for r in per_ref]))
        row["per_reference"] = per_ref
        rows.append(row)
        print(f"{task:5s} {model:13s} {solver:8s} {row['observe']:10s} corner {1000 * row['corner_rms_m']:.2f} mm "
              f"(replay {1000 * row['replay_corner_rms_m']:.2f}, plan {1000 * row['open_loop_plan_corner_rms_m']:.2f})"
              f" eq21 {row['tracking_error']:.2f}% step {row['step_ms']:.1f} ms (cpu {row['step_cpu_ms']:.1f})"
              f" plan cost {row['plan_cost']:.3g}", flush=True)
    print_table([{k: v for k, v in r.items() if k != "per_reference"} for r in rows],
                ["task", "model", "solver", "observe", "corner_rms_m", "replay_corner_rms_m",
                 "open_loop_plan_corner_rms_m", "tracking_error", "replay_error", "step_ms", "step_cpu_ms",
                 "plan_cost"])
    targets = {} if args.only_track else check_targets(rows)
    for name, ok in targets.items():
        print(f"{'met' if ok else 'NOT met'}: {name}")
    write_json(args.json, {"quick": args.quick, "settings": s, "mismatch": MISMATCH, "references": n_refs,
                           "reference_seed": args.reference_seed,
                           "training": train_info, "rows": rows, "targets": targets,
                           "loadavg": os.getloadavg()[0], "wall_s": time.perf_counter() - t_start})
    return 0


PREDICTION_STEPS = (1, 5, 10)


def limit_rows(plants: dict, refs, base: MPCOptions) -> list[dict]:
    """``--limits``: per GP model and reference, *track* closed loop in the mismatched and
    in the nominal world, the plan in the model's own world and the k-step predictions
    (metres), printed as a table."""
    rows = []
    for model in ("cgpdm", "mocgpdm"):
        for ref in refs:
            row = {"model": model, "reference": ref.index}
            for world, mismatch in (("mismatched", MISMATCH), ("nominal", None)):
                with limited_threads(1):
                    r = run_task(plants[model], ref.states, ref.controls, "track", base, mismatch=mismatch,
                                 seed=ref.index)
                for key in ("corner_rms_m", "replay_corner_rms_m", "open_loop_plan_corner_rms_m"):
                    row[f"{world}_{key}"] = r[key]
                if mismatch is None:  # the model's world, started from the nominal cloth at rest
                    row["plan_in_model_corner_rms_m"] = r["open_loop_plan_model_corner_rms_m"]
            pred = prediction_corner_rms(plants[model], ref.states, ref.controls, PREDICTION_STEPS)
            row.update({f"prediction_{k}_corner_rms_m": v for k, v in pred.items()})
            rows.append(row)
            print(f"{model:8s} reference {ref.index}: closed loop {1000 * row['mismatched_corner_rms_m']:.2f} mm "
                  f"mismatched, {1000 * row['nominal_corner_rms_m']:.2f} mm nominal; plan in the model "
                  f"{1000 * row['plan_in_model_corner_rms_m']:.2f} mm; predictions k = "
                  + " / ".join(f"{1000 * v:.2f}" for v in pred.values()) + " mm", flush=True)
    print_table(rows, ["model", "reference", "mismatched_corner_rms_m", "nominal_corner_rms_m",
                       "nominal_replay_corner_rms_m", "plan_in_model_corner_rms_m"]
                + [f"prediction_{k}_corner_rms_m" for k in PREDICTION_STEPS])
    return rows


def check_targets(rows) -> dict:
    def get(task, model, solver, observe="all"):
        for r in rows:
            if (r["task"], r["model"], r["solver"], r["observe"]) == (task, model, solver, observe):
                return r
        return None

    out = {}
    for label, candidates in (("CGPDM, best solver", [get("track", "cgpdm", s) for s in ("sampling", "graph")]),
                              ("MoCGPDM", [get("track", "mocgpdm", "sampling")])):
        best = min(candidates, key=lambda r: r["corner_rms_m"])
        out[f"track: corner_rms_m <= 0.5x replay ({label})"] = best["corner_rms_m"] <= 0.5 * best["replay_corner_rms_m"]
        out[f"track: corner_rms_m <= 0.5x open-loop plan ({label})"] = (
            best["corner_rms_m"] <= 0.5 * best["open_loop_plan_corner_rms_m"])
        out[f"track: corner_rms_m <= 0.01 m ({label})"] = best["corner_rms_m"] <= 0.01
    lin = get("track", "linear_latent", "sampling")["corner_rms_m"]
    out["track: CGPDM and MoCGPDM beat linear_latent (sampling)"] = (
        get("track", "cgpdm", "sampling")["corner_rms_m"] < lin and get("track", "mocgpdm", "sampling")["corner_rms_m"] < lin)
    out["reach: corner_rms_m <= 0.01 m over the last second (CGPDM, best solver)"] = min(
        get("reach", "cgpdm", s)["corner_rms_m"] for s in ("sampling", "graph")) <= 0.01
    out["step_ms <= 50 median (H=10, CGPDM) for at least one solver"] = min(
        get(t, "cgpdm", s)["step_ms"] for t in ("track", "reach") for s in ("sampling", "graph")) <= 50
    out["step_cpu_ms <= 50 median (H=10, CGPDM) for at least one solver"] = min(
        get(t, "cgpdm", s)["step_cpu_ms"] for t in ("track", "reach") for s in ("sampling", "graph")) <= 50
    ok = True
    for t in ("track", "reach"):
        for s in ("sampling", "graph"):
            ok &= get(t, "cgpdm", s, "lower_edge")["corner_rms_m"] <= 1.5 * get(t, "cgpdm", s)["corner_rms_m"]
    out["partial observation (lower edge, 2 mm) within 1.5x of full (CGPDM, each task and solver)"] = bool(ok)
    return {k: bool(v) for k, v in out.items()}


if __name__ == "__main__":
    raise SystemExit(main())
