"""Humanoid world speed: control steps per second with all sensors, one process and parallel.

One control step = 8 physics steps at 240 Hz (1/30 s of simulated time) + the gyro and
the 8 foot pressures read at every substep + the fall detector. Real-time factor =
control steps per second / 30. Rows:

- ``physics only``: the motor command and the 8 ``stepSimulation`` calls of each control
  step of the same motion, nothing read (the floor the sensors add to);
- ``trial, all sensors``: ``run_trial`` on the squat demonstration (63 steps, never
  stopped at the fall), solver iterations 50 (default) and 20;
- ``run_trials``: many such trials in W worker processes, pool start-up (fork + each
  worker building and settling its world) included; ``TrialPool``: the same on warm
  workers (as an imitation loop that keeps its pool); aggregate control steps per second.

``steps_per_cpu_s`` (single-process rows): control steps per CPU second of this process,
i.e. the speed on an otherwise idle core; on a loaded machine the wall-clock figures
are lower by the share of the cores other processes take.

    python benchmarks/humanoid_sim.py [--quick] [--json PATH]
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _harness import median_time, parse_args, print_table, write_json  # noqa: E402

from gpfactors.sim.demonstrations import make_demonstration  # noqa: E402
from gpfactors.sim.humanoid import CONTROL_HZ, N_JOINTS, POSITION_GAIN, SUBSTEPS, VELOCITY_GAIN  # noqa: E402
from gpfactors.sim.trials import TrialPool, run_trial, run_trials, shared_world  # noqa: E402


def median_cpu_time(fn, repeats: int = 5) -> float:
    """Median CPU seconds of this process for ``fn()``: what a step costs without the
    time lost to other processes on a loaded machine."""
    times = []
    for _ in range(repeats):
        c0 = time.process_time()
        fn()
        times.append(time.process_time() - c0)
    return float(np.median(times))


def main() -> None:
    args = parse_args("humanoid_sim", __doc__.splitlines()[0])
    repeats = 3 if args.quick else 5
    n_trials = 4 if args.quick else 8
    targets = make_demonstration("squat", seed=0).repetitions[0]
    T = targets.shape[0]
    rows = []

    world = shared_world()
    import pybullet as p

    def physics_only():
        world.reset()
        for t in range(T):
            p.setJointMotorControlArray(world.body, world.joint_ids, p.POSITION_CONTROL,
                                        targetPositions=list(targets[t]), positionGains=[POSITION_GAIN] * N_JOINTS,
                                        velocityGains=[VELOCITY_GAIN] * N_JOINTS,
                                        forces=list(world.force_limits), physicsClientId=world.client)
            for _ in range(SUBSTEPS):
                p.stepSimulation(physicsClientId=world.client)

    def single(case, fn):
        t = median_time(fn, repeats=repeats)
        cpu = median_cpu_time(fn, repeats=repeats)
        rows.append({"case": case, "workers": 1, "steps_per_s": T / t, "real_time_factor": T / t / CONTROL_HZ,
                     "steps_per_cpu_s": T / cpu})

    single("physics only (no sensors)", physics_only)
    for iters in (50, 20):
        shared_world(iters)
        single(f"trial, all sensors, {iters} solver it.", lambda: run_trial(targets, seed=0, solver_iterations=iters))

    batch = [targets] * n_trials
    for workers in sorted({2, os.cpu_count() or 1}):
        t0 = time.perf_counter()
        run_trials(batch, seeds=list(range(n_trials)), workers=workers)
        t = time.perf_counter() - t0
        rows.append({"case": f"run_trials x{n_trials}, incl. pool start-up", "workers": workers,
                     "steps_per_s": n_trials * T / t, "real_time_factor": n_trials * T / t / CONTROL_HZ})
        with TrialPool(workers) as pool:
            pool.run([targets[:2]] * workers)  # workers build their worlds
            t = median_time(lambda: pool.run(batch, seeds=list(range(n_trials))), repeats=max(1, repeats // 2),
                            warmup=0)
        rows.append({"case": f"TrialPool x{n_trials}, warm workers", "workers": workers,
                     "steps_per_s": n_trials * T / t, "real_time_factor": n_trials * T / t / CONTROL_HZ})

    base = rows[1]["steps_per_s"]
    for r in rows:
        r["ratio_vs_trial_50it"] = r["steps_per_s"] / base
    print(f"load average at the end: {os.getloadavg()}")
    print_table(rows, ["case", "workers", "steps_per_s", "real_time_factor", "ratio_vs_trial_50it", "steps_per_cpu_s"])
    write_json(args.json, {"rows": rows, "control_hz": CONTROL_HZ, "substeps": SUBSTEPS, "motion_length": T,
                           "load_average": os.getloadavg(), "quick": args.quick})


if __name__ == "__main__":
    main()
