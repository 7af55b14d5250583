"""NBP on loopy graphs: the Bayes-tree schedule against gtsam.Marginals, beside loopy NBP.

Linear-Gaussian loopy graphs: n x n grids of 2-D points (n = 3, 6, 10; a prior at a
corner, sigma 0.3; ``BetweenFactorVector`` to the right and lower neighbours, sigma
0.2) and a ``Pose2`` chain of 50 poses with 5 loop closures (small noise), twice:
``clique_mode="laplace"`` (every clique Gaussian at the MAP) and the default
``clique_mode="auto"`` (every clique sampled: importance sampling with a Laplace mixture
proposal, then the Laplace message and belief where the weighted draws fit it, and one
relinearizing pass; ``particle_cliques``, ``laplace_fit_cliques`` and ``min_ess_share``,
the smallest upward effective sample size over the ``4 n`` draws, say how it went).
For every marginal: ``|mean - gtsam mean| / gtsam sd`` (largest over keys and
coordinates) and ``|var / gtsam var - 1|`` (diagonal of the covariance, largest), for
``schedule="bayes_tree"`` and for the loopy ``"forward-backward"`` schedule (10
iterations), with wall times; 500 particles. Targets (issue 15): every mean within 0.1
sd, every variance within 10 %, the 10 x 10 grid in <= 10 s.

The multimodal range-only problem and Plaza2 come from ``benchmarks/_range_only.py``
(``run_range_only(n_particles=...)``, and ``run_plaza()`` at its own defaults, 200
particles; Plaza2 not in ``--quick``).

    python benchmarks/nbp_loopy.py [--quick] [--json PATH] [--particles N]
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy is imported; an explicit setting wins

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import gtsam  # noqa: E402
import numpy as np  # noqa: E402
from gtsam.symbol_shorthand import X  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _harness import parse_args, print_table, write_json  # noqa: E402
from _range_only import run_plaza, run_range_only  # noqa: E402

from gpfactors.inference import NBPOptions, nbp  # noqa: E402

MEAN_TARGET = 0.1  # sd
VAR_TARGET = 0.10  # relative
TIME_TARGET = 10.0  # s, 10 x 10 grid


def point_grid(n: int, seed: int = 0):
    """The n x n grid of 2-D points (see the module docstring): graph, initial, keys."""
    rng = np.random.default_rng(seed)
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()

    def key(i, j):
        return X(i * n + j)

    graph.add(gtsam.PriorFactorVector(key(0, 0), rng.normal(size=2) * 0.3, gtsam.noiseModel.Isotropic.Sigma(2, 0.3)))
    for i in range(n):
        for j in range(n):
            initial.insert(key(i, j), np.array([i, j], float) + rng.normal(size=2) * 0.5)
            for a, b in ((i + 1, j), (i, j + 1)):
                if a < n and b < n:
                    z = np.array([a - i, b - j], float) + rng.normal(size=2) * 0.2
                    graph.add(gtsam.BetweenFactorVector(key(i, j), key(a, b), z,
                                                        gtsam.noiseModel.Isotropic.Sigma(2, 0.2)))
    return graph, initial, [key(i, j) for i in range(n) for j in range(n)]


def pose2_chain(n: int = 50, closures: int = 5, seed: int = 0):
    """A Pose2 odometry chain of n poses around a loop with ``closures`` loop closures
    (odometry sigmas 0.05 m, 0.05 m, 0.01 rad; closures 0.1 m, 0.1 m, 0.02 rad)."""
    rng = np.random.default_rng(seed)
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.01]))
    loop = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.1, 0.02]))
    truth = [gtsam.Pose2(0.0, 0.0, 0.0)]
    step = gtsam.Pose2(1.0, 0.0, 2.0 * np.pi / 25.0)  # two laps of a 25-pose circle
    for _ in range(n - 1):
        truth.append(truth[-1].compose(step))
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose2(X(0), truth[0], gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.1, 0.02]))))

    def noisy(rel, model_sigmas):
        return rel.compose(gtsam.Pose2(*(rng.normal(size=3) * model_sigmas)))

    for i in range(n - 1):
        graph.add(gtsam.BetweenFactorPose2(X(i), X(i + 1), noisy(truth[i].between(truth[i + 1]),
                                                                  np.array([0.05, 0.05, 0.01])), odo))
    for c in range(closures):
        i = 5 + 8 * c
        j = i + 25
        if j >= n:
            j = n - 1 - c
        graph.add(gtsam.BetweenFactorPose2(X(i), X(j), noisy(truth[i].between(truth[j]),
                                                              np.array([0.1, 0.1, 0.02])), loop))
    for i, p in enumerate(truth):
        initial.insert(X(i), p.compose(gtsam.Pose2(*(rng.normal(size=3) * np.array([0.2, 0.2, 0.05])))))
    return graph, initial, [X(i) for i in range(n)]


def exact(graph, initial, keys):
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    params.setMaxIterations(200)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    marginals = gtsam.Marginals(graph, result)
    return result, {k: marginals.marginalCovariance(k) for k in keys}


def errors(beliefs, result, covs, pose: bool):
    """Largest mean error in sd, largest relative variance error, and the range of variance ratios."""
    z, rel, ratios = 0.0, 0.0, []
    for k, cov in covs.items():
        b = beliefs[k]
        sd = np.sqrt(np.diag(cov))
        if pose:
            dm = result.atPose2(k).localCoordinates(b.mean())
        else:
            dm = b.mean() - result.atVector(k)
        ratio = np.diag(b.covariance()) / np.diag(cov)
        z = max(z, float(np.max(np.abs(dm) / sd)))
        rel = max(rel, float(np.max(np.abs(ratio - 1.0))))
        ratios.extend(ratio.tolist())
    return z, rel, float(min(ratios)), float(max(ratios))


def run_case(name, graph, initial, keys, n, schedules, pose=False, options=None):
    result, covs = exact(graph, initial, keys)
    rows = []
    for schedule in schedules:
        opts = (options or NBPOptions()).replace(n_particles=n, schedule=schedule)
        t0, c0 = time.perf_counter(), time.process_time()
        beliefs = nbp(graph, initial, seed=0, options=opts)
        sec, cpu = time.perf_counter() - t0, time.process_time() - c0
        z, rel, lo, hi = errors(beliefs, result, covs, pose)
        cliques = beliefs.diagnostics.cliques
        sampled = [c for c in cliques if c.kind == "particles"]
        rows.append({"problem": name, "keys": len(keys), "schedule": beliefs.diagnostics.schedule,
                     "clique_mode": opts.clique_mode if schedule == "bayes_tree" else "-",
                     "cliques": len(cliques), "largest_clique_dim": max((c.dim for c in cliques), default=0),
                     "particle_cliques": len(sampled), "laplace_fit_cliques": sum(c.laplace_fit for c in sampled),
                     "min_ess_share": min((c.ess_up / (4 * n) for c in sampled), default=None),
                     "seconds": sec, "cpu_seconds": cpu, "max_mean_err_sd": z, "max_rel_var_err": rel,
                     "var_ratio_min": lo, "var_ratio_max": hi,
                     "meets": bool(z <= MEAN_TARGET and rel <= VAR_TARGET)})
    return rows


def main() -> int:
    def extra(p):
        p.add_argument("--particles", type=int, default=500)

    args = parse_args("nbp_loopy", __doc__.splitlines()[0], extra=extra)
    n = args.particles
    sizes = (3, 6) if args.quick else (3, 6, 10)
    rows = []
    for size in sizes:
        graph, initial, keys = point_grid(size)
        rows += run_case(f"grid {size}x{size}", graph, initial, keys, n, ("bayes_tree", "forward-backward"))
    graph, initial, keys = pose2_chain(20 if args.quick else 50, 2 if args.quick else 5)
    rows += run_case(f"Pose2 chain {len(keys)}", graph, initial, keys, n, ("bayes_tree",), pose=True,
                     options=NBPOptions(clique_mode="laplace"))
    rows += run_case(f"Pose2 chain {len(keys)}", graph, initial, keys, n, ("bayes_tree",), pose=True)
    extra_cases = {"range_only": run_range_only(n_particles=n),
                   "plaza2": {"status": "skipped in --quick"} if args.quick else run_plaza()}
    print_table(rows)
    for name, figures in extra_cases.items():
        print(name, figures)
    bt = [r for r in rows if r["schedule"] == "bayes_tree"]
    largest = [r for r in bt if r["problem"].startswith("grid") and r["keys"] == max(s * s for s in sizes)]
    summary = {"particles": n, "mean_target_sd": MEAN_TARGET, "var_target_rel": VAR_TARGET,
               "bayes_tree_meets_accuracy": all(r["meets"] for r in bt),
               "largest_grid_seconds": largest[0]["seconds"] if largest else None,
               "time_target_seconds_10x10": TIME_TARGET,
               "meets_time": bool(largest and largest[0]["seconds"] <= TIME_TARGET) if not args.quick else None,
               "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS")}
    print(summary)
    write_json(args.json, {"rows": rows, "summary": summary, **extra_cases})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
