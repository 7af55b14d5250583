"""Training-step and prediction-step time vs training-set size, CGPDM vs MoCGPDM (the cloth paper's Fig. 1).

    python benchmarks/cloth_scaling.py [--quick] [--json PATH] [--sizes 1,2,5,10,15,20,30,40]

On the real large swings (8x8_rng_swing_60_deg, trajectories 0..n-1 of 102 steps, so
N = 102 n training points), for each n:

- ``cgpdm_step_ms``: one optimization step of CGPDM (loss + gradient of Eq. 8 over all
  N points, one N x N Cholesky per GP), at its PCA initialization;
- ``moe_step_ms``: one optimization step of MoCGPDM (Eq. 18: loss + gradient over all
  experts, each of at most N_max points), at its initialization;
- ``moe_gibbs_s``: one Gibbs sweep of both MoCGPDM mixtures (every mapping point and
  every trajectory moved once), ``moe_gating_s``: one gating optimization (Eq. 19);
  ``moe_loop_s``: one whole loop of Sec. 3.3 = steps_per_loop steps + sweep + gating;
- ``cgpdm_predict_ms`` / ``moe_predict_ms``: one prediction step (latent dynamics mean
  + mapping mean to all outputs, the path a rollout takes), averaged over the 100
  steps of training trajectory 0;
- ``*_predict_var_ms``: the same step with predictive variances too (``mean_var`` of
  both predictors at one point, the path the GTSAM factors take).

Single-threaded BLAS and torch for both models (the box is a shared 2-core machine).
The prediction-step timings use the models at initialization (the time does not depend
on the trained values). Writes JSON and, with matplotlib, a plot beside it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _harness import median_time, parse_args, print_table, write_json  # noqa: E402

from gpfactors.models.cgpdm import CGPDM  # noqa: E402
from gpfactors.models.mocgpdm import MoCGPDM, MoCGPDMReport  # noqa: E402
from gpfactors.models.threads import limited_threads  # noqa: E402
from gpfactors.sim.dataset import find_cloth_data, load_cloth_dataset  # noqa: E402

SETTING = "8x8_rng_swing_60_deg"
STEPS_PER_LOOP = 100


def _rollout_inputs(model):
    """The dynamics inputs and latent states along training trajectory 0 (what a rollout visits)."""
    T = int(model.lengths[0])
    Z = np.hstack([model.X[0:T - 2], model.X[1:T - 1], model.V[1:T - 1]])
    return Z, model.X[1:T - 1]


def prediction_step_seconds(model, repeats: int = 2) -> float:
    """Median time of one latent step + the mapping of the state to all D outputs, averaged
    over the steps of one training trajectory."""
    Z, X = _rollout_inputs(model)
    dyn, mapping = model.dynamics.mean_one, model.mapping.mean_one

    def loop():
        for _ in range(repeats):
            for z, x in zip(Z, X):
                dyn(z)
                mapping(x)
    return median_time(loop, repeats=3) / (repeats * len(Z))


def prediction_var_seconds(model, repeats: int = 1) -> float:
    """The same with means AND variances of both predictors (``mean_var``, the factor path)."""
    Z, X = _rollout_inputs(model)

    def loop():
        for _ in range(repeats):
            for z, x in zip(Z, X):
                model.dynamics.mean_var(z[None])
                model.mapping.mean_var(x[None])
    return median_time(loop, repeats=3) / (repeats * len(Z))


def cgpdm_step_seconds(model: CGPDM, repeats: int) -> float:
    obj = model.objective

    def once():
        for p in obj.parameters():
            p.grad = None
        obj.loss().backward()
    return median_time(once, repeats=repeats, warmup=1 if repeats > 1 else 0)


def moe_step_seconds(model: MoCGPDM, repeats: int) -> float:
    Yt = torch.as_tensor(model.Yn)
    Vt = torch.as_tensor(model.V)
    params = [p for m in model.map_modules + model.dyn_modules for p in m.parameters()]

    def once():
        for p in params:
            p.grad = None
        model._expert_loss(model.X_param, Yt, Vt).backward()
    return median_time(once, repeats=repeats)


def main() -> int:
    args = parse_args("cloth_scaling", __doc__.splitlines()[0], extra=lambda p: (
        p.add_argument("--sizes", default=None, help="comma-separated numbers of training trajectories"),
        p.add_argument("--max-cgpdm-points", type=int, default=4080,
                       help="skip CGPDM above this many points (time)")))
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
        for n in sizes:
            train = everything[:n]
            N = 102 * n
            row = {"trajectories": n, "N": N}
            rng = np.random.default_rng(0)
            moe = MoCGPDM(seed=0)
            moe.fit(train, loops=0, adam_steps=0, gating_steps=40)  # gates pre-trained (Sec. 3.3)
            moe._prev_t, moe._curr_t, moe._nxt_t = (torch.as_tensor(a) for a in (moe.prev, moe.curr, moe.nxt))
            row["map_experts"], row["dyn_experts"] = moe.n_experts
            row["moe_step_ms"] = 1e3 * moe_step_seconds(moe, repeats=5)
            X = moe.X.copy()
            t0 = time.perf_counter()
            moe._gibbs(X, moe._blocks, 1, rng)
            row["moe_gibbs_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            moe._fit_gates(X, MoCGPDMReport(), 40, rng)
            row["moe_gating_s"] = time.perf_counter() - t0
            row["moe_loop_s"] = STEPS_PER_LOOP * row["moe_step_ms"] / 1e3 + row["moe_gibbs_s"] + row["moe_gating_s"]
            moe._build_predictors()
            row["moe_predict_ms"] = 1e3 * prediction_step_seconds(moe)
            row["moe_predict_var_ms"] = 1e3 * prediction_var_seconds(moe)
            if N <= args.max_cgpdm_points:
                cg = CGPDM(latent_dim=5)
                cg.fit(train, adam_steps=0, lbfgs_steps=0)
                row["cgpdm_step_ms"] = 1e3 * cgpdm_step_seconds(cg, repeats=3 if N <= 2040 else 1)
                row["cgpdm_predict_ms"] = 1e3 * prediction_step_seconds(cg)
                row["cgpdm_predict_var_ms"] = 1e3 * prediction_var_seconds(cg)
                row["predict_var_speedup"] = row["cgpdm_predict_var_ms"] / row["moe_predict_var_ms"]
                row["step_speedup"] = row["cgpdm_step_ms"] / row["moe_step_ms"]
                row["predict_speedup"] = row["cgpdm_predict_ms"] / row["moe_predict_ms"]
            rows.append(row)
            print_table([row])
            sys.stdout.flush()
    print()
    print_table(rows)
    write_json(args.json, {"setting": SETTING, "steps_per_loop": STEPS_PER_LOOP, "rows": rows})
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        Ns = [r["N"] for r in rows]
        for key, label in (("cgpdm_step_ms", "CGPDM"), ("moe_step_ms", "MoCGPDM")):
            pts = [(r["N"], r[key]) for r in rows if key in r]
            ax[0].plot(*zip(*pts), "o-", label=label)
        ax[0].set(xlabel="training points N", ylabel="ms per optimization step", title="training step", yscale="log")
        for key, label in (("cgpdm_predict_ms", "CGPDM"), ("moe_predict_ms", "MoCGPDM")):
            pts = [(r["N"], r[key]) for r in rows if key in r]
            ax[1].plot(*zip(*pts), "o-", label=label)
        ax[1].set(xlabel="training points N", ylabel="ms per prediction step", title="prediction step")
        for a in ax:
            a.legend()
            a.grid(alpha=0.3)
        fig.tight_layout()
        png = Path(args.json).with_suffix(".png")
        fig.savefig(png, dpi=120)
        print(f"wrote {png}")
        del Ns
    except ImportError:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
