"""Closed-loop execution of the imitation loop's trials (real humanoid trials, tiny settings)."""

from dataclasses import replace

import numpy as np
import pytest
from imitation_setup import TINY, squat_demos

from gpfactors.control.closed_loop import (PUSH_IMPULSE, StepwiseTrial, innovation, innovation_threshold,
                                           push_schedule, push_test, run_closed_loop)
from gpfactors.control.imitation_trials import execute, trial_seed
from gpfactors.control.imitation_loop import (choose_final, fit_data, held_out_error, held_out_trials,
                                              imitation_init, imitation_step, kept_trial, run_imitation)
from gpfactors.models.imitation.config import ImitationConfig, LoopSettings
from gpfactors.models.imitation.planning import infer_actions, replan_actions
from gpfactors.models.imitation.records import trial_states
from gpfactors.sim.demonstrations import make_demonstration
from gpfactors.sim.humanoid import CONTROL_DT
from gpfactors.sim.trials import run_trial, shared_world



@pytest.fixture(scope="module")
def demos():
    return list(squat_demos())


@pytest.fixture(scope="module")
def learned(demos):
    """The tiny loop's state after its bootstrap trials (a fitted forward model)."""
    state = imitation_init(demos, TINY, seed=1)
    state, _ = imitation_step(state)
    return state


def test_stepwise_trial_reproduces_run_trial_with_and_without_a_push():
    demo = make_demonstration("squat", seed=0, length=30, n_repetitions=1).repetitions[0]
    for push in (None, (12, np.array([0.0, 400.0, 0.0]))):
        ref = run_trial(demo, seed=4, stop_on_fall=True, push=push)
        trial = StepwiseTrial(shared_world(), 4, 1.0)
        for t, target in enumerate(demo):
            force = push[1] if push is not None and push[0] == t else None
            if trial.step(target, force):
                break
        got = trial.result(len(demo))
        assert got.balance_duration == ref.balance_duration and got.fall_cause == ref.fall_cause
        np.testing.assert_array_equal(got.q, ref.q)
        np.testing.assert_array_equal(got.d, ref.d)
        np.testing.assert_array_equal(got.joint_targets, ref.joint_targets)


def test_push_schedule_is_fixed_and_checked():
    pushes = push_schedule(10, 63)
    assert len(pushes) == 10
    assert [p.step for p in pushes] == sorted(p.step for p in pushes)
    assert pushes[0].step == round(0.2 * 63) and pushes[-1].step == round(0.8 * 63)
    for i, p in enumerate(pushes):
        f = np.asarray(p.force)
        assert np.linalg.norm(f) * CONTROL_DT == pytest.approx(PUSH_IMPULSE)
        assert np.count_nonzero(f) == 1          # forward, backward, left, right in turn
    assert np.sign(pushes[0].force[0]) == 1 and np.sign(pushes[1].force[0]) == -1
    assert push_schedule(1, 40)[0].step == 20 and push_schedule(0, 40) == []
    with pytest.raises(ValueError, match="n:"):
        push_schedule(-1, 63)


def test_loop_settings_are_checked_and_closed_by_default():
    assert ImitationConfig().loop.mode == "closed" and ImitationConfig().loop.replan_every == 1
    assert ImitationConfig().loop.keep_balanced
    with pytest.raises(ValueError, match="mode"):
        LoopSettings(mode="half")
    with pytest.raises(ValueError, match="replan_every"):
        LoopSettings(replan_every=0)
    with pytest.raises(ValueError, match="loop"):
        ImitationConfig(loop="closed")
    for bad in (0.0, 1.0, True, "0.01"):
        with pytest.raises(ValueError, match="replan_gate"):
            LoopSettings(replan_gate=bad)


def test_an_unchanged_plan_executes_the_open_loop_targets(learned):
    """Open (closed=False): the stepwise execution of a plan is run_trial of its slice targets."""
    plan = learned.actions[0]
    run = run_closed_loop(learned, plan, 2, closed=False)
    assert run.replans == 0
    targets, (ref,) = execute(learned, [plan], [2])
    np.testing.assert_allclose(run.targets, targets[0], atol=1e-12)
    assert run.result.balance_duration == ref.balance_duration
    np.testing.assert_array_equal(run.result.d, ref.d)


@pytest.mark.slow
def test_closed_loop_replans_every_k_slices_from_the_measured_state(learned):
    rng = np.random.default_rng(0)
    plan, _, _ = infer_actions(learned, rng)
    run = run_closed_loop(learned, plan, 4, closed=True, rng=rng)
    T = learned.n_slices
    n_done = min(T, run.result.balance_duration // learned.config.stride + 1)
    assert run.replans == n_done - 1 and len(run.replan_seconds) == run.replans
    assert all(s > 0 for s in run.replan_seconds)
    assert run.actions.shape == plan.shape and run.targets.shape == (learned.motion_length, 21)
    # slice t executed the plan of the re-inference at t (the executed slices stay as they were)
    for t in range(1, n_done):
        np.testing.assert_array_equal(run.actions[t], run.plans[t][t])
        np.testing.assert_array_equal(run.plans[t][:t], run.actions[:t])
    # every 2 slices: half the re-inferences
    st2 = replace(learned, config=replace(learned.config, loop=LoopSettings(replan_every=2)))
    run2 = run_closed_loop(st2, plan, 4, closed=True, rng=np.random.default_rng(0))
    n2 = min(T, run2.result.balance_duration // learned.config.stride + 1)
    assert run2.replans == (n2 - 1) // 2


def test_the_replan_gate_re_infers_where_the_measurement_surprises_the_model(learned):
    """replan_gate: the normalized innovation squared of each slice's measured state against
    the forward model's one-step prediction decides whether the slice is re-inferred."""
    from scipy.stats import chi2

    n = learned.models.forward.output_dim
    assert innovation_threshold(0.05, 1) == pytest.approx(1.959964 ** 2, rel=1e-6)
    assert innovation_threshold(1e-3, n) > innovation_threshold(1e-2, n)
    plan = learned.actions[0]
    run = run_closed_loop(learned, plan, 2, closed=False)
    cfg = learned.config
    s = trial_states(learned.space, run.result.q, run.result.d, cfg.stride, cfg.forward_model.average_sensors)
    nis = [innovation(learned.models, s[t - 1], plan[t - 1], t - 1, s[t]) for t in range(1, s.shape[0])]
    mu, var = learned.models.predict(s[:1], plan[:1], 0)
    assert nis[0] == pytest.approx(float(np.sum((s[1] - mu[0]) ** 2 / var[0])), rel=1e-12)
    assert all(v > 0 for v in nis)

    def gated(threshold):
        loop = replace(cfg.loop, replan_gate=float(chi2.sf(threshold, n)))
        return run_closed_loop(replace(learned, config=replace(cfg, loop=loop)), plan, 2, closed=True,
                               rng=np.random.default_rng(0))
    # nothing surprising: the plan is executed as it is, as open loop
    calm = gated(1.01 * max(nis))
    assert calm.replans == 0
    np.testing.assert_array_equal(calm.targets, run.targets)
    np.testing.assert_array_equal(calm.result.d, run.result.d)
    # the first slice above the threshold is the first re-inference; the slices before it
    # execute the plan
    first = int(np.argmax(nis)) + 1
    alarm = gated(0.5 * (max(nis[:first - 1], default=0.0) + nis[first - 1]))
    assert alarm.replans >= 1
    np.testing.assert_array_equal(alarm.actions[:first], plan[:first])
    np.testing.assert_array_equal(alarm.plans[1][:first], plan[:first])
    assert np.abs(alarm.plans[1][first:] - plan[first:]).max() > 0


def test_replan_conditions_on_the_measured_state(learned):
    """The re-inferred actions follow the measured state: a different d_t, other actions."""
    plan = learned.actions[0]
    s = trial_states(learned.space, learned.start_joints[None], learned.start_state[None, 4:], 1)[0]
    a, secs = replan_actions(learned, 3, s, learned.start_joints, plan[2], plan, np.random.default_rng(0))
    np.testing.assert_array_equal(a[:3], plan[:3])
    assert secs > 0 and np.all(np.isfinite(a))
    s2 = s.copy()
    s2[4] += 1.0                    # the torso rolling at 1 rad/s
    b, _ = replan_actions(learned, 3, s2, learned.start_joints, plan[2], plan, np.random.default_rng(0))
    assert np.abs(b[3:] - a[3:]).max() > 1e-4
    with pytest.raises(ValueError, match="t:"):
        replan_actions(learned, 0, s, learned.start_joints, plan[0], plan, np.random.default_rng(0))
    with pytest.raises(ValueError, match="measured_state"):
        replan_actions(learned, 3, s[:5], learned.start_joints, plan[2], plan, np.random.default_rng(0))


def test_held_out_forward_model_error_has_the_pinned_keys(learned):
    err = held_out_error(learned)
    assert set(err) == {"1", "5", "10"}
    assert err["1"] > 0 and err["5"] >= 0
    assert err["10"] is None         # 8 slices: no trial is 10 slices long


@pytest.mark.slow
def test_push_test_counts_both_modes(learned):
    k = int(np.argmax([t.balance_duration for t in learned.trials]))
    out = push_test(learned, learned.actions[k], learned.targets[k], 2)
    assert out["pushes"] == 2 and len(out["schedule"]) == 2
    T = learned.motion_length
    assert out["open_loop_balanced"] == sum(d >= T for d in out["open_loop_durations"])
    assert out["closed_loop_balanced"] == sum(d >= T for d in out["closed_loop_durations"])
    # the open-loop count is run_trial's under the same push
    p = out["schedule"][0]
    ref = run_trial(learned.targets[k], seed=trial_seed(learned.seed, 1000), stop_on_fall=True,
                    push=(p["step"], np.asarray(p["force"])))
    assert ref.balance_duration == out["open_loop_durations"][0]


@pytest.mark.slow
def test_run_imitation_logs_the_replans_and_the_new_keys(demos):
    res = run_imitation(demos, TINY, seed=5, push_test=1)
    summary = res.to_dict()
    assert summary["loop"] == "closed"
    con = [t for t in summary["trials"] if t["phase"] == "constrained"]
    assert all(t["replans"] >= 1 for t in con) and all(t["replans"] == 0 for t in summary["trials"][:3])
    assert all(t["kept_from"] is None for t in summary["trials"])
    assert summary["constrained_full_balances"] == sum(t["balance_duration"] == 24 for t in con)
    assert summary["median_replan_seconds"] > 0
    assert set(summary["forward_model_error"]) == {"1", "5", "10"}
    assert summary["push_test"]["pushes"] == 1
    assert {"open_loop_balanced", "closed_loop_balanced"} <= set(summary["push_test"])
    with pytest.raises(ValueError, match="push_test"):
        run_imitation(demos, TINY, seed=5, push_test=-1)


@pytest.mark.slow
def test_open_loop_is_the_papers_loop(demos):
    """--loop open: no replans, and the constrained trial is the open-loop execution of its plan."""
    cfg = replace(TINY, loop=LoopSettings(mode="open"))
    res = run_imitation(demos, cfg, seed=5)
    con = [t for t in res.trials if t.phase == "constrained"]
    assert res.to_dict()["loop"] == "open" and all(t.replans == 0 and t.kept_from is None for t in con)
    assert res.to_dict()["median_replan_seconds"] is None
    st = res.state
    ref = run_trial(st.targets[-1], seed=trial_seed(5, con[-1].index), stop_on_fall=True)
    assert ref.balance_duration == con[-1].balance_duration


@pytest.mark.slow
def test_a_trial_balanced_for_the_whole_motion_is_executed_again(demos):
    """keep_balanced (the default): after a full-balance trial, a closed-loop constrained
    trial executes the actions of choose_final's trial again, with no inference and no
    re-inference, under its own trial seed."""
    cfg = replace(TINY, trials=replace(TINY.trials, constrained=2), loop=LoopSettings())
    assert cfg.loop.keep_balanced
    state = imitation_init(demos, cfg, seed=5)
    state, _ = imitation_step(state)
    T = state.motion_length
    assert max(t.balance_duration for t in state.trials) == T  # the tiny squat's bootstrap balances
    for _ in range(2):
        k = choose_final(state)
        assert kept_trial(state) == k
        state, (rec,) = imitation_step(state)
        assert rec.kept_from == state.trials[k].index and rec.replans == 0 and rec.inference_seconds == 0.0
        np.testing.assert_array_equal(state.actions[-1], state.actions[k])
        np.testing.assert_array_equal(state.targets[-1], state.targets[k])
        ref = run_trial(state.targets[k], seed=trial_seed(5, rec.index), stop_on_fall=True)
        assert ref.balance_duration == rec.balance_duration
    # the executions again join the data, not the GP fits (they repeat a fitted trajectory)
    kept = [t.index for t in state.trials if t.kept_from is not None]
    assert len(kept) == 2 and np.isin(kept, state.data.trial).all()
    fit = fit_data(state)
    assert not np.isin(fit.trial, kept).any() and len(fit) == np.sum(~np.isin(state.data.trial, kept))
    assert state.models.gps["forward_k"].X.shape[0] == len(fit)    # below max_points: every tuple
    # the held-out forward-model error holds out trials of their own actions, and leaves
    # their executions again out of the fit
    last, copies = held_out_trials(state)
    assert last == [3] and all(state.trials[i - 1].kept_from is None for i in last)
    assert copies == [t.index for t in state.trials if t.kept_from == 3]
    err = held_out_error(state)
    assert set(err) == {"1", "5", "10"} and err["1"] > 0
    # nothing to keep before a trial has balanced for the whole motion, nor with the setting off
    short = replace(state, trials=[replace(t, balance_duration=T - 1) for t in state.trials])
    assert kept_trial(short) is None
    assert kept_trial(replace(state, config=replace(cfg, loop=LoopSettings(keep_balanced=False)))) is None
    assert kept_trial(replace(state, config=replace(cfg, loop=LoopSettings(mode="open")))) is None
    with pytest.raises(ValueError, match="keep_balanced"):
        LoopSettings(keep_balanced="yes")


def test_the_remaining_slices_dbn_ties_a0_to_the_action_executed_last(demos):
    from gpfactors.models.imitation.action_space import ActionSpace
    from gpfactors.models.imitation.dbn import ImitationNoise, build_imitation_graph

    space = ActionSpace.fit(demos, 4)
    m = np.mean(demos, axis=0)[2::3][:4]
    prev = np.array([0.3, -0.2, 0.1, 0.0])
    a = build_imitation_graph(space, m, previous_action=prev)
    b = build_imitation_graph(space, m)
    assert a.factor_counts == b.factor_counts
    # the prior on a_0 is N(prev, sigma_a^2) instead of the broad N(0, sigma_a0^2)
    import gtsam

    def err(dbn, a0):
        v = gtsam.Values(dbn.initial)
        v.update(dbn.actions[0], a0)
        return dbn.graph.error(v)

    da = err(a, prev + [0.1, 0, 0, 0]) - err(a, prev)
    db = err(b, prev + [0.1, 0, 0, 0]) - err(b, prev)
    noise = ImitationNoise()
    broad = 0.5 * (0.4 ** 2 - 0.3 ** 2) / noise.sigma_a0 ** 2
    assert da - db == pytest.approx(0.5 * (0.1 / noise.sigma_a) ** 2 - broad, rel=1e-9)
    with pytest.raises(ValueError, match="previous_action"):
        build_imitation_graph(space, m, previous_action=np.zeros(3))


def test_a_loop_with_the_phase_input_and_the_local_linear_mean_replans(demos):
    """Both slice-dependent forward-model settings through a closed-loop constrained trial:
    the DBN of the remaining slices gets slice t's predictors, the replans are finite."""
    fm = replace(TINY.forward_model, phase_input=True, local_linear_width=2.0)
    state = imitation_init(demos, replace(TINY, forward_model=fm), seed=1)
    state, _ = imitation_step(state)
    assert state.models.phase_slices == state.n_slices and state.models.local_linear is not None
    assert state.models.local_linear.n_slices == state.n_slices
    state, (rec,) = imitation_step(state)
    assert rec.phase == "constrained" and rec.replans >= 1 and np.all(np.isfinite(state.actions[-1]))
    err = held_out_error(state)
    assert err["1"] > 0 and err["10"] is None


def test_the_dynamics_factors_share_one_predictor_with_and_without_the_phase_input(learned, demos):
    """The DBN gives every slice's dynamics factor the same predictor object, so that the
    factors stack into one batched GP call; with the phase input each factor holds its
    slice's phase as the GP's fixed last input (``control``), and the graph's error is the
    one of per-slice predictors with the phase fixed (``ForwardModels.at``)."""
    from gpfactors.factors import ImitationDynamicsFactor
    from gpfactors.factors.base import stack_factors
    from gpfactors.models.imitation.dbn import ScaledVariancePredictor, build_imitation_graph
    from gpfactors.models.imitation.planning import constrained_dbn

    def dynamics(dbn):
        return [f for f in (dbn.graph.at(i) for i in range(dbn.graph.size())) if isinstance(f, ImitationDynamicsFactor)]

    shared = [f.predictor for f in dynamics(constrained_dbn(learned, learned.actions[0]))]
    assert len(shared) == learned.n_slices and all(p is shared[0] for p in shared)
    fm = replace(learned.config.forward_model, phase_input=True)
    state = imitation_init(demos, replace(learned.config, forward_model=fm), seed=1)
    state, _ = imitation_step(state)
    dbn = constrained_dbn(state, state.actions[0])
    fs = dynamics(dbn)
    T = state.n_slices
    assert len(fs) == T and all(f.predictor is fs[0].predictor for f in fs)
    np.testing.assert_allclose([f.control[0] for f in fs], np.arange(T) / state.models.phase_slices, rtol=0, atol=0)
    stacks, rest = stack_factors(fs)
    assert len(stacks) == 1 and not rest
    cfg, models = state.config, state.models
    per = [models.at(t) for t in range(T)]
    ref = build_imitation_graph(state.space, state.slice_motion, cfg.noise,
                                forward=[ScaledVariancePredictor(p[0], cfg.map.variance_scale) for p in per],
                                backward_state=[p[1] for p in per], backward_action=[p[2] for p in per],
                                start_joints=state.start_joints, start_dynamics=state.start_state[cfg.n_components:],
                                balance=True, initial_actions=state.actions[0],
                                initial_states=models.rollout(state.start_state, state.actions[0]))
    assert dbn.graph.error(dbn.initial) == pytest.approx(ref.graph.error(dbn.initial), rel=1e-12)
