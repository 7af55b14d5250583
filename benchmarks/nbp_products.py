"""Products of three 4-D Gaussian mixtures: time and accuracy of every product sampler.

Each input is a kernel density estimate (shared Silverman bandwidth, as NBP's
messages are) of M draws from a two-component 4-D Gaussian mixture; the three inputs
overlap but disagree, like the messages meeting at a variable. Every method draws M
samples from the product, once per seed (methods interleaved within each seed, so load
changes hit all of them alike); times and errors are medians over the seeds.

Error (main measure): the squared maximum mean discrepancy between the M draws and
the product, Gaussian kernel ``exp(-|a - b|^2 / (2 w^2))`` with the fixed width
``w = KERNEL_WIDTH``, estimated without bias as

    V(X) - 2 mean k(X, Y) + mean k(Y1, Y2),

X the M draws (all pairs, so the Monte-Carlo error of M draws counts), Y = Y1 u Y2 a
reference of 10 M exact draws (the O(M^3) matrix-product sampler) in two independent
halves, whose cross term estimates ``E k(y, y')`` without bias. Its expectation is the
squared RKHS distance between the draws' kernel mean and the product's. The ``exact``
row is the noise floor (exact draws against a fresh exact reference); ``iid_floor`` is
``(1 - E k(y, y')) / M``, the floor of M independent draws (the exact sampler's
stratified first label beats it). Second measure: errors of the first two moments
against the product's exact moments (pairwise label marginals by matrix products):
the Mahalanobis squared mean error (``d / M`` for independent draws) and the squared
Frobenius norm of ``C^-1/2 C_hat C^-1/2 - I``.

Target (issue 5): at the largest M the default method is within 1.5x of the most
accurate other method's error at >= 5x less time.

    python benchmarks/nbp_products.py [--quick] [--json PATH] [--repeats R]
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _harness import parse_args, print_table, write_json  # noqa: E402

from gpfactors.inference import GaussianMixture, product  # noqa: E402
from gpfactors.inference.products import DEFAULT_PRODUCT_METHOD, EXACT_LIMIT  # noqa: E402

METHODS = ["exact", "gibbs-sequential", "gibbs-parallel", "importance", "multiscale", DEFAULT_PRODUCT_METHOD]
D = 4
KERNEL_WIDTH = 2.0  # about the median distance between draws of these products


def make_inputs(m: int, seed: int) -> list[GaussianMixture]:
    rng = np.random.default_rng(seed)
    out = []
    for j in range(3):
        shift = np.array([0.4, -0.3, 0.2, 0.0]) * (j - 1)
        centres = np.stack([np.full(D, -1.0), np.full(D, 1.0)]) + shift
        x = centres[rng.integers(0, 2, size=m)] + rng.normal(size=(m, D)) * 0.8
        out.append(GaussianMixture.kde(x))
    return out


def mean_kernel(a: np.ndarray, b: np.ndarray, width: float = KERNEL_WIDTH) -> float:
    """Mean of ``exp(-|a_i - b_j|^2 / (2 width^2))`` over all pairs of ``a: (Na, d)``, ``b: (Nb, d)``."""
    tot = 0.0
    bb = (b**2).sum(1)
    for i in range(0, len(a), 1000):
        blk = a[i:i + 1000]
        sq = np.maximum((blk**2).sum(1)[:, None] + bb[None, :] - 2.0 * blk @ b.T, 0.0)
        tot += np.exp(-sq / (2.0 * width**2)).sum()
    return tot / (len(a) * len(b))


class Reference:
    """10 M exact draws in two independent halves; ``error(x)`` is the unbiased MMD^2 above."""

    def __init__(self, inputs, m: int):
        y1 = product(inputs, 5 * m, np.random.default_rng(12345), method="exact").samples
        y2 = product(inputs, 5 * m, np.random.default_rng(54321), method="exact").samples
        self.y = np.concatenate([y1, y2])
        self.kyy = mean_kernel(y1, y2)
        self.iid_floor = (1.0 - self.kyy) / m

    def error(self, x: np.ndarray) -> float:
        return mean_kernel(x, x) - 2.0 * mean_kernel(x, self.y) + self.kyy


def exact_moments(inputs: list[GaussianMixture]) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(d,)`` and covariance ``(d, d)`` of the normalized product of three shared-kernel mixtures.

    Label weights ``log w_abc = u0_a + u1_b + u2_c + G01_ab + G02_ac + G12_bc`` with
    ``G_ij = eta_i S eta_j'``; pairwise label marginals are matrix products.
    """
    precs = [np.linalg.inv(m.shared_covariance) for m in inputs]
    etas = [m.means @ p for m, p in zip(inputs, precs)]
    s = np.linalg.inv(sum(precs))
    u = [m.log_weights - 0.5 * np.einsum("ni,ni->n", m.means, e) + 0.5 * np.einsum("ni,ij,nj->n", e, s, e)
         for m, e in zip(inputs, etas)]

    def expo(a):
        return np.exp(a - a.max())

    e01 = expo(etas[0] @ s @ etas[1].T + u[0][:, None] + u[1][None, :])
    e02 = expo(etas[0] @ s @ etas[2].T + u[2][None, :])
    e12 = expo(etas[1] @ s @ etas[2].T)
    pair = {(0, 1): e01 * (e02 @ e12.T), (0, 2): e02 * (e01 @ e12), (1, 2): e12 * (e01.T @ e02)}
    pair = {k: v / v.sum() for k, v in pair.items()}
    marg = [pair[(0, 1)].sum(1), pair[(0, 1)].sum(0), pair[(0, 2)].sum(0)]
    e_eta = sum(p @ e for p, e in zip(marg, etas))
    second = sum((e * p[:, None]).T @ e for p, e in zip(marg, etas))
    for (i, j), p in pair.items():
        cross = etas[i].T @ p @ etas[j]
        second = second + cross + cross.T
    mean = s @ e_eta
    cov = s + s @ (second - np.outer(e_eta, e_eta)) @ s
    return mean, 0.5 * (cov + cov.T)


def moment_errors(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> tuple[float, float]:
    """Mahalanobis squared mean error and ``|C^-1/2 C_hat C^-1/2 - I|_F^2`` of draws ``x: (n, d)``."""
    chol = np.linalg.cholesky(cov)
    z = np.linalg.solve(chol, (x - mean).T).T
    zm = z.mean(0)
    zc = np.cov(z.T, bias=False)
    return float(zm @ zm), float(((zc - np.eye(len(mean))) ** 2).sum())


def main() -> int:
    args = parse_args("nbp_products", __doc__.splitlines()[0],
                      extra=lambda p: p.add_argument("--repeats", type=int, default=15,
                                                     help="seeds per method and size (default %(default)s)"))
    sizes = [50, 100] if args.quick else [100, 300, 1000]
    repeats = 2 if args.quick else args.repeats
    load_start = os.getloadavg()
    rows, refs = [], {}
    for m in sizes:
        inputs = make_inputs(m, seed=m)
        ref = Reference(inputs, m)
        mean, cov = exact_moments(inputs)
        refs[m] = {"iid_floor": ref.iid_floor, "E_k_yy": ref.kyy}
        res: dict[str, dict] = {meth: {"t": [], "err": [], "mean2": [], "cov2": []} for meth in METHODS}
        for r in range(repeats):
            for meth in METHODS:
                rng = np.random.default_rng(1000 * r + 7)
                t0 = time.perf_counter()
                out = product(inputs, m, rng, method=meth)
                res[meth]["t"].append(time.perf_counter() - t0)
                res[meth]["resolved"] = out.method
                res[meth]["err"].append(ref.error(out.samples))
                e_mean, e_cov = moment_errors(out.samples, mean, cov)
                res[meth]["mean2"].append(e_mean)
                res[meth]["cov2"].append(e_cov)
        for meth in METHODS:
            v = res[meth]
            err = np.array(v["err"])
            rows.append({"M": m, "method": meth if meth != DEFAULT_PRODUCT_METHOD else f"{meth} (default)",
                         "resolves_to": v["resolved"], "seconds": float(np.median(v["t"])),
                         "mmd2": float(np.median(err)), "mmd2_mean": float(err.mean()),
                         "mmd2_se": float(err.std(ddof=1) / np.sqrt(len(err))) if len(err) > 1 else float("nan"),
                         "mmd2_over_iid_floor": float(np.median(err) / ref.iid_floor),
                         "mean_err2": float(np.median(v["mean2"])), "cov_err2": float(np.median(v["cov2"])),
                         "seconds_all": v["t"], "mmd2_all": v["err"]})
        print(f"M = {m}: kernel width {KERNEL_WIDTH}, iid floor {ref.iid_floor:.3g}, "
              f"{repeats} seeds, medians (mean_err2 of iid draws: {D / m:.3g})")
        print_table([r for r in rows if r["M"] == m],
                    ["method", "resolves_to", "seconds", "mmd2", "mmd2_mean", "mmd2_se", "mmd2_over_iid_floor",
                     "mean_err2", "cov_err2"])
        print()
    # target at the largest M: the default against the most accurate *other* method
    big = [r for r in rows if r["M"] == sizes[-1]]
    default = next(r for r in big if r["method"].endswith("(default)"))
    others = [r for r in big if not r["method"].endswith("(default)") and r["method"] != default["resolves_to"]]
    best_other = min(others, key=lambda r: r["mmd2"])
    best_all = min((r for r in big if not r["method"].endswith("(default)")), key=lambda r: r["mmd2"])
    ratio = default["mmd2"] / best_other["mmd2"]
    speedup = best_other["seconds"] / default["seconds"]
    summary = {"largest_M": sizes[-1], "default_resolves_to": default["resolves_to"],
               "most_accurate_other": best_other["method"], "most_accurate_overall": best_all["method"],
               "best_other_mmd2": best_other["mmd2"], "default_mmd2": default["mmd2"],
               "error_ratio": ratio, "speedup_vs_most_accurate_other": speedup,
               "target_met": bool(ratio <= 1.5 and speedup >= 5.0)}
    print(summary)
    write_json(args.json, {"dimension": D, "inputs": 3, "repeats": repeats, "kernel_width": KERNEL_WIDTH,
                           "exact_limit": EXACT_LIMIT, "load_average_start": load_start,
                           "load_average_end": os.getloadavg(), "references": refs, "rows": rows,
                           "summary": summary})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
