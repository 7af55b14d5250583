"""The learning loop of dynamic imitation on a tiny setting (real humanoid trials)."""

from dataclasses import replace

import numpy as np
import pytest
from imitation_setup import TINY, squat_demos

from gpfactors.control.imitation_loop import imitation_init, imitation_step, run_imitation
from gpfactors.models.imitation.config import LoopSettings, SequenceSelection
from gpfactors.models.imitation.dbn import state_key
from gpfactors.models.imitation.planning import infer_actions
from gpfactors.models.imitation.records import balance_loglik, human_motion, slice_targets
from gpfactors.models.imitation.sequence_selection import select_action_sequence



@pytest.fixture(scope="module")
def demos():
    return list(squat_demos())


def _log(result):
    timing = {"inference_seconds", "replan_seconds"}
    return [{k: v for k, v in t.to_dict().items() if k not in timing} for t in result.trials]


@pytest.mark.slow
def test_one_loop_iteration(demos):
    cfg = TINY
    state = imitation_init(demos, cfg, seed=1)
    assert state.n_slices == 8 and state.motion_length == 24
    state, boot = imitation_step(state)
    assert [r.phase for r in boot] == ["bootstrap"] * 3 and [r.index for r in boot] == [1, 2, 3]
    n_boot = len(state.data)
    assert 0 < n_boot <= 3 * 8
    assert state.models is not None and state.start_state.shape == (10,)
    # states are [C^T (theta - mean); d]: k_0 of the data is the standing pose's projection
    np.testing.assert_allclose(state.data.S[0, :4], state.space.encode(state.start_joints), atol=1e-12)
    state, (rec,) = imitation_step(state)
    assert rec.phase == "constrained" and rec.index == 4
    assert len(state.data) > n_boot and rec.data_points == len(state.data)
    assert 0 <= rec.balance_duration <= 24 and np.isfinite(rec.balance_loglik) and rec.rms_joint_error >= 0
    assert rec.inference_seconds > 0
    # the executed targets are the slice actions' postures (interpolated between slices)
    tg = state.targets[-1]
    assert tg.shape == (24, 21)
    np.testing.assert_allclose(tg[2::3], state.space.decode(state.actions[-1]), atol=1e-12)
    # the balance log-likelihood is Eq. 3 with its normaliser, summed over the motion
    d = np.zeros((25, 6))
    sig = np.asarray(cfg.noise.balance)
    assert balance_loglik(d, sig, 24) == pytest.approx(24 * np.sum(-np.log(sig) - 0.5 * np.log(2 * np.pi)))


@pytest.mark.slow
def test_same_seed_same_trial_log(demos):
    a = run_imitation(demos, TINY, seed=5)
    b = run_imitation(demos, TINY, seed=5)
    assert _log(a) == _log(b)
    np.testing.assert_array_equal(a.final_targets, b.final_targets)
    assert a.kinematic_replay_duration == b.kinematic_replay_duration
    c = run_imitation(demos, TINY, seed=6)
    assert _log(c) != _log(a)          # another seed explores differently
    summary = a.to_dict()
    for key in ("trials", "motion_length", "kinematic_replay_duration", "first_full_balance_trial"):
        assert key in summary
    assert summary["motion_length"] == 24


@pytest.mark.parametrize("selection", ["marginal", "sequence"])
def test_other_inferences_run_on_the_dbn(demos, selection):
    cfg = replace(TINY, inference="nbp", nbp=replace(TINY.nbp, iterations=1, selection=selection))
    state = imitation_init(demos, cfg, seed=2)
    state, _ = imitation_step(state)
    state, (rec,) = imitation_step(state)
    assert rec.phase == "constrained" and np.all(np.isfinite(state.actions[-1]))


def test_closed_loop_executes_the_beliefs_mean_first(demos):
    trials = replace(TINY.trials, bootstrap=3)
    loop = replace(TINY.loop, bootstrap_probes=None)      # the other bootstrap trials draws
    mean_first = replace(TINY, trials=trials, loop=replace(loop, bootstrap_mean=True))
    draws_only = replace(TINY, trials=trials, loop=replace(loop, bootstrap_mean=False))
    a, _ = imitation_step(imitation_init(demos, mean_first, seed=4))
    b, _ = imitation_step(imitation_init(demos, draws_only, seed=4))
    np.testing.assert_array_equal(a.actions[0], a.prior_mean)
    assert np.abs(b.actions[0] - b.prior_mean).max() > 1e-3      # a draw
    for x, y in zip(a.actions[1:], b.actions[1:]):               # the other draws are the same
        np.testing.assert_array_equal(x, y)
    # the open loop (the paper's) draws every bootstrap trial
    c, _ = imitation_step(imitation_init(demos, replace(mean_first, loop=replace(mean_first.loop, mode="open")),
                                         seed=4))
    np.testing.assert_array_equal(c.actions[0], b.actions[0])
    with pytest.raises(ValueError, match="bootstrap_mean"):
        replace(TINY.loop, bootstrap_mean=1)


def test_closed_loop_probes_the_beliefs_mean_along_each_component(demos):
    # a 2-D action space: trial 1 the beliefs' mean, trials 2-5 the probes, trial 6 a draw
    plain = replace(TINY, n_components=2, trials=replace(TINY.trials, bootstrap=6),
                    loop=replace(TINY.loop, bootstrap_probes=None))
    probing = replace(plain, loop=replace(plain.loop, bootstrap_probes=2.0))
    assert LoopSettings().bootstrap_probes == 3.0                                # on by default
    a, _ = imitation_step(imitation_init(demos, probing, seed=4))
    b, _ = imitation_step(imitation_init(demos, plain, seed=4))
    np.testing.assert_array_equal(a.actions[0], a.prior_mean)
    for k in range(2):
        plus, minus = a.actions[1 + 2 * k] - a.prior_mean, a.actions[2 + 2 * k] - a.prior_mean
        assert np.all(plus[:, k] > 0.0) and np.ptp(plus[:, k]) < 1e-12      # the same offset at every slice
        np.testing.assert_allclose(np.delete(plus, k, axis=1), 0.0, atol=1e-15)
        np.testing.assert_allclose(minus, -plus, atol=1e-15)
        assert np.abs(b.actions[1 + 2 * k] - a.actions[1 + 2 * k]).max() > 1e-3   # without probes: draws
    np.testing.assert_array_equal(a.actions[5], b.actions[5])                    # the draw after them
    # the open loop (the paper's) draws every bootstrap trial
    c, _ = imitation_step(imitation_init(demos, replace(probing, loop=replace(probing.loop, mode="open")), seed=4))
    assert np.abs(c.actions[0] - c.prior_mean).max() > 1e-3
    for x, y in zip(c.actions[1:], b.actions[1:]):
        np.testing.assert_array_equal(x, y)
    for bad in (0, -1.0, True, "2"):
        with pytest.raises(ValueError, match="bootstrap_probes"):
            replace(TINY.loop, bootstrap_probes=bad)


def test_helpers(demos):
    m = human_motion(demos)
    np.testing.assert_allclose(m, np.mean(demos, axis=0))
    assert human_motion(demos, length=12).shape == (12, 21)
    state = imitation_init(demos, TINY, seed=0)
    tg = slice_targets(state.space, state.prior_mean, state.start_pose, 3)
    assert tg.shape == (24, 21)
    assert state_key(0) != state_key(1)
    with pytest.raises(ValueError, match="config"):
        imitation_init(demos, {"stride": 3})
    with pytest.raises(ValueError, match="demonstrations"):
        imitation_init([d[:5] for d in demos], TINY)


def test_the_old_import_path_still_has_every_name():
    import gpfactors.control.imitation_loop as loop

    for name in loop.__all__:
        assert getattr(loop, name) is not None
    assert loop.select_action_sequence is select_action_sequence and loop.infer_actions is infer_actions


def _dbn_score(state, actions):
    """The DBN score the sequence selection maximises, recomputed term by term: human
    kinematics (Eq. 1), prior on a_0, smoothness (Eq. 5), expected balance (Eq. 3) on the
    forward GP's mean rollout (constants dropped)."""
    noise, space = state.config.noise, state.space
    cov_h = noise.human_covariance(space.C.shape[0])
    score = 0.0
    for t, a in enumerate(actions):
        r = state.slice_motion[t] - space.mean - space.C @ a
        score -= 0.5 * np.sum(r * r / cov_h)
    score -= 0.5 * np.sum(actions[0] ** 2) / noise.sigma_a0 ** 2
    score -= 0.5 * np.sum(np.diff(actions, axis=0) ** 2 / noise.action_sigma(actions.shape[1]) ** 2)
    sig = np.asarray(noise.balance)
    s = state.start_state
    for a in actions:
        m, v = state.models.forward.mean_var(np.concatenate([s, a])[None])
        dd, vv = m[0, 4:], v[0, 4:]
        score -= 0.5 * np.sum((dd ** 2 + vv) / sig ** 2)
        s = m[0]
    return score


@pytest.mark.slow
def test_nbp_sequence_selection_beats_the_per_slice_argmaxes(demos):
    from gpfactors.inference import nbp

    cfg = replace(TINY, inference="nbp")
    state = imitation_init(demos, cfg, seed=2)
    state, _ = imitation_step(state)
    _, _, dbn = infer_actions(state, np.random.default_rng(0))
    beliefs = nbp(dbn.graph, dbn.initial, n_particles=20, iterations=1, seed=3, ordering=dbn.ordering)
    bel = [beliefs[k] for k in dbn.actions]
    anchor = state.actions[0]
    for rounds in (1, 3):
        sel = select_action_sequence(state, bel, n=20, anchors=[anchor], rounds=rounds, rng=np.random.default_rng(4))
        T = state.n_slices
        assert sel.actions.shape == (T, 4) and sel.candidates.shape[0] == T
        np.testing.assert_array_equal(sel.actions, sel.candidates[np.arange(T), sel.index])
        # its states are the forward GP's mean rollout, its score the DBN score recomputed here
        np.testing.assert_allclose(sel.states, state.models.rollout(state.start_state, sel.actions), atol=1e-10)
        assert sel.score == pytest.approx(_dbn_score(state, sel.actions), rel=1e-9, abs=1e-9)
        modes = np.stack([b.mode() for b in bel])
        assert sel.score >= _dbn_score(state, modes) - 1e-9
        assert sel.score >= _dbn_score(state, anchor) - 1e-9
    with pytest.raises(ValueError, match="rng"):
        select_action_sequence(state, bel, rounds=2)
    with pytest.raises(ValueError, match="anchors"):
        select_action_sequence(state, bel, anchors=[anchor[:-1]])
    with pytest.raises(ValueError, match="jitter"):
        select_action_sequence(state, bel, jitter=0.0)


@pytest.mark.slow
def test_same_seed_same_trial_log_with_nbp_sequences(demos):
    cfg = replace(TINY, inference="nbp", trials=replace(TINY.trials, constrained=2),
                  sequence=SequenceSelection(rounds=2))
    a = run_imitation(demos, cfg, seed=5)
    b = run_imitation(demos, cfg, seed=5)
    assert _log(a) == _log(b)
    np.testing.assert_array_equal(a.state.actions[-1], b.state.actions[-1])
