"""Batched log_potential throughput of GPDynamicsFactor (particle-evaluations per second).

A 300-point exact GP over z = [x_{t-1}, x_t, u_t] (5-D latent state, 6-D control,
q = 16, D = 5; RBF-ARD + linear kernel), mean and variance; 1000 particles per call.
Also reports the GP predictor's own ``mean_var`` time and the ``residual`` with
Jacobians, to show where the time goes.

    python benchmarks/factor_throughput.py [--quick] [--json PATH] [--particles S] [--threads N]

Timed with ``--threads`` BLAS and torch threads (default 1, ``limited_threads``: on a
machine whose cores other jobs share, a multi-threaded call waits for its slowest
thread); ``log_potential`` is also timed with the process's default thread counts
(``particle_evaluations_per_s_default_threads``). With one thread the CPU time of a call
is its work whatever else runs on the machine: ``particle_evaluations_per_cpu_s`` (median
of this process's CPU time per call) is the figure to compare across runs on a shared
machine; the wall-time figures are upper bounds there. The target (>= 1.5e5 per second)
is judged on that figure. ``particle_evaluations_per_cpu_s_numpy_exp`` is the same call
with numpy's ``exp`` throughout (``EXP_TORCH_MIN_SIZE`` of
:mod:`gpfactors.models.gp.prepared` set out of reach), the gain of torch's ``exp``.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _harness import median_time, parse_args, print_table, write_json  # noqa: E402

from gpfactors.models.gp import prepared  # noqa: E402
from gpfactors.factors import GPDynamicsFactor  # noqa: E402
from gpfactors.models.gp.regression import GPRegression  # noqa: E402
from gpfactors.models.gp.threads import limited_threads  # noqa: E402
from gpfactors.models.gp.kernels import LinearKernel, RBFKernel, SumKernel  # noqa: E402

LATENT, CONTROL, N_TRAIN = 5, 6, 300
TARGET = 1.5e5  # particle-evaluations per CPU second, one thread


def trained_predictor(n_train: int, seed: int = 0):
    """A GP on a smooth toy second-order system (hyperparameters fixed, not trained: the
    prediction cost does not depend on their values)."""
    rng = np.random.default_rng(seed)
    q = 2 * LATENT + CONTROL
    Z = rng.normal(size=(n_train, q))
    M = rng.normal(scale=0.3, size=(q, LATENT))
    Y = np.tanh(Z @ M) + 0.01 * rng.normal(size=(n_train, LATENT))
    kernel = SumKernel(RBFKernel(q, lengthscale=np.full(q, 2.0)), LinearKernel(q, variances=0.1))
    return GPRegression(Z, Y, kernel, noise_var=1e-2).predictor()


def bare_mean_var(X: np.ndarray, lengthscale: float = 2.0, noise: float = 1e-2, D: int = LATENT):
    """The BLAS floor for comparison: an RBF GP's mean and variance in a few bare numpy /
    LAPACK calls (cross kernel by one GEMM, mean by one GEMM, variance by one TRSM).
    Returns ``fn(Z) -> (mean (S, D), var (S,))``."""
    import scipy.linalg as sla

    Xs = X / lengthscale
    sq = 0.5 * (Xs * Xs).sum(1)
    K = np.exp(Xs @ Xs.T - sq[:, None] - sq[None, :]) + noise * np.eye(X.shape[0])
    L = np.linalg.cholesky(K)
    alpha = np.random.default_rng(0).normal(size=(X.shape[0], D))

    def fn(Z):
        Zs = Z / lengthscale
        Ks = np.exp(Zs @ Xs.T - 0.5 * (Zs * Zs).sum(1)[:, None] - sq[None, :])
        V = sla.solve_triangular(L, Ks.T, lower=True, check_finite=False)
        return Ks @ alpha, 1.0 + noise - np.einsum("ij,ij->j", V, V)

    return fn


def median_cpu_time(fn, repeats: int) -> float:
    """Median CPU seconds of this process per ``fn()`` call (one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        c0 = time.process_time()
        fn()
        times.append(time.process_time() - c0)
    return statistics.median(times)


def main() -> int:
    args = parse_args("factor_throughput", __doc__.splitlines()[0],
                      extra=lambda p: (p.add_argument("--particles", type=int, default=1000),
                                       p.add_argument("--threads", type=int, default=1,
                                                      help="BLAS and torch threads of the timed calls (default 1)")))
    if args.threads < 1 or args.particles < 1:
        print("benchmarks/factor_throughput.py: --threads and --particles must be >= 1", file=sys.stderr)
        return 2
    repeats = 3 if args.quick else 15
    n_train = 100 if args.quick else N_TRAIN
    S = args.particles
    predictor = trained_predictor(n_train)
    factor = GPDynamicsFactor.second_order(predictor, 0, 1, 2, control=np.linspace(-0.5, 0.5, CONTROL))
    rng = np.random.default_rng(1)
    batch = {k: rng.normal(size=(S, LATENT)) for k in factor.key_list}
    Z = factor.gp_inputs(factor.check_batch(batch))

    t_default = median_time(lambda: factor.log_potential(batch), repeats=repeats)
    with limited_threads(args.threads):
        t_logp = median_time(lambda: factor.log_potential(batch), repeats=repeats)
        c_logp = median_cpu_time(lambda: factor.log_potential(batch), repeats=repeats)
        saved, prepared.EXP_TORCH_MIN_SIZE = prepared.EXP_TORCH_MIN_SIZE, sys.maxsize
        try:  # the same call with numpy's exp throughout
            c_numpy_exp = median_cpu_time(lambda: factor.log_potential(batch), repeats=repeats)
        finally:
            prepared.EXP_TORCH_MIN_SIZE = saved
        t_pred = median_time(lambda: predictor.mean_var(Z), repeats=repeats)
        t_check = median_time(lambda: factor.check_batch(batch), repeats=repeats)
        t_jac = median_time(lambda: factor.residual(batch, jacobians=True), repeats=max(3, repeats // 3))
        floor = bare_mean_var(predictor.X)
        t_floor = median_time(lambda: floor(Z), repeats=repeats)
        c_floor = median_cpu_time(lambda: floor(Z), repeats=repeats)
    rows = [
        {"what": "log_potential (checked batch, mean+var)", "seconds_per_call": t_logp, "particles_per_s": S / t_logp},
        {"what": "  of which predictor.mean_var", "seconds_per_call": t_pred, "particles_per_s": S / t_pred},
        {"what": "  of which check_batch", "seconds_per_call": t_check, "particles_per_s": S / t_check},
        {"what": "residual with Jacobians", "seconds_per_call": t_jac, "particles_per_s": S / t_jac},
        {"what": "reference: bare numpy RBF mean+var (GEMM, TRSM)", "seconds_per_call": t_floor,
         "particles_per_s": S / t_floor},
        {"what": "log_potential, CPU time", "seconds_per_call": c_logp, "particles_per_s": S / c_logp},
        {"what": "log_potential, CPU time, numpy's exp", "seconds_per_call": c_numpy_exp,
         "particles_per_s": S / c_numpy_exp},
        {"what": "reference: bare numpy RBF mean+var, CPU time", "seconds_per_call": c_floor,
         "particles_per_s": S / c_floor},
        {"what": "log_potential, default thread counts", "seconds_per_call": t_default,
         "particles_per_s": S / t_default},
    ]
    print(f"GPDynamicsFactor, {n_train}-point GP, q = {2 * LATENT + CONTROL}, D = {LATENT}, {S} particles/call, "
          f"{args.threads} thread(s)")
    print_table(rows)
    rate = S / t_logp
    cpu_rate = S / c_logp
    print(f"log_potential: {cpu_rate:.3g} particle-evaluations per CPU second, {args.threads} thread(s) "
          f"(target >= {TARGET:.2g}: {'met' if cpu_rate >= TARGET else 'NOT met'}; "
          f"{c_numpy_exp / c_logp:.2f}x the same call with numpy's exp)")
    print(f"wall clock: {rate:.3g} per s; with default thread counts: {S / t_default:.3g} per s")
    print(f"log_potential / bare-numpy floor, CPU time ratio: {c_logp / c_floor:.2f} (same run)")
    write_json(args.json, {"n_train": n_train, "particles": S, "rows": rows,
                           "particle_evaluations_per_s": rate, "target": TARGET,
                           "ratio_to_bare_numpy_floor": t_logp / t_floor,
                           "cpu_ratio_to_bare_numpy_floor": c_logp / c_floor, "quick": args.quick,
                           "threads": args.threads, "particle_evaluations_per_s_default_threads": S / t_default,
                           "particle_evaluations_per_cpu_s": S / c_logp,
                           "particle_evaluations_per_cpu_s_numpy_exp": S / c_numpy_exp})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
