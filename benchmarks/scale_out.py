"""Scale-out: cloth trajectories and MoCGPDM expert fits on the executors, and a projection past one machine.

    python benchmarks/scale_out.py [--quick] [--json PATH] [--skip-ray] [--skip-mocgpdm]

Figures (``gpfactors.executors``):

- ``cloth``: ``make_swing_dataset`` of ``--trajectories`` small 8x8 swings (default 100,
  quick 20) with 1 worker (this process) and with the process backend's 2 workers
  (pool start-up included), interleaved rounds, the median of each; the speed-up is
  measured within one run. ``cores_used`` = simulation CPU seconds / wall seconds.
- ``ray``: the same dataset on a local Ray started before the timing (``num_cpus`` 2,
  its workers warmed by one small dataset), against the process backend's run of the
  same round: ``ray_over_process`` (wall-time ratio).
- ``overhead``: per-task cost of 400 empty tasks (``abs``) on each backend, times the
  worker count: what dispatching one task costs a worker; ``pool_startup_s``: a 2-worker
  process pool's start to its first 2 results.
- ``mocgpdm``: MoCGPDM training (``--loops`` loops, default 3, quick 1, of 100 / 20 Adam
  steps; one BLAS / torch thread) on 10 large-swing trajectories (the real
  ``8x8_rng_swing_60_deg`` 0-9 where present, else 10 simulated large swings), in this
  process (one joint expert fit) against 2 process workers (the expert and gate fits
  as tasks, start-up included), and whether the two models are identical;
  ``fit_fraction``: the share of the in-process run's CPU seconds spent in the expert
  and gate fits (what the workers can share).
- ``projection``: a model (assumptions in BENCHMARKS.md, section scale_out) of the
  speed-up at 8, 32 and 128 CPUs of a 1000-trajectory dataset (from the measured
  per-trajectory CPU cost, per-task overhead, start-up and the parent's CSV writing) and
  of the cloth accuracy grid (21 MoCGPDM trainings; their measured times, BENCHMARKS.md
  section cloth_accuracy; and the measured expert-fit speed-up).
- ``loadavg``: the 1-minute load average before and after.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _harness import parse_args, print_table, write_json  # noqa: E402

from gpfactors.executors import ExecutorOptions, make_executor  # noqa: E402
from gpfactors.sim.dataset import write_cloth_dataset  # noqa: E402
from gpfactors.sim.swing_dataset import make_swing_dataset  # noqa: E402

#: MoCGPDM training seconds of the 21 (setup, size) tasks of the cloth accuracy grid
#: (BENCHMARKS.md, section cloth_accuracy, column "MoCGPDM train s"), the grid's task costs
GRID_TASK_SECONDS = [57, 156, 359, 189, 416, 558, 144, 349, 516, 61, 93, 179, 33, 76, 154, 39, 68, 173, 44, 104, 215]
CPUS = (8, 32, 128)
#: the most CPUs one training's fits are given (its 10-30 experts and 2 gate fits, unequal in size)
MAX_CPUS_PER_TRAINING = 16


def _extra(parser):
    parser.add_argument("--trajectories", type=int, default=None, help="cloth dataset size (default 100, quick 20)")
    parser.add_argument("--rounds", type=int, default=None, help="interleaved timing rounds (default 3, quick 1)")
    parser.add_argument("--loops", type=int, default=None, help="MoCGPDM loops (default 3, quick 1)")
    parser.add_argument("--skip-ray", action="store_true", help="leave the Ray figures out")
    parser.add_argument("--skip-mocgpdm", action="store_true", help="leave the MoCGPDM figures out")


def _dataset(n: int, **kw) -> tuple[float, list]:
    t0 = time.perf_counter()
    trajs = make_swing_dataset(60, "small", n, seed=0, progress=False, **kw)
    return time.perf_counter() - t0, trajs


def _same(a, b) -> bool:
    return all(x.index == y.index and np.array_equal(x.states, y.states) and np.array_equal(x.controls, y.controls)
               for x, y in zip(a, b)) and len(a) == len(b)


def cloth(n: int, rounds: int, ray_on: bool) -> dict:
    walls: dict[str, list] = {"1": [], "2": [], "ray": [], "2 (ray round)": []}
    cpu = []
    ref = None
    for _ in range(rounds):
        w, ref = _dataset(n, workers=1)
        walls["1"].append(w)
        cpu.append(sum(t.meta["cpu_s"] for t in ref))
        w, two = _dataset(n, workers=2)
        walls["2"].append(w)
        assert _same(ref, two), "2 workers gave other trajectories than 1"
    out = {"trajectories": n, "rounds": rounds, "wall_1_s": statistics.median(walls["1"]),
           "wall_2_s": statistics.median(walls["2"]), "sim_cpu_s": statistics.median(cpu)}
    out["speedup_2_vs_1"] = out["wall_1_s"] / out["wall_2_s"]
    out["cores_used_2"] = out["sim_cpu_s"] / out["wall_2_s"]
    out["cpu_per_trajectory_s"] = out["sim_cpu_s"] / n
    if ray_on:
        import ray

        t0 = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
        out["ray_init_s"] = time.perf_counter() - t0
        out["ray_warmup_s"], _ = _dataset(4, backend="ray")  # the workers import gpfactors and pybullet once
        for _ in range(rounds):
            w, via_ray = _dataset(n, backend="ray")
            walls["ray"].append(w)
            assert _same(ref, via_ray), "Ray gave other trajectories than 1 worker"
            w, _ = _dataset(n, workers=2)
            walls["2 (ray round)"].append(w)
        out["wall_ray_s"] = statistics.median(walls["ray"])
        out["wall_2_ray_round_s"] = statistics.median(walls["2 (ray round)"])
        out["ray_over_process"] = out["wall_ray_s"] / out["wall_2_ray_round_s"]
    out["walls"] = walls
    return out


def overhead(ray_on: bool, n: int = 400) -> tuple[dict, float]:
    """Per-task overhead of each backend (empty tasks, times the 2 workers), and the
    start-up of a 2-worker process pool (start to the first results of 2 empty tasks)."""
    rows = {}
    t0 = time.perf_counter()
    with make_executor(ExecutorOptions(backend="process", workers=2)) as ex:
        ex.map(abs, [1, 2])
        startup = time.perf_counter() - t0
    for backend in ("process",) + (("ray",) if ray_on else ()):
        with make_executor(ExecutorOptions(backend=backend, workers=2)) as ex:
            ex.map(abs, list(range(8)))  # warm
            t0 = time.perf_counter()
            ex.map(abs, list(range(n)))
            rows[backend] = 2 * (time.perf_counter() - t0) / n
    return rows, startup


def write_cost(trajs, repeats: int = 3) -> float:
    """The parent's atomic CSV writing per trajectory (the fastest of ``repeats`` writes)."""
    best = math.inf
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            write_cloth_dataset(tmp, trajs)
            best = min(best, (time.perf_counter() - t0) / len(trajs))
    return best


def mocgpdm(loops: int, steps: int) -> dict:
    from gpfactors.models.cloth.mixture_training import expert_arrays
    from gpfactors.models.cloth.mocgpdm import MoCGPDM
    from gpfactors.models.gp.threads import limited_threads
    from gpfactors.sim.dataset import find_cloth_data, load_cloth_dataset

    folder = find_cloth_data("8x8_rng_swing_60_deg")
    if folder is not None:
        train, source = load_cloth_dataset(folder, list(range(10))), "8x8_rng_swing_60_deg 0-9"
    else:
        train, source = make_swing_dataset(60, "large", 10, seed=0, progress=False), "10 simulated large swings"
    from gpfactors.models.cloth import mixture_training

    runs = {}
    fit_cpu = [0.0]
    originals = {name: getattr(mixture_training.MixtureTraining, name) for name in ("optimize_experts", "fit_gates")}

    def timed(fn):  # CPU seconds of this process in the expert and gate fits (the in-process run)
        def wrapper(self, *a, **k):
            c0 = time.process_time()
            try:
                return fn(self, *a, **k)
            finally:
                fit_cpu[0] += time.process_time() - c0
        return wrapper

    for label, executor in (("1", None), ("2", ExecutorOptions(backend="process", workers=2))):
        with limited_threads(1):
            if executor is None:
                for name, fn in originals.items():
                    setattr(mixture_training.MixtureTraining, name, timed(fn))
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                model = MoCGPDM(seed=0)
                report = model.fit(train, loops=loops, adam_steps=steps, executor=executor)
            finally:
                for name, fn in originals.items():
                    setattr(mixture_training.MixtureTraining, name, fn)
            wall = time.perf_counter() - t0
            if executor is None:
                total_cpu = time.process_time() - c0
        runs[label] = {"wall_s": wall, "loops": report.loops, "experts": list(model.n_experts),
                       "state": (expert_arrays(model.objective), model.gate_map, model.gate_dyn, model.z_map,
                                 model.z_dyn, report.losses)}
    a, b = runs["1"]["state"], runs["2"]["state"]
    same = (a[0].keys() == b[0].keys() and all(np.array_equal(a[0][k], b[0][k]) for k in a[0])
            and all(np.array_equal(x, y) for x, y in zip(a[1:5], b[1:5])) and a[5] == b[5])
    return {"data": source, "loops": loops, "adam_steps": steps, "wall_1_s": runs["1"]["wall_s"],
            "wall_2_s": runs["2"]["wall_s"], "speedup_2_vs_1": runs["1"]["wall_s"] / runs["2"]["wall_s"],
            "experts": runs["1"]["experts"], "same_model": bool(same), "cpu_1_s": total_cpu,
            "fit_fraction": fit_cpu[0] / total_cpu}


def _lpt(costs, cpus: int) -> float:
    """Makespan of ``costs`` on ``cpus`` machines, longest task first to the least loaded."""
    loads = [0.0] * cpus
    for c in sorted(costs, reverse=True):
        i = loads.index(min(loads))
        loads[i] += c
    return max(loads)


def projection(cpu_per_traj: float, task_overhead: float, startup: float, write_per_traj: float,
               expert_fraction: float, n: int = 1000) -> dict:
    """Projected speed-ups (see BENCHMARKS.md, section scale_out, for the assumptions)."""
    one = n * (cpu_per_traj + write_per_traj)
    dataset = {}
    for p in CPUS:
        t = startup + math.ceil(n / p) * (cpu_per_traj + task_overhead) + n * write_per_traj
        dataset[p] = {"seconds": t, "speedup": one / t}
    grid = {}
    total = float(sum(GRID_TASK_SECONDS))
    for p in CPUS:
        flat = _lpt(GRID_TASK_SECONDS, p) if p < len(GRID_TASK_SECONDS) else max(GRID_TASK_SECONDS)
        if p < len(GRID_TASK_SECONDS):
            nested_t, most = flat, 1
        else:  # every training runs at once; each spare CPU goes to the training that ends last
            k = [1] * len(GRID_TASK_SECONDS)
            time_of = lambda i: GRID_TASK_SECONDS[i] * ((1 - expert_fraction) + expert_fraction / k[i])  # noqa: E731
            for _ in range(p - len(GRID_TASK_SECONDS)):
                open_ = [i for i in range(len(k)) if k[i] < MAX_CPUS_PER_TRAINING]
                if not open_:
                    break
                k[max(open_, key=time_of)] += 1
            nested_t, most = max(time_of(i) for i in range(len(k))), max(k)
        grid[p] = {"tasks_only_s": flat, "tasks_only_speedup": total / flat, "with_expert_fits_s": nested_t,
                   "with_expert_fits_speedup": total / nested_t, "most_cpus_per_training": most}
    return {"dataset_1000": dataset, "grid": grid, "grid_serial_s": total,
            "inputs": {"cpu_per_trajectory_s": cpu_per_traj, "task_overhead_s": task_overhead, "startup_s": startup,
                       "write_per_trajectory_s": write_per_traj, "expert_fit_fraction": expert_fraction}}


def main() -> int:
    args = parse_args("scale_out", __doc__.splitlines()[0], _extra)
    n = args.trajectories or (20 if args.quick else 100)
    rounds = args.rounds or (1 if args.quick else 3)
    loops = args.loops or (1 if args.quick else 3)
    steps = 20 if args.quick else 100
    ray_on = not args.skip_ray
    if ray_on:
        try:
            import ray  # noqa: F401
        except ImportError:
            print('Ray is not installed (pip install "gpfactors[ray]"): its figures are left out')
            ray_on = False
    load_before = os.getloadavg()[0]
    c = cloth(n, rounds, ray_on)
    print_table([{k: v for k, v in c.items() if k != "walls"}])
    over, pool_startup = overhead(ray_on)
    print("per-task overhead, s:", {k: f"{v:.2e}" for k, v in over.items()})
    _, trajs = _dataset(min(n, 20), workers=1)
    write_s = write_cost(trajs)
    if ray_on:  # the MoCGPDM runs on this machine's two cores alone
        import ray

        ray.shutdown()
    moe = None
    if not args.skip_mocgpdm:
        moe = mocgpdm(loops, steps)
        print_table([moe])
    # on a cluster the start-up is the workers' first imports (Ray), or the pool's start (processes)
    startup = c.get("ray_warmup_s", pool_startup)
    fraction = moe["fit_fraction"] if moe else 0.0
    proj = projection(c["cpu_per_trajectory_s"], over.get("ray", over["process"]), startup, write_s, fraction)
    print_table([{"cpus": p, **v} for p, v in proj["dataset_1000"].items()])
    print_table([{"cpus": p, **v} for p, v in proj["grid"].items()])
    load_after = os.getloadavg()[0]
    print(f"1-minute load average: {load_before:.2f} before, {load_after:.2f} after ({os.cpu_count()} cores)")
    write_json(args.json, {"cloth": c, "overhead_s": over, "pool_startup_s": pool_startup, "write_per_trajectory_s": write_s, "mocgpdm": moe,
                           "projection": proj, "loadavg_before": load_before, "loadavg_after": load_after,
                           "quick": args.quick,
                           "targets": {"cloth_speedup_2_vs_1": 1.7, "ray_over_process": 1.2,
                                       "mocgpdm_speedup_2_vs_1": 1.5}})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
