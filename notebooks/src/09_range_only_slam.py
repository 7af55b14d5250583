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
# # Range-only SLAM with nonparametric belief propagation
#
# A range measurement says a beacon lies somewhere on a circle around the robot. One
# range gives a ring, two give two arcs' crossings, and only a path that turns picks
# one of the mirrored answers: exactly the beliefs a Gaussian cannot hold. NBP
# (`gpfactors.inference.nbp`) keeps them as particles; gtsam's own `RangeFactor2`,
# `RangeFactor2D`, `PriorFactorPose2` and `BetweenFactorPose2` work in it directly,
# `Pose2` keys in gtsam's chart (`retract` / `localCoordinates`).
#
# 1. A synthetic problem with two mirrored modes against a grid reference.
# 2. CMU's Plaza2 range-only data set (in the gtsam wheel, `gpfactors.datasets.plaza`):
#    the beacons' early beliefs from the ranges alone, then the whole path.
#
# The Plaza2 part uses a prefix of the data (`N_STEPS` odometry steps) to keep the run
# short; `python benchmarks/nbp_loopy.py` runs the whole data set. With
# `GPFACTORS_NOTEBOOK_CI=1` (set by the test suite) every size is tiny.

# %%
import os
import sys
import time
from pathlib import Path

import gtsam
import matplotlib.pyplot as plt
import numpy as np
from gtsam.symbol_shorthand import L

from gpfactors.datasets import plaza
from gpfactors.inference.belief_propagation import NBPOptions

sys.path.insert(0, str(Path.cwd().parent / "benchmarks" if Path.cwd().name == "notebooks" else Path("benchmarks")))
import _range_only as ro

CI = os.environ.get("GPFACTORS_NOTEBOOK_CI") == "1"
N_PARTICLES = 100 if CI else 500     # particles per message, synthetic problem
GRID = 81 if CI else 161             # grid points per axis of the reference
PLAZA_PARTICLES = 50 if CI else 150  # particles per message, Plaza2
N_STEPS = 300 if CI else 1500        # Plaza2 odometry steps used (of 4090)
N_RANGES = 30 if CI else 200         # Plaza2 ranges the beacon beliefs use

# %% [markdown]
# ## Two beacons, two mirrored modes
#
# A point `P` has one range to each of two beacons on the x axis (2-D points with tight
# priors) and a weak prior centred slightly above the axis. The reference posterior is a
# fine grid with the beacons integrated out by quadrature; the belief's own mixture
# density is evaluated on the same grid. Sampled range messages are rings (kernel
# bandwidth 0.05 of the ring's spread), and the belief's draws from their product are
# importance-weighted by each ring's exact density over its kernel estimate
# (`NBPOptions(belief_correction=256)`, `run_range_only`'s default), which takes the
# kernels' widening and lumpiness out of the modes.

# %%
t0 = time.perf_counter()
syn = ro.run_range_only(n_particles=N_PARTICLES, seed=0, grid=GRID, arrays=True)
print(f"mode masses: belief {syn['mass_upper']:.3f} / {syn['mass_lower']:.3f}, "
      f"reference {syn['reference_mass_upper']:.3f} / {syn['reference_mass_lower']:.3f}; "
      f"KL(reference || belief) = {syn['kl']:.3f} nats; NBP {syn['seconds']:.2f} s")

fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), sharex=True, sharey=True)
ext = [syn["xs"][0], syn["xs"][-1], syn["ys"][0], syn["ys"][-1]]
for ax, grid, title in zip(axes, (syn["reference"], syn["belief_grid"]), ("grid reference", "NBP belief")):
    ax.imshow(grid, origin="lower", extent=ext, cmap="viridis")
    ax.plot(*ro.BEACONS.T, "w^", ms=9)
    ax.set_title(title)
    ax.set_xlim(-2.5, 2.5)
    ax.set_ylim(-2.5, 2.5)
plt.show()

# %% [markdown]
# ## Plaza2: beacons from nothing but the ranges
#
# Each pose a range is taken at is a `Pose2` key with a prior at dead reckoning
# (`PlazaData.dead_reckoning`: the odometry composed from `Pose2(x0, y0, pi + GT
# heading0)`), 1 m and 0.1 rad for the drift; the beacons start from nothing. A range
# factor's message to its beacon is a ring around the pose's draws, and the beacon's
# belief the product of its rings: after a handful of ranges a ring or a pair of arcs;
# after more, as the path turns, one blob. The ring messages' kernels are 0.05 of the
# rings' spread (`NBPOptions(bandwidth=0.05)`, as in the synthetic problem), so the rings
# stay thin.

# %%
data = plaza("Plaza2")
RINGS = NBPOptions(iterations=1, schedule="forward-backward", bandwidth=0.05)
fig, axes = plt.subplots(1, 3, figsize=(14, 4.8), sharex=True, sharey=True)
rng = np.random.default_rng(0)
for ax, n_r in zip(axes, (4, 12, N_RANGES)):
    t0 = time.perf_counter()
    beliefs, used = ro.plaza_beacon_beliefs(data, n_r, n_particles=PLAZA_PARTICLES, seed=0, options=RINGS)
    path = np.array([p.translation() for p in data.dead_reckoning(int(data.range_pose_index()[:n_r].max()))])
    ax.plot(*path.T, "k-", lw=1, label="dead reckoning")
    for b in sorted(data.beacons):
        if L(b) in beliefs:
            s = beliefs[L(b)].sample(1500, rng)
            ax.plot(*s.T, ".", ms=1.5, alpha=0.4)
        ax.plot(*data.beacons[b], "r*", ms=12)
    ax.set_title(f"first {n_r} ranges ({time.perf_counter() - t0:.0f} s)")
    ax.set_aspect("equal")
axes[0].legend(loc="lower left")
plt.show()

# %% [markdown]
# ## The whole path: NBP beacons, then the Laplace treatment of the poses
#
# With each beacon at its NBP belief's mode (the last panel), the path and beacons are
# solved jointly with the poses Gaussian (gtsam's LM on GTSAM's RangeISAMExample_plaza2
# graph: its noise models, robust ranges), here over the first `N_STEPS` steps. Beside
# it, LM from the example's naive beacons (near the origin) and from the true beacons
# (the best case). `python benchmarks/nbp_loopy.py` reports the whole data set.

# %%
graph, poses = ro.plaza_graph(data, N_STEPS)
starts = {"LM, naive beacons": ro.PLAZA_NAIVE_BEACONS, "LM, true beacons": data.beacons,
          "NBP beacons + Laplace": {b: beliefs[L(b)].mode() for b in data.beacons if L(b) in beliefs}}
solved = {}
for name, start in starts.items():
    t0 = time.perf_counter()
    solved[name] = ro._lm(graph, ro._values(poses, start))
    err = ro.plaza_errors(data, solved[name], len(poses))
    beacon = ", ".join(f"L{b}: {e:.2f}" for b, e in sorted(err["beacon_error"].items()))
    print(f"{name:22s} beacons [m] {beacon}; path RMS {err['path_rms']:.2f} m; {time.perf_counter() - t0:.1f} s")

# %%
fig, ax = plt.subplots(figsize=(7, 6))
ax.plot(*data.ground_truth[:len(poses), 1:3].T, "k-", lw=2, label="ground truth")
ax.plot(*np.array([p.translation() for p in poses]).T, "C1--", lw=1, label="dead reckoning")
best = solved["NBP beacons + Laplace"]
ax.plot(*np.array([best.atPose2(gtsam.symbol("x", i)).translation() for i in range(len(poses))]).T, "C0-", lw=1,
        label="NBP beacons + Laplace")
for b in sorted(data.beacons):
    ax.plot(*data.beacons[b], "r*", ms=12)
    if b in starts["NBP beacons + Laplace"]:
        ax.plot(*starts["NBP beacons + Laplace"][b], "C2o", ms=7)
        ax.plot(*best.atVector(L(b)), "C0x", ms=9)
ax.set_aspect("equal")
ax.legend()
plt.show()
