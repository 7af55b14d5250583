# ---
# jupyter:
#   jupytext:
#     formats: ipynb,src//py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Model predictive control of the cloth with a learned CGPDM
#
# The cloth paper learns the cloth's dynamics *for* manipulation. Here a trained CGPDM
# closes the loop: at every control step (30 Hz) the controller sees the simulated cloth's
# node positions, plans the upper corners' displacements over a horizon of H steps so
# that the free lower corners do what the task asks, executes the first and repeats
# (`gpfactors.control.cloth_mpc`). Two solvers plan the same cost:
#
# - **graph**: latent states, controls and corner positions in one GTSAM factor graph
#   (the model's GP dynamics and GP observation factors, smoothness factors on the
#   controls, the task cost as factors), solved by `optimize`, warm-started from the
#   previous plan;
# - **sampling**: MPPI over batched rollouts of the model, then one Gauss-Newton step on
#   its plan through the model's rollout (`MPCOptions.refine`).
#
# The world's cloth is *not* the one the model learned: 1.3x heavier and 0.7x as stiff,
# so it sags lower and swings differently. Two tasks: **track** (the lower corners follow
# those of a reference swing, given only its node positions) and **reach** (they go to the
# reference's final lower-corner positions and stay).
#
# Small settings so that the notebook runs in under three minutes on 2 cores: a CGPDM
# trained on 6 short simulated paths (about 400 points, a short schedule), one reference
# of 60 steps, MPPI with 32 rollouts. The full comparison (more training data, MoCGPDM and
# the linear baseline, partial observations) is `benchmarks/cloth_mpc.py` (BENCHMARKS.md,
# section cloth_mpc). With `GPFACTORS_NOTEBOOK_CI=1` (set by the test suite) everything is
# smaller still.

# %%
import os
import time

import matplotlib.pyplot as plt
import numpy as np

from gpfactors.control.cloth_mpc import MPCOptions
from gpfactors.control.cloth_mpc_data import simulate_paths
from gpfactors.control.cloth_mpc_plant import ClothPlant
from gpfactors.control.cloth_mpc_plots import plot_against_reference
from gpfactors.control.cloth_mpc_tasks import lower_corners, run_task
from gpfactors.models.cloth.cgpdm import CGPDM
from gpfactors.models.gp.threads import limited_threads

CI = os.environ.get("GPFACTORS_NOTEBOOK_CI") == "1"
MISMATCH = {"mass": 1.3, "stiffness": 0.7, "damping": 1.0}

# %% [markdown]
# ## Training data and model
#
# The swing presets move the corners only in the y-z plane and never stop, so the
# training paths here (`simulate_paths`) also move the corners along x through random
# waypoints with holds, and the swings end at rest: what *reach* needs.

# %%
n_way, n_swing, steps = (2, 1, 40) if CI else (4, 2, 70)
data = (simulate_paths("waypoints", n_way, seed=1, n_steps=steps)
        + simulate_paths("swing", n_swing, seed=2, n_steps=steps))
t0 = time.perf_counter()
model = CGPDM(latent_dim=5)
with limited_threads(1):
    model.fit(data, adam_steps=20 if CI else 60, lbfgs_steps=10 if CI else 30)
plant = ClothPlant.from_model(model)
print(f"CGPDM on {sum(len(t.states) for t in data)} points in {time.perf_counter() - t0:.0f} s; "
      f"{model.controls.report()}")

# %% [markdown]
# ## Track and reach with both solvers
#
# The reference is a swing the model never saw (seed 3). `run_task` also replays the
# reference's own controls in the mismatched world, and executes the *open-loop plan*
# (the controller run against its own model from the first observation, without
# feedback).

# %%
ref = simulate_paths("swing", 1, seed=3, n_steps=25 if CI else 60)[0]
results = {}
for task in ("track", "reach"):
    for solver in ("sampling", "graph"):
        options = MPCOptions(solver=solver, horizon=10, samples=16 if CI else 32, iterations=2)
        with limited_threads(1):
            r = run_task(plant, ref.states, ref.controls, task, options, mismatch=MISMATCH)
        results[task, solver] = r
        print(f"{task:5s} {solver:8s}: lower corners {1000 * r['corner_rms_m']:5.1f} mm RMS "
              f"(replay {1000 * r['replay_corner_rms_m']:5.1f}, open-loop plan "
              f"{1000 * r['open_loop_plan_corner_rms_m']:5.1f}); {r['step_ms']:6.1f} ms per decision "
              f"(CPU {r['step_cpu_ms']:5.1f} ms); plan cost {r['plan_cost']:.3g}")

# %% [markdown]
# ## The executed cloth against the reference
#
# Blue: the controlled cloth (sampling solver); grey: the reference; red crosses: where
# the lower corners should be.

# %%
T = len(ref.states)
steps_shown = [0, T // 4, T // 2, T - 1]
for task in ("track", "reach"):
    ep = results[task, "sampling"]["episodes"]["mpc"]
    lower = lower_corners(ref.states, plant.n_side)
    targets = lower if task == "track" else np.repeat(lower[-1:], T, 0)
    fig = plot_against_reference(ep.states, ref.states, steps_shown, targets=targets, title=task)
    plt.show()

# %% [markdown]
# ## Corner error over time, and what each solver costs
#
# Left: the distance of the lower corners to the reference's (track) for the controller
# with each solver, the replay and the open-loop plan. Right: the wall time of each
# decision (the graph solver's LM iterations against MPPI's batched rollouts) and the
# cost of each plan under the model (the same formula for both).

# %%
fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
lower = lower_corners(ref.states, plant.n_side)
for name, style in (("sampling", "-"), ("graph", "-")):
    ep = results["track", name]["episodes"]["mpc"]
    err = np.linalg.norm((lower_corners(ep.states, plant.n_side) - lower).reshape(T, 2, 3), axis=2).mean(1)
    axes[0].plot(1000 * err, style, label=f"MPC, {name}")
for name in ("replay", "open_loop_plan"):
    ep = results["track", "sampling"]["episodes"][name]
    err = np.linalg.norm((lower_corners(ep.states, plant.n_side) - lower).reshape(T, 2, 3), axis=2).mean(1)
    axes[0].plot(1000 * err, "--", label=name.replace("_", " "))
axes[0].set(xlabel="step (30 Hz)", ylabel="lower-corner error [mm]", title="track, mass x1.3, stiffness x0.7")
axes[0].legend(fontsize=8)
for name in ("sampling", "graph"):
    ep = results["track", name]["episodes"]["mpc"]
    axes[1].plot(ep.step_ms, label=name)
    axes[2].semilogy(ep.plan_cost, label=name)
axes[1].set(xlabel="decision", ylabel="wall time [ms]", title="time per decision")
axes[2].set(xlabel="decision", ylabel="plan cost", title="cost of the plan under the model")
axes[1].legend()
axes[2].legend()
plt.tight_layout()
plt.show()

# %% [markdown]
# Both solvers bring the lower corners much closer to the reference than replaying the
# reference's own controls or executing a plan made once from the start: feedback (the
# latent state is estimated again from every observation, and an integral term on the
# observed lower corners' error removes the steady sag offset of the heavier, softer
# cloth, starting from that offset as read on the resting cloth before the first step)
# does what the model alone cannot. With the small model and the small swing here
# the figures differ from those of `benchmarks/cloth_mpc.py` (large swings, larger models).
