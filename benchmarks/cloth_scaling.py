"""Training-step and prediction-step time vs training-set size, CGPDM vs MoCGPDM (the cloth paper's Fig. 1).

    python benchmarks/cloth_scaling.py [--quick] [--json PATH] [--sizes 1,2,5,10,15,20,30,40]
        [--predict-only] [--repeats R] [--dyn-segment-length L] [--trained-loops K] [--dense-cgpdm]
        [--batches 256,1024]

On the real large swings (8x8_rng_swing_60_deg, trajectories 0..n-1 of 102 steps, so
N = 102 n training points), for each n:

- ``cgpdm_step_ms``: one optimization step of CGPDM (loss + gradient of Eq. 8 over all
  N points, one N x N Cholesky per GP), at its PCA initialization;
- ``moe_step_ms``: one optimization step of MoCGPDM (Eq. 18: loss + gradient over all
  experts, each of at most N_max points), at its initialization;
- ``moe_gibbs_s``: one Gibbs sweep of both MoCGPDM mixtures (every mapping point and
  every trajectory moved once), ``moe_gating_s``: one gating optimization (Eq. 19);
  ``moe_loop_s``: one whole loop of Sec. 3.3 = steps_per_loop steps + sweep + gating;
- ``cgpdm_predict_ms`` / ``moe_predict_ms``: one mean-only prediction step (latent
  dynamics mean + mapping mean to all outputs, ``mean_one``, the path a rollout takes),
  averaged over the 100 steps of training trajectory 0;
- ``*_predict_var_ms``: the same step with predictive variances too (``mean_var`` of
  both predictors at one point: the predictive distribution Eq. 20 combines, the path
  the GTSAM factors take) — the headline comparison;
- ``*_batch{B}_step_ms``: one step of B rollouts at once (``rollout_batch``: one
  batched dynamics mean per step, latent states only, no mapping), per step of all B,
  CPU time, median over the repeats; B from ``--batches`` (default 256 and 1024; "0"
  skips them). The B rollouts start from training trajectory 0's first two latent points
  and follow its controls plus Gaussian noise (standard deviation 0.1 of each control's
  spread), as a sampling controller's candidate rollouts do;
  ``batch{B}_speedup`` = CGPDM / MoCGPDM;
- ``*_trajectory_step_ms``: the evaluation protocol's prediction
  (``predict_trajectory``: latent rollout from the first two observations, then the
  mapping of every state to all outputs) per predicted step, on held-out trajectories
  41-43, CPU time, median over the repeats; ``trajectory_speedup`` = CGPDM / MoCGPDM;
- ``*_cpu_ms``: the same in this process's CPU time; ``*_speedup``: CGPDM / MoCGPDM.
  Both models are timed interleaved (model after model in each of 5 repeats, medians),
  so the ratios come from the same moments of a shared machine's load (``load_avg_1min``).

CGPDM predicts from precomputed ``alpha = K^{-1} Y`` (mean, O(N D)) and ``L^{-1}``
(variance ``||L^{-1} k_*||^2``, O(N^2), one BLAS ``dtrmv`` on the triangle for a single
query); no factorization happens in a step. ``--dense-cgpdm`` also times CGPDM's
predict+var with the dense ``L^{-1} k_*`` product instead (``cgpdm_dense_*``).
MoCGPDM uses the stacked expert path of
:mod:`gpfactors.models.cloth.expert_stack` (gates O(N q), then only the selected experts:
O(sum over them of N_j (D + N_j))); ``*_active`` columns give the mean number of
selected experts along the timed inputs. ``--predict-only`` skips the training-side
columns.

The prediction timings depend on the gates' locality, which training changes: by
default MoCGPDM is timed at initialization (gates pre-trained, 40 steps, no loop);
``--trained-loops K`` times it after ``fit(train, loops=K, adam_steps=30)`` instead
(``moe_fit_s`` = its training time). ``--dyn-segment-length L`` builds MoCGPDM with
``dyn_segment_length=L`` (dynamics experts of trajectory segments; ``none``: whole
trajectories, the paper's experts; default: the model's default). CGPDM is always at
its initialization: its step cost does not depend on the trained values.

Single-threaded BLAS and torch for both models (``limited_threads(1)``, chosen here:
many small matrix operations, which extra threads only slow down on a loaded machine).
Writes JSON and, with matplotlib, a plot beside it.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _harness import median_time, parse_args, print_table, write_json  # noqa: E402
from cgpdm import loss_grad_seconds  # noqa: E402  (benchmarks/cgpdm.py)

import gpfactors.models.gp.regression as gp_module  # noqa: E402
from gpfactors.models.cloth.cgpdm import CGPDM  # noqa: E402
from gpfactors.models.cloth.mixture_objective import MixtureObjective  # noqa: E402
from gpfactors.models.cloth.mixture_training import MixtureTraining  # noqa: E402
from gpfactors.models.cloth.mocgpdm import MoCGPDM  # noqa: E402
from gpfactors.models.gp.threads import limited_threads  # noqa: E402
from gpfactors.sim.dataset import find_cloth_data, load_cloth_dataset  # noqa: E402

SETTING = "8x8_rng_swing_60_deg"
STEPS_PER_LOOP = 100


def _rollout_inputs(model):
    """The dynamics inputs and latent states along training trajectory 0 (what a rollout visits)."""
    T = int(model.lengths[0])
    Z = np.hstack([model.X[0:T - 2], model.X[1:T - 1], model.V[1:T - 1]])
    return Z, model.X[1:T - 1]


@contextlib.contextmanager
def _dense_one_point_variance():
    """Within: ExactGPPredictor computes a single query's ``L^{-1} k_*`` with the dense
    product instead of BLAS ``dtrmv``."""
    triangular = gp_module._trmm_lower

    def dense(L_f, BT, trans):
        if BT.shape[1] == 1:
            return (L_f.T if trans else L_f) @ BT
        return triangular(L_f, BT, trans)
    gp_module._trmm_lower = dense
    try:
        yield
    finally:
        gp_module._trmm_lower = triangular


def _step_loops(model, dense: bool = False):
    """Two loops over the steps of training trajectory 0: the mean-only rollout step
    (``mean_one`` of both predictors) and the step with variances (``mean_var`` of both;
    with ``dense``, CGPDM's dense one-point variance product)."""
    Z, X = _rollout_inputs(model)
    dyn, mapping = model.dynamics, model.mapping

    def mean_loop():
        for z, x in zip(Z, X):
            dyn.mean_one(z)
            mapping.mean_one(x)

    def var_loop():
        with _dense_one_point_variance() if dense else contextlib.nullcontext():
            for z, x in zip(Z, X):
                dyn.mean_var(z[None])
                mapping.mean_var(x[None])
    return len(Z), mean_loop, var_loop


def active_experts(model) -> dict:
    """Mean number of selected experts (gate >= min_gate) of the mapping and the dynamics
    along the timed inputs, ``{"map_active", "dyn_active"}``, and the mean number of
    float64 entries of the selected experts' precomputed arrays one predict+var step
    reads, ``"moe_floats"`` = sum over them of ``(N_j + 1) (D + N_j)`` (``[alpha_j | L_j^-T]``)."""
    Z, X = _rollout_inputs(model)
    out, floats = {}, 0.0
    for key, pred, inputs in (("map_active", model.mapping, X), ("dyn_active", model.dynamics, Z)):
        sel = pred.gates(inputs) > 0
        out[key] = float(sel.sum(1).mean())
        n = np.bincount(pred.gate_labels, minlength=pred.n_experts)
        floats += float((sel * ((n + 1) * (pred.output_dim + n))).sum(1).mean())
    out["moe_floats"] = floats
    return out


def cgpdm_floats(model) -> float:
    """float64 entries CGPDM's predict+var step reads: ``N D`` of ``alpha`` and the
    ``N (N + 1) / 2`` of the triangle of ``L^-1``, for both GPs."""
    return float(sum(g.X.shape[0] * g.output_dim + g.X.shape[0] * (g.X.shape[0] + 1) / 2
                     for g in (model.dynamics, model.mapping)))


def prediction_times(models: dict, repeats: int = 5, dense: tuple = ()) -> dict:
    """Per-step milliseconds of the mean-only step and the predict+var step of every model
    in ``models`` (name -> model), measured INTERLEAVED (model after model within each
    repeat, so load changes hit all alike): ``{name: {"predict_ms", "predict_var_ms",
    "predict_cpu_ms", "predict_var_cpu_ms"}}`` — medians over ``repeats`` of wall time
    and of this process's CPU time (the latter is less sensitive to other jobs on the machine).
    Names in ``dense`` (CGPDM models) are timed with the dense one-point variance product
    (:func:`_dense_one_point_variance`), predict+var only."""
    loops = {name: _step_loops(m, dense=name in dense) for name, m in models.items()}
    samples = {name: {k: [] for k in ("predict_ms", "predict_var_ms", "predict_cpu_ms", "predict_var_cpu_ms")}
               for name in models}
    for name, (_, mean_loop, var_loop) in loops.items():  # warm-up
        mean_loop()
        var_loop()
    for _ in range(repeats):
        for name, (steps, mean_loop, var_loop) in loops.items():
            for key, fn in (("predict", mean_loop), ("predict_var", var_loop)):
                if key == "predict" and name in dense:
                    continue
                w0, c0 = time.perf_counter(), time.process_time()
                fn()
                w1, c1 = time.perf_counter(), time.process_time()
                samples[name][f"{key}_ms"].append(1e3 * (w1 - w0) / steps)
                samples[name][f"{key}_cpu_ms"].append(1e3 * (c1 - c0) / steps)
    return {name: {k: float(np.median(v)) for k, v in d.items() if v} for name, d in samples.items()}


def batched_rollout_inputs(model, B: int, seed: int = 0):
    """``x0, x1: (B, d)``, ``U: (B, T, c)``: B copies of training trajectory 0's first two
    latent points and controls, the controls perturbed by Gaussian noise (0.1 of each
    control column's standard deviation over the training set)."""
    T = int(model.lengths[0])
    U0 = model.train_U[:T]
    spread = model.train_U.std(0)
    noise = np.random.default_rng(seed).standard_normal((B, T, U0.shape[1])) * (0.1 * spread)
    return np.repeat(model.X[0:1], B, 0), np.repeat(model.X[1:2], B, 0), U0[None] + noise


def batched_step_times(models: dict, batches, repeats: int = 5) -> dict:
    """Per-step CPU milliseconds of ``rollout_batch`` for B rollouts at once, every B in
    ``batches``, models interleaved within each repeat: ``{name: {f"batch{B}_step_ms"}}``
    (median over ``repeats``; one rollout of T steps is ``T - 2`` steps)."""
    inputs = {(name, B): batched_rollout_inputs(m, B) for name, m in models.items() for B in batches}
    samples = {name: {B: [] for B in batches} for name in models}
    for name, m in models.items():  # warm-up
        for B in batches:
            m.rollout_batch(*inputs[name, B])
    for _ in range(repeats):
        for B in batches:
            for name, m in models.items():
                x0, x1, U = inputs[name, B]
                c0 = time.process_time()
                m.rollout_batch(x0, x1, U)
                samples[name][B].append(1e3 * (time.process_time() - c0) / (U.shape[1] - 2))
    return {name: {f"batch{B}_step_ms": float(np.median(v)) for B, v in d.items()} for name, d in samples.items()}


def trajectory_step_times(models: dict, test, repeats: int = 5) -> dict:
    """CPU milliseconds per predicted step of ``predict_trajectory`` on ``test`` (held-out
    trajectories), models interleaved: ``{name: {"trajectory_step_ms"}}``."""
    steps = sum(tr.states.shape[0] - 2 for tr in test)
    samples = {name: [] for name in models}

    def run(m):
        for tr in test:
            m.predict_trajectory(tr.states[:2], tr.controls)
    for m in models.values():  # warm-up
        run(m)
    for _ in range(repeats):
        for name, m in models.items():
            c0 = time.process_time()
            run(m)
            samples[name].append(1e3 * (time.process_time() - c0) / steps)
    return {name: {"trajectory_step_ms": float(np.median(v))} for name, v in samples.items()}


def moe_step_seconds(objective: MixtureObjective, repeats: int) -> float:
    """Median seconds of one loss + gradient of Eq. 18 over every expert's parameters."""
    params = objective.parameters()

    def once():
        for p in params:
            p.grad = None
        objective.loss().backward()
    return median_time(once, repeats=repeats)


def plot(rows: list, png: Path) -> None:
    """Training-step panel (when measured) and prediction-step panel, log scale, to ``png``."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    training = any("moe_step_ms" in r for r in rows)
    fig, axes = plt.subplots(1, 2 if training else 1, figsize=(10 if training else 5.5, 4), squeeze=False)
    ax = list(axes[0])
    if training:
        for key, label in (("cgpdm_step_ms", "CGPDM"), ("moe_step_ms", "MoCGPDM")):
            pts = [(r["N"], r[key]) for r in rows if key in r]
            if pts:
                ax[0].plot(*zip(*pts), "o-", label=label)
        ax[0].set(xlabel="training points N", ylabel="ms per optimization step", title="training step", yscale="log")
    a = ax[-1]
    for key, label in (("cgpdm_predict_var_ms", "CGPDM, mean + variance"), ("moe_predict_var_ms", "MoCGPDM, mean + variance"),
                       ("cgpdm_predict_ms", "CGPDM, mean only"), ("moe_predict_ms", "MoCGPDM, mean only")):
        pts = [(r["N"], r[key]) for r in rows if key in r]
        if pts:
            a.plot(*zip(*pts), "o-" if "variance" in label else "s--", label=label)
    a.set(xlabel="training points N", ylabel="ms per prediction step (wall)", title="prediction step", yscale="log")
    for x in ax:
        x.legend()
        x.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)
    print(f"wrote {png}")


def main() -> int:
    args = parse_args("cloth_scaling", __doc__.splitlines()[0], extra=lambda p: (
        p.add_argument("--sizes", default=None, help="comma-separated numbers of training trajectories"),
        p.add_argument("--max-cgpdm-points", type=int, default=4080,
                       help="skip CGPDM above this many points (time)"),
        p.add_argument("--max-dyn-points", type=int, default=None,
                       help="MoCGPDM's dynamics N_max (default: the model's default)"),
        p.add_argument("--dyn-segment-length", default=None,
                       help="MoCGPDM's dyn_segment_length: an int L (dynamics experts of trajectory segments) "
                            "or 'none' (whole trajectories); default: the model's default"),
        p.add_argument("--trained-loops", type=int, default=0,
                       help="time MoCGPDM after fit(loops=K, adam_steps=30) instead of at initialization"),
        p.add_argument("--repeats", type=int, default=5, help="interleaved repeats of the prediction timing"),
        p.add_argument("--batches", default="256,1024",
                       help="comma-separated numbers B of rollouts for the batched step timing (0: none)"),
        p.add_argument("--dense-cgpdm", action="store_true",
                       help="also time CGPDM's predict+var with the dense one-point variance product"),
        p.add_argument("--replot", action="store_true", help="only redraw the plot from the JSON at --json"),
        p.add_argument("--predict-only", action="store_true",
                       help="time only the prediction steps (skip the training-step, Gibbs and gating columns)")))
    if args.replot:
        import json

        plot(json.loads(Path(args.json).read_text())["rows"], Path(args.json).with_suffix(".png"))
        return 0
    moe_kw = {} if args.max_dyn_points is None else {"max_dyn_points": args.max_dyn_points}
    if args.dyn_segment_length is not None:
        if args.dyn_segment_length.lower() == "none":
            moe_kw["dyn_segment_length"] = None
        else:
            try:
                moe_kw["dyn_segment_length"] = int(args.dyn_segment_length)
            except ValueError:
                print(f"benchmarks/cloth_scaling.py: --dyn-segment-length: expected an integer or 'none', "
                      f"got {args.dyn_segment_length!r}", file=sys.stderr)
                return 2
    if args.trained_loops < 0 or args.repeats < 1:
        print("benchmarks/cloth_scaling.py: --trained-loops must be >= 0 and --repeats >= 1", file=sys.stderr)
        return 2
    try:
        batches = [int(b) for b in args.batches.split(",") if int(b) > 0]
    except ValueError:
        print(f"benchmarks/cloth_scaling.py: --batches: expected comma-separated integers, got {args.batches!r}",
              file=sys.stderr)
        return 2
    root = find_cloth_data()
    if root is None:
        print("benchmarks/cloth_scaling.py: real cloth data not found; skipped")
        return 0
    sizes = [1, 2, 5] if args.quick else [1, 2, 5, 10, 15, 20, 30, 40]
    if args.sizes:
        sizes = [int(s) for s in args.sizes.split(",")]
    rows = []
    with limited_threads(1):
        everything = load_cloth_dataset(root / SETTING, list(range(max(sizes))))
        held_out = load_cloth_dataset(root / SETTING, [41, 42, 43])
        for n in sizes:
            train = everything[:n]
            N = 102 * n
            row = {"trajectories": n, "N": N}
            rng = np.random.default_rng(0)
            moe = MoCGPDM(seed=0, **moe_kw)
            t0 = time.perf_counter()
            if args.trained_loops:
                moe.fit(train, loops=args.trained_loops, adam_steps=30)
                row["moe_fit_s"] = time.perf_counter() - t0
            else:
                # initialization with the gates pre-trained (Sec. 3.3), no loop
                training = MixtureTraining(moe, moe.prepare(train), gating_steps=40)
                moe.install(training.data, training.objective, training.gate_map, training.gate_dyn, training.report)
            row["map_experts"], row["dyn_experts"] = moe.n_experts
            if not args.predict_only and not args.trained_loops:
                row["moe_step_ms"] = 1e3 * moe_step_seconds(training.objective, repeats=5)
                t0 = time.perf_counter()
                training.gibbs(1, rng)
                row["moe_gibbs_s"] = time.perf_counter() - t0
                t0 = time.perf_counter()
                training.fit_gates(40, rng)
                row["moe_gating_s"] = time.perf_counter() - t0
                row["moe_loop_s"] = STEPS_PER_LOOP * row["moe_step_ms"] / 1e3 + row["moe_gibbs_s"] + row["moe_gating_s"]
                moe.install(training.data, training.objective, training.gate_map, training.gate_dyn, training.report)
            row.update(active_experts(moe))
            models = {"moe": moe}
            if N <= args.max_cgpdm_points:
                cg = CGPDM(latent_dim=5)
                cg.fit(train, adam_steps=0, lbfgs_steps=0)
                if not args.predict_only:
                    row["cgpdm_step_ms"] = 1e3 * loss_grad_seconds(cg, repeats=3 if N <= 2040 else 1, warmup=1 if N <= 2040 else 0)
                    row["step_speedup"] = row["cgpdm_step_ms"] / row["moe_step_ms"]
                models["cgpdm"] = cg
                row["cgpdm_floats"] = cgpdm_floats(cg)
                row["floats_ratio"] = row["cgpdm_floats"] / row["moe_floats"]
                if args.dense_cgpdm:
                    models["cgpdm_dense"] = cg
            times = prediction_times(models, repeats=args.repeats, dense=("cgpdm_dense",))
            for name, t in times.items():
                for k, v in t.items():
                    row[f"{name}_{k}"] = v
            if "cgpdm" in times:
                for k in ("predict_ms", "predict_var_ms", "predict_cpu_ms", "predict_var_cpu_ms"):
                    row[f"{k[:-3]}_speedup"] = times["cgpdm"][k] / times["moe"][k]
            traj = trajectory_step_times({k: m for k, m in models.items() if k != "cgpdm_dense"}, held_out,
                                         repeats=args.repeats)
            for name, t in traj.items():
                row[f"{name}_trajectory_step_ms"] = t["trajectory_step_ms"]
            if "cgpdm" in traj:
                row["trajectory_speedup"] = traj["cgpdm"]["trajectory_step_ms"] / traj["moe"]["trajectory_step_ms"]
            if batches:
                batched = batched_step_times({k: m for k, m in models.items() if k != "cgpdm_dense"}, batches,
                                             repeats=args.repeats)
                for name, t in batched.items():
                    for k, v in t.items():
                        row[f"{name}_{k}"] = v
                if "cgpdm" in batched:
                    for B in batches:
                        row[f"batch{B}_speedup"] = batched["cgpdm"][f"batch{B}_step_ms"] / \
                            batched["moe"][f"batch{B}_step_ms"]
            if "cgpdm_dense" in times:
                for k in ("predict_var_ms", "predict_var_cpu_ms"):
                    row[f"dense_{k[:-3]}_speedup"] = times["cgpdm_dense"][k] / times["moe"][k]
            row["load_avg_1min"] = os.getloadavg()[0]
            rows.append(row)
            print_table([row])
            sys.stdout.flush()
    print()
    print_table(rows)
    write_json(args.json, {"setting": SETTING, "steps_per_loop": STEPS_PER_LOOP, "rows": rows,
                           "max_dyn_points": MoCGPDM(**moe_kw).max_dyn_points,
                           "dyn_segment_length": MoCGPDM(**moe_kw).dyn_segment_length,
                           "trained_loops": args.trained_loops,
                           "repeats": args.repeats, "batches": batches})
    plot(rows, Path(args.json).with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
