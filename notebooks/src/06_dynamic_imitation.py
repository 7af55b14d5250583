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
# # Dynamic imitation of a squat by inference in a DBN
#
# The imitation paper (Secs. III-VI): a humanoid must imitate a human's squat, but replaying
# the human's joint angles kinematically makes it fall backwards. We
#
# 1. embed the demonstrations (3-5 noisy repetitions) in a 4-D PCA action space `C`,
# 2. build the DBN of Fig. 1 as a gtsam factor graph: human kinematics `m_t = C a_t + v`
#    (Eq. 1), action smoothness (Eq. 5), the GP forward model `P(s_{t+1} | s_t, a_t)` with
#    `s_t = [k_t; d_t]` (sensed gyro + foot-pressure features, Eq. 2) and backward GPs, and
#    the balance evidence `P(b_t = 1 | d_t)` (Eq. 3),
# 3. run bootstrap trials drawn from the beliefs given the human motion only (the first
#    executes the beliefs' mean, the next 8 that mean offset along each action component),
# 4. then constrained trials: inference with the balance evidence, execute the most
#    probable actions, add the data, refit, repeat -- and plot Figs. 4 and 5.
#
# With `GPFACTORS_NOTEBOOK_CI=1` (set by the test suite) a tiny, shortened squat is used.

# %%
import os
import time

import matplotlib.pyplot as plt
import numpy as np

from gpfactors.models.imitation.action_space import ActionSpace
from gpfactors.models.imitation.dbn import build_imitation_graph
from gpfactors.control.imitation_loop import imitation_init, imitation_step, kinematic_replay
from gpfactors.models.imitation.config import ForwardModelSettings, ImitationConfig, TrialSettings, motion_preset
from gpfactors.models.imitation.records import balance_loglik
from gpfactors.sim.demonstrations import make_demonstration
from gpfactors.sim.humanoid import JOINT_NAMES

CI = os.environ.get("GPFACTORS_NOTEBOOK_CI") == "1"
LENGTH = 24 if CI else 63          # control steps (1/30 s each)
BOOTSTRAP = 3 if CI else 20        # exploration trials
CONSTRAINED = 2 if CI else 20      # trials with the balance evidence
SEED = 0

# %% [markdown]
# ## 1. Demonstrations and the latent action space
#
# The squat's repetitions differ in amplitude and timing. PCA keeps almost all of their
# variance in the first component (a squat is one coordinated joint pattern); the other
# three give the robot room to deviate from the human.

# %%
demo = make_demonstration("squat", seed=SEED, length=LENGTH)
space = ActionSpace.fit(demo.repetitions, n_components=4)
print(f"{len(demo.repetitions)} repetitions of {demo.length} steps; variance explained per component:",
      np.round(space.explained_variance_ratio, 4), f"(total {space.variance_explained:.4f})")
print(f"round-trip RMS of the demonstrations: {space.reconstruction_rms(np.concatenate(demo.repetitions)):.2e} rad")
fig, ax = plt.subplots(figsize=(7, 3))
for j in ("right_hip_y", "right_knee", "right_ankle_y"):
    i = JOINT_NAMES.index(j)
    for r in demo.repetitions:
        ax.plot(np.degrees(r[:, i]), lw=0.8)
ax.set_xlabel("control step"); ax.set_ylabel("joint angle (deg)"); ax.set_title("squat repetitions: hip, knee, ankle")
plt.show()

# %% [markdown]
# ## 2. The loop: kinematic replay, bootstrap, constrained trials
#
# `imitation_init` / `imitation_step` are the loop's init/step; the first step runs all
# bootstrap trials (in parallel; the first executes the beliefs' mean, the human motion in
# the action space: `LoopSettings.bootstrap_mean`; the next 8 that mean plus and minus 3
# standard deviations along each action component, the same offset at every slice:
# `LoopSettings.bootstrap_probes`), each later step one constrained trial,
# executed closed loop (the default, section 6): its actions are re-inferred from the
# measured state after every slice. Once a trial has balanced for the whole motion, the
# later constrained trials execute its actions again instead (`LoopSettings.keep_balanced`,
# on by default: a balanced action sequence balances again under other sensor-noise seeds,
# where a re-inference moves it out of the narrow set of sequences that balance;
# BENCHMARKS.md, section imitation).

# %%
config = ImitationConfig(trials=TrialSettings(bootstrap=BOOTSTRAP, constrained=CONSTRAINED, workers=0 if CI else None),
                         forward_model=ForwardModelSettings(gp_iterations=8 if CI else 60),
                         noise=motion_preset("squat"))
state = imitation_init(demo.repetitions, config, seed=SEED)
replay = kinematic_replay(state)
print(f"kinematic replay: balanced {replay.balance_duration} of {state.motion_length} steps "
      f"({replay.fall_cause or 'no fall'})")
t0 = time.perf_counter()
while len(state.trials) < BOOTSTRAP + CONSTRAINED:
    state, records = imitation_step(state)
    for r in records:
        print(f"trial {r.index:2d} {r.phase:11s} balanced {r.balance_duration:2d}/{state.motion_length}  "
              f"sum log P(b|d) {r.balance_loglik:8.1f}  RMS joint error {r.rms_joint_error:.3f} rad  "
              + (f"executes trial {r.kept_from}'s actions again" if r.kept_from is not None else
                 f"inference {r.inference_seconds:.1f} s, {r.replans} re-inferences"))
print(f"{len(state.data)} transitions in the data set, {time.perf_counter() - t0:.0f} s")

# %% [markdown]
# ## 3. The DBN of the last constrained trial
#
# One gtsam graph: per slice a human-kinematics factor, a smoothness factor, a forward-model
# factor and a balance prior, plus the start state's kinematics and sensors.

# %%
dbn = build_imitation_graph(state.space, state.slice_motion, config.noise, forward=state.models.forward,
                            backward_state=state.models.backward_state,
                            backward_action=state.models.backward_action, start_joints=state.start_joints,
                            start_dynamics=state.start_state[4:], balance=True)
print(dbn.factor_counts, "->", dbn.graph.size(), "factors over", len(dbn.actions) + len(dbn.states), "variables")

# %% [markdown]
# ### NBP: does the balance evidence move the action beliefs?
#
# The paper's inference is NBP (Sec. V). With the forward GP's lambda-messages to `a_t`
# (`action_message="forward"`), the balance evidence on `d_{t+1}` reaches `B(a_t)`; with the
# paper's backward action GP `P(a_t | s_t, s_{t+1})` (`"backward"`) its messages are much
# broader than the human-kinematics evidence and the beliefs barely move. Shift of each
# belief's argmax with vs without the balance evidence, in units of the belief sd:

# %%
from gpfactors.inference import nbp

P = 30 if CI else 100
shifts = {}
for message in ("forward", "backward"):
    modes = {}
    for balance in (False, True):
        g = build_imitation_graph(state.space, state.slice_motion, config.noise, forward=state.models.forward,
                                  backward_state=state.models.backward_state,
                                  backward_action=state.models.backward_action, start_joints=state.start_joints,
                                  start_dynamics=state.start_state[4:], balance=balance, action_message=message,
                                  message_tempering=config.nbp.tempering)
        b = nbp(g.graph, g.initial, n_particles=P, iterations=1, seed=0, ordering=g.ordering)
        if message == "forward" and balance:
            forward_beliefs = [b[k] for k in g.actions]
        modes[balance] = (np.stack([b[k].mode() for k in g.actions]),
                          np.stack([np.sqrt(np.diag(b[k].covariance())) for k in g.actions]))
    shifts[message] = np.max(np.abs(modes[True][0] - modes[False][0]) / modes[False][1], axis=1)
    print(f"{message:8s} messages: argmax shift per slice (belief sd): median {np.median(shifts[message]):.2f}, "
          f"max {shifts[message].max():.2f}")
fig, ax = plt.subplots(figsize=(7, 2.8))
for message, c in (("forward", "tab:blue"), ("backward", "tab:gray")):
    ax.plot(shifts[message], "o-", color=c, label=f"{message} lambda-messages")
ax.set_xlabel("slice t"); ax.set_ylabel("argmax shift (sd)"); ax.legend(fontsize=8); ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# ### NBP: the per-slice argmaxes or the most probable sequence?
#
# Each marginal's mode `argmax B(a_t)` is chosen on its own, against the state beliefs that
# the neighbouring (unsteered) actions imply, so the modes need not form a coherent
# balancing motion. `select_action_sequence` reads "argmax B" as the most probable
# *sequence*: max-product over the beliefs' particle sets (plus the best executed plan so
# far), scored by the DBN's factors -- human kinematics, smoothness and the balance evidence
# on the forward GP's rollout along the path (`NBPSettings(selection="sequence")`). Predicted
# balance (Eq. 3 summed over the slices, on the GP's mean rollout) of each choice:

# %%
from gpfactors.models.imitation.sequence_selection import select_action_sequence

best_plan = max(range(len(state.trials)), key=lambda i: (state.trials[i].balance_duration,
                                                         state.trials[i].balance_loglik))
sel = select_action_sequence(state, forward_beliefs, n=P, anchors=[state.actions[best_plan]], rounds=3,
                             rng=np.random.default_rng(0))
choices = {"argmax of each marginal": np.stack([b.mode() for b in forward_beliefs]),
           "most probable sequence": sel.actions, f"best executed plan (trial {best_plan + 1})": state.actions[best_plan]}
fig, ax = plt.subplots(figsize=(7, 2.8))
for name, acts in choices.items():
    roll = state.models.rollout(state.start_state, acts)
    pred = balance_loglik(roll[:, 4:], config.noise.balance, state.n_slices)
    print(f"{name:32s} predicted sum log P(b|d) {pred:8.1f}   RMS to the kinematic posterior mean "
          f"{np.sqrt(np.mean((acts - state.prior_mean) ** 2)):.3f}")
    ax.plot(roll[1:, 5], "o-", ms=3, label=name)
ax.axhline(0, color="k", lw=0.6)
ax.set_xlabel("slice t"); ax.set_ylabel("predicted g_y (rad/s)"); ax.legend(fontsize=7); ax.grid(alpha=0.3)
plt.show()

# %% [markdown]
# ## 4. Figs. 4 and 5: balance duration and balance log-likelihood per trial
#
# Bootstrap trials red, constrained trials blue.

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
for phase, colour in (("bootstrap", "tab:red"), ("constrained", "tab:blue")):
    tr = [t for t in state.trials if t.phase == phase]
    axes[0].plot([t.index for t in tr], [t.balance_duration for t in tr], "o-", color=colour, label=phase)
    axes[1].plot([t.index for t in tr], [t.balance_loglik for t in tr], "o-", color=colour, label=phase)
axes[0].axhline(state.motion_length, color="k", ls=":", lw=0.8, label="motion length")
axes[0].axhline(replay.balance_duration, color="gray", ls="--", lw=0.8, label="kinematic replay")
axes[0].set_ylabel("balanced steps"); axes[1].set_ylabel("sum_t log P(b_t | d_t)")
for ax in axes:
    ax.set_xlabel("trial"); ax.grid(alpha=0.3); ax.legend(fontsize=8)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 5. The inferred motion against the human's
#
# The knee and hip angles of the most balanced constrained trial next to the
# demonstration: the imitation trades a little kinematic similarity for balance.

# %%
con = [i for i, t in enumerate(state.trials) if t.phase == "constrained"]
best = max(con, key=lambda i: (state.trials[i].balance_duration, -state.trials[i].rms_joint_error))
fig, ax = plt.subplots(figsize=(7, 3))
for j, c in (("right_hip_y", "tab:green"), ("right_knee", "tab:purple"), ("right_ankle_y", "tab:orange")):
    i = JOINT_NAMES.index(j)
    ax.plot(np.degrees(state.motion[:, i]), color=c, ls="--", label=f"{j} (human)")
    ax.plot(np.degrees(state.targets[best][:, i]), color=c, label=f"{j} (inferred)")
ax.set_xlabel("control step"); ax.set_ylabel("deg"); ax.legend(fontsize=7, ncol=2)
ax.set_title(f"trial {state.trials[best].index}: balanced {state.trials[best].balance_duration}/{state.motion_length}")
plt.show()

# %% [markdown]
# ## 6. Open vs closed loop
#
# The loop above ran closed loop (`LoopSettings(mode="closed")`, the default): during a
# constrained trial, after every slice the measured state (joint angles, gyro, foot
# pressures) conditions the DBN of the remaining slices and their actions are inferred
# again, warm-started from the current plan (`gpfactors.control.closed_loop`). The paper
# plans once and executes open loop (`mode="open"`). Here, on the loop's final models, the
# same plans are executed both ways: the plan inferred from the start state (as a
# constrained trial's) for a few sensor-noise seeds. Small settings keep this section to a
# few seconds per trial; `python benchmarks/imitation.py` gives the figures over whole
# loops (BENCHMARKS.md, section imitation).

# %%
from gpfactors.control.closed_loop import push_schedule, push_test, run_closed_loop
from gpfactors.models.imitation.planning import infer_actions

plan, _, _ = infer_actions(state, np.random.default_rng(0))
N_RUNS = 2 if CI else 4
runs = {mode: [run_closed_loop(state, plan, 100 + i, closed=(mode == "closed")) for i in range(N_RUNS)]
        for mode in ("open", "closed")}
for mode, rs in runs.items():
    print(f"{mode:6s} loop: balanced {[r.result.balance_duration for r in rs]} of {state.motion_length} steps; "
          f"re-inferences per trial {[r.replans for r in rs]}")
times = [s for r in runs["closed"] for s in r.replan_seconds]
if times:
    print(f"median re-inference {np.median(times):.3f} s (a slice lasts {config.stride / 30:.3f} s)")

# %% [markdown]
# ### Pushed trials
#
# The final motion under the fixed push set of `push_schedule` (one push per trial, held
# for one control step, forward / backward / left / right in turn), executed open loop
# (its joint targets) and closed loop (its actions re-inferred after the push).

# %%
N_PUSHES = 2 if CI else 4
k = max(range(len(state.trials)), key=lambda i: (state.trials[i].balance_duration, -state.trials[i].rms_joint_error))
pt = push_test(state, state.actions[k], state.targets[k], N_PUSHES)
for p, o, c in zip(pt["schedule"], pt["open_loop_durations"], pt["closed_loop_durations"]):
    print(f"push at step {p['step']:2d}, force {np.round(p['force'], 0)} N: balanced open {o:2d}, closed {c:2d}")
print(f"balanced for the whole motion: open loop {pt['open_loop_balanced']}, closed loop "
      f"{pt['closed_loop_balanced']} of {pt['pushes']}")

# %% [markdown]
# ### Joint tracking against the human motion
#
# The measured knee angle of one open-loop and one closed-loop trial of the same plan
# against the human's (until a fall, if any).

# %%
fig, ax = plt.subplots(figsize=(7, 3))
i = JOINT_NAMES.index("right_knee")
ax.plot(np.degrees(state.motion[:, i]), "k--", label="human")
for mode, colour in (("open", "tab:red"), ("closed", "tab:blue")):
    q = runs[mode][0].result.q
    ax.plot(np.arange(1, len(q)), np.degrees(q[1:, i]), color=colour, label=f"{mode} loop (measured)")
ax.set_xlabel("control step"); ax.set_ylabel("right knee (deg)"); ax.legend(fontsize=8); ax.grid(alpha=0.3)
plt.show()
