"""Products of three 4-D Gaussian mixtures: time and accuracy of every product sampler.

Each input is a kernel density estimate (shared Silverman bandwidth, as NBP's
messages are) of M draws from a two-component 4-D Gaussian mixture; the three inputs
overlap but disagree, like the messages meeting at a variable. Every method draws M
samples from the product. Accuracy is the squared maximum mean discrepancy (Gaussian
kernel, median-heuristic width) to a reference of 10 M *exact* draws (the O(M^3)
matrix-product sampler; the three inputs share one kernel each, so the exact label
weights factor into pairwise terms), averaged over repeats with different seeds; the
exact method's own MMD is the Monte-Carlo floor of M draws.

    python benchmarks/nbp_products.py [--quick] [--json PATH] [--repeats R]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _harness import parse_args, print_table, write_json  # noqa: E402

from gpfactors.inference import GaussianMixture, product  # noqa: E402
from gpfactors.inference.products import DEFAULT_PRODUCT_METHOD  # noqa: E402

METHODS = ["exact", "gibbs-sequential", "gibbs-parallel", "importance", "multiscale", DEFAULT_PRODUCT_METHOD]
D = 4


def make_inputs(m: int, seed: int) -> list[GaussianMixture]:
    rng = np.random.default_rng(seed)
    out = []
    for j in range(3):
        shift = np.array([0.4, -0.3, 0.2, 0.0]) * (j - 1)
        centres = np.stack([np.full(D, -1.0), np.full(D, 1.0)]) + shift
        x = centres[rng.integers(0, 2, size=m)] + rng.normal(size=(m, D)) * 0.8
        out.append(GaussianMixture.kde(x))
    return out


def mmd2(x: np.ndarray, y: np.ndarray, width: float, yy: float | None = None) -> float:
    """Biased squared MMD with kernel ``exp(-|a - b|^2 / (2 width^2))``; ``yy`` reuses E k(y, y')."""

    def mean_k(a, b):
        tot = 0.0
        for i in range(0, len(a), 2000):
            sq = ((a[i:i + 2000, None, :] - b[None, :, :]) ** 2).sum(-1)
            tot += np.exp(-sq / (2 * width**2)).sum()
        return tot / (len(a) * len(b))

    if yy is None:
        yy = mean_k(y, y)
    return mean_k(x, x) - 2.0 * mean_k(x, y) + yy


def main() -> int:
    args = parse_args("nbp_products", __doc__.splitlines()[0],
                      extra=lambda p: p.add_argument("--repeats", type=int, default=3))
    sizes = [50, 100] if args.quick else [100, 300, 1000]
    repeats = 1 if args.quick else args.repeats
    rows = []
    for m in sizes:
        inputs = make_inputs(m, seed=m)
        ref = product(inputs, 10 * m, np.random.default_rng(12345), method="exact").samples
        sub = ref[np.random.default_rng(0).choice(len(ref), size=min(len(ref), 2000), replace=False)]
        width = float(np.median(np.sqrt(((sub[:, None] - sub[None]) ** 2).sum(-1))))
        # E k(ref, ref') once per size (shared by all methods)
        tot = 0.0
        for i in range(0, len(ref), 1000):
            sq = ((ref[i:i + 1000, None, :] - ref[None, :, :]) ** 2).sum(-1)
            tot += np.exp(-sq / (2 * width**2)).sum()
        yy = tot / len(ref) ** 2
        for method in METHODS:
            times, errs, resolved = [], [], None
            for r in range(repeats):
                rng = np.random.default_rng(1000 * r + 7)
                t0 = time.perf_counter()
                res = product(inputs, m, rng, method=method)
                times.append(time.perf_counter() - t0)
                resolved = res.method
                errs.append(mmd2(res.samples, ref, width, yy))
            rows.append({"M": m, "method": method if method != DEFAULT_PRODUCT_METHOD else f"{method} (default)",
                         "resolves_to": resolved, "seconds": float(np.median(times)),
                         "mmd2": float(np.mean(errs)), "mmd2_sd": float(np.std(errs))})
        print_table([r for r in rows if r["M"] == m], ["M", "method", "resolves_to", "seconds", "mmd2", "mmd2_sd"])
        print()
    # target at the largest M: default within 1.5x of the best error, >= 5x faster than the best
    big = [r for r in rows if r["M"] == sizes[-1]]
    best = min(big, key=lambda r: r["mmd2"])
    default = next(r for r in big if r["method"].endswith("(default)"))
    summary = {"largest_M": sizes[-1], "most_accurate": best["method"], "best_mmd2": best["mmd2"],
               "default_mmd2": default["mmd2"], "error_ratio": default["mmd2"] / best["mmd2"],
               "speedup_vs_most_accurate": best["seconds"] / default["seconds"]}
    print(summary)
    write_json(args.json, {"dimension": D, "inputs": 3, "repeats": repeats, "rows": rows, "summary": summary})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
