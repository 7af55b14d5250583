"""Cloth simulation speed: real-time factor of one 8x8 trajectory, and parallel throughput.

    python benchmarks/cloth_sim.py [--quick] [--json PATH] [--workers N ...]

Figures:
- ``realtime_factor_wall`` / ``realtime_factor_cpu``: simulated seconds per wall (CPU)
  second for one trajectory in this process (the resting state is cached first, as it
  is after a worker's first trajectory); the CPU figure is less sensitive to other load
  on the machine.
- ``trajectories_per_minute`` for 1 worker and for each ``--workers`` count, through
  ``make_swing_dataset`` (process start-up and each worker's settling included), and the
  speed-up over 1 worker measured in the same run; ``sim_cpu_s`` (CPU seconds spent in
  the simulations, summed over workers) and ``cores_used = sim_cpu_s / wall_s`` show how
  much of the machine the run got:
  on a machine that other jobs keep busy the speed-up is capped by the share of cores
  left, not by the code.
- ``loadavg``: the machine's 1-minute load average before and after, since other jobs
  on a shared machine slow every figure down.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _harness import median_time, parse_args, print_table, write_json  # noqa: E402

from gpfactors.sim.cloth import ClothParams, settled_positions  # noqa: E402
from gpfactors.sim.dataset import find_cloth_data, load_cloth_dataset, write_cloth_dataset  # noqa: E402
from gpfactors.sim.swing_dataset import default_workers, make_swing_dataset, simulate_swing  # noqa: E402


def _extra(parser):
    parser.add_argument("--workers", type=int, nargs="+", default=None,
                        help="worker counts to compare with 1 (default: 2 and the number of cores)")
    parser.add_argument("--repeats", type=int, default=None, help="timing repeats (default 5, quick 3)")
    parser.add_argument("--trajectories", type=int, default=None,
                        help="trajectories per throughput run (default 24, quick 4); worker start-up is "
                             "included, so larger runs show the steady-state speed-up")


def single_trajectory(amplitude: str, repeats: int) -> dict:
    params = ClothParams()
    settled_positions(params)  # cache the resting state, as a worker has after its first trajectory
    n_steps = {"small": 62, "large": 102}[amplitude]
    simulated = (n_steps - 1) / params.control_hz
    walls, cpus = [], []
    for r in range(repeats + 1):
        t0, c0 = time.perf_counter(), time.process_time()
        simulate_swing(60, amplitude, seed=0, index=r, params=params)
        if r:  # the first run warms up
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
    wall, cpu = statistics.median(walls), statistics.median(cpus)
    return {"case": f"one 8x8 {amplitude} trajectory ({n_steps} steps, {simulated:.2f} s simulated, "
                    f"{params.substeps} substeps)",
            "wall_s": wall, "cpu_s": cpu, "realtime_factor_wall": simulated / wall,
            "realtime_factor_cpu": simulated / cpu}


def settle_cost() -> float:
    from gpfactors.sim import cloth

    def run():
        cloth._settled.cache_clear()  # force the computation a fresh worker does once
        settled_positions(ClothParams())

    return median_time(run, repeats=3, warmup=0)


def loading(repeats: int) -> list[dict]:
    """Reading datasets: a real folder (51 x 102 x 192) where present, and a simulated one written here."""
    import tempfile

    rows = []
    real = find_cloth_data("8x8_rng_swing_60_deg")
    if real is not None:
        t = median_time(lambda: load_cloth_dataset(real), repeats=repeats)
        rows.append({"case": "load real 8x8_rng_swing_60_deg (51 x 102 x 192)", "seconds": t})
    trajs = make_swing_dataset(60, "large", 8, seed=0, workers=1, progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        rows.append({"case": "write 8 simulated large trajectories (CSV, exact)",
                     "seconds": median_time(lambda: write_cloth_dataset(tmp, trajs), repeats=repeats)})
        rows.append({"case": "load them back", "seconds": median_time(lambda: load_cloth_dataset(tmp), repeats=repeats)})
    return rows


def throughput(workers: int, n: int) -> dict:
    t0 = time.perf_counter()
    trajs = make_swing_dataset(60, "small", n, seed=0, workers=workers, progress=False)
    wall = time.perf_counter() - t0
    cpu = sum(t.meta["cpu_s"] for t in trajs)  # CPU seconds spent simulating, in whichever process
    return {"workers": workers, "trajectories": n, "wall_s": wall, "trajectories_per_minute": 60.0 * n / wall,
            "sim_cpu_s": cpu, "cores_used": cpu / wall}


def main() -> int:
    args = parse_args("cloth_sim", __doc__.splitlines()[0], _extra)
    repeats = args.repeats or (3 if args.quick else 5)
    counts = args.workers or sorted({2, default_workers()})
    load_before = os.getloadavg()[0]
    single = [single_trajectory(a, repeats) for a in ("small", "large")]
    settle = settle_cost()
    print_table(single, ["case", "wall_s", "cpu_s", "realtime_factor_wall", "realtime_factor_cpu"])
    print(f"settling the resting cloth (once per process and parameter set): {settle:.3f} s wall")
    n = args.trajectories or (4 if args.quick else 24)
    rounds = 1 if args.quick else 3
    rows = []
    for w in [1, *[c for c in counts if c != 1]]:
        runs = [throughput(w, n) for _ in range(rounds)]
        best = sorted(runs, key=lambda r: r["wall_s"])[len(runs) // 2]  # the median run
        rows.append(best)
    base = rows[0]["trajectories_per_minute"]
    for r in rows:
        r["speedup_vs_1"] = r["trajectories_per_minute"] / base
    print_table(rows, ["workers", "trajectories", "wall_s", "sim_cpu_s", "cores_used", "trajectories_per_minute",
                       "speedup_vs_1"])
    io = loading(repeats)
    print_table(io, ["case", "seconds"])
    load_after = os.getloadavg()[0]
    print(f"1-minute load average: {load_before:.2f} before, {load_after:.2f} after ({os.cpu_count()} cores)")
    write_json(args.json, {"single": single, "settle_wall_s": settle, "parallel": rows, "io": io,
                           "loadavg_before": load_before, "loadavg_after": load_after, "quick": args.quick,
                           "targets": {"realtime_factor": 30.0, "speedup_2_workers": 1.7}})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
