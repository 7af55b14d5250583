"""The imitation loop's GP forward / backward models and its trial records (no world)."""

from types import SimpleNamespace

import numpy as np
import pytest

from gpfactors.models.imitation.action_space import ActionSpace
from gpfactors.models.imitation.forward_models import ForwardModels
from gpfactors.models.imitation.records import (TransitionData, balance_loglik, training_subset, trial_states,
                                                trial_transitions)


def _data(seed=0, n=40):
    rng = np.random.default_rng(seed)
    S, A = rng.standard_normal((n, 10)), rng.standard_normal((n, 4))
    S1 = S + 0.1 * np.hstack([A, np.tanh(S[:, 4:])])
    return TransitionData.empty(10, 4).add(S, A, S1, trial=1)


def test_forward_models_shapes_and_separate_dynamics_gps():
    data = _data()
    S, A = data.S, data.A
    for separate, parts in ((False, 2), (True, 7)):
        m = ForwardModels.fit(data, 4, None, True, 5, separate_dynamics=separate)
        assert len(m.forward.parts) == parts
        mean, var = m.forward.mean_var(np.hstack([S, A])[:3])
        assert mean.shape == (3, 10) and np.all(var > 0)
        assert m.backward_state.output_dim == 10 and m.backward_action.output_dim == 4
        roll = m.rollout(S[0], A[:5])
        assert roll.shape == (6, 10)
        np.testing.assert_allclose(roll[1], m.forward.mean_var(np.concatenate([S[0], A[0]])[None])[0][0])


def _hyperparameters(gp) -> np.ndarray:
    """Every numeric entry of a GP's state but its data, flattened."""
    def leaves(x):
        if isinstance(x, dict):
            return [v for k in sorted(x) if k not in ("X", "Y") for v in leaves(x[k])]
        if isinstance(x, (np.ndarray, float, int)) and not isinstance(x, bool):
            return [np.ravel(np.asarray(x, dtype=np.float64))]
        return []
    return np.concatenate(leaves(gp.to_state()))


def test_a_refit_without_optimisation_keeps_the_hyperparameters():
    data = _data()
    first = ForwardModels.fit(data, 4, None, True, 5)
    extra = _data(1, 10)
    more = data.add(extra.S, extra.A, extra.S_next, trial=2)
    kept = ForwardModels.fit(more, 4, first, False, 5)
    refit = ForwardModels.fit(more, 4, first, True, 5)
    for name, gp in kept.gps.items():
        assert gp.to_state()["X"].shape[0] == 50
        np.testing.assert_array_equal(_hyperparameters(gp), _hyperparameters(first.gps[name]))
        assert not np.array_equal(_hyperparameters(refit.gps[name]), _hyperparameters(first.gps[name]))


def test_training_subset_keeps_the_latest_trial():
    extra = _data(2, 12)
    data = _data(n=30).add(extra.S, extra.A, extra.S_next, trial=2)
    rng = np.random.default_rng(0)
    assert training_subset(data, 100, rng) is data
    sub = training_subset(data, 20, rng)
    assert len(sub) == 20 and np.sum(sub.trial == 2) == 12
    # the kept tuples are rows of data, in their original order
    rows = [int(np.nonzero(np.all(data.S == s, axis=1))[0][0]) for s in sub.S]
    assert rows == sorted(rows) and len(set(rows)) == 20


def test_trial_transitions_stop_after_the_fall():
    rng = np.random.default_rng(0)
    space = ActionSpace.fit([rng.standard_normal((30, 21))], 4)
    q, d = rng.standard_normal((13, 21)), rng.standard_normal((13, 6))
    states = trial_states(space, q, d, 3)
    assert states.shape == (5, 10)
    np.testing.assert_allclose(states[:, :4], space.encode(q[::3]))
    avg = trial_states(space, q, d, 3, average=True)
    np.testing.assert_allclose(avg[1, 4:], d[1:4].mean(0))
    actions = rng.standard_normal((4, 4))
    S, A, S1 = trial_transitions(space, SimpleNamespace(q=q, d=d, fall_step=None), actions, 3)
    assert S.shape == (4, 10) and np.array_equal(S1, states[1:])
    # a fall during control step 4 (row 5 the first fallen one): transitions ending at row <= 5
    S, A, S1 = trial_transitions(space, SimpleNamespace(q=q[:6], d=d[:6], fall_step=4), actions, 3)
    assert S.shape == (1, 10) and np.array_equal(A, actions[:1])


def test_balance_loglik_holds_the_last_row_after_a_fall():
    sig = np.array([0.5, 0.5, 0.25, np.inf, 0.25, 0.25])
    d = np.zeros((3, 6))
    d[2] = 0.1
    full = np.vstack([d, np.repeat(d[-1:], 3, axis=0)])
    assert balance_loglik(d, sig, 5) == pytest.approx(balance_loglik(full, sig, 5))
    used = sig[np.isfinite(sig)]
    z = 0.1 / used
    expect = np.sum(-np.log(used) - 0.5 * np.log(2 * np.pi)) * 5 - 4 * np.sum(0.5 * z * z)
    assert balance_loglik(d, sig, 5) == pytest.approx(expect)


def _chain(seed, n, trial, offset=0.0):
    """One trial's chained tuples s_{j+1} = f(s_j, a_j) (+ offset on the d part)."""
    rng = np.random.default_rng(seed)
    A = 0.5 * rng.standard_normal((n, 4))
    S = [0.3 * rng.standard_normal(10)]
    for a in A:
        s = S[-1]
        S.append(s + 0.1 * np.concatenate([a, np.tanh(s[4:])]) + np.r_[np.zeros(4), np.full(6, offset)])
    S = np.stack(S)
    return S[:-1], A, S[1:], trial


def test_k_slice_errors_roll_out_held_out_trials():
    from gpfactors.models.imitation.forward_models import k_slice_errors

    data = TransitionData.empty(10, 4)
    for i in range(6):
        data = data.add(*_chain(i, 12, i + 1))
    data = data.add(*_chain(10, 12, 7))                  # like the training trials
    data = data.add(*_chain(11, 12, 8, offset=0.3))       # another system: its d drifts by 0.3 per slice
    train = data.subset(np.nonzero(data.trial <= 6)[0])
    m = ForwardModels.fit(train, 4, None, True, 20)
    good = k_slice_errors(m, data, [7])
    bad = k_slice_errors(m, data, [8])
    assert set(good) == {"1", "5", "10"} and all(v is not None for v in good.values())
    # (measured: good 0.06 / 0.38 / 1.0, bad 0.41 / 2.1 / 3.3)
    assert good["1"] < 0.15 and all(bad[k] > 3 * good[k] for k in good)
    assert bad["1"] < bad["5"] < bad["10"]             # the drift accumulates over the rollout
    # the 1-slice error is the RMS of the one-step mean prediction over all components
    idx = np.nonzero(data.trial == 7)[0]
    mu, _ = m.forward.mean_var(np.hstack([data.S[idx], data.A[idx]]))
    assert good["1"] == pytest.approx(float(np.sqrt(np.mean((mu - data.S_next[idx]) ** 2))))
    assert k_slice_errors(m, data, [7], ks=(13,)) == {"13": None}
    with pytest.raises(ValueError, match="ks"):
        k_slice_errors(m, data, [7], ks=(0,))


def test_a_gp_whose_kernel_matrix_is_not_positive_definite_gets_its_noise_raised_and_reported(monkeypatch):
    """Near-duplicate inputs (trials that execute the same actions again) with a noise
    variance fitted close to 0: the predictor's Cholesky fails, so ``_predictor`` raises the
    noise variance tenfold until it succeeds and reports it; NumericalError past 1."""
    from gpfactors.errors import NumericalError
    from gpfactors.models.gp.kernels import RBFKernel
    from gpfactors.models.gp.regression import GPRegression
    from gpfactors.models.imitation.forward_models import MAX_RAISED_NOISE, _predictor

    rng = np.random.default_rng(0)
    X = rng.standard_normal((30, 2))
    Y = np.sin(X[:, :1])
    real = GPRegression.predictor
    threshold = {"noise": 1e-3}

    def cholesky_fails_below_threshold(self):
        # stands in for the round-off that makes a near-singular kernel matrix indefinite
        if float(self.noise_var.detach()) < threshold["noise"]:
            raise NumericalError(f"{self.name}: kernel matrix (30x30) is not positive definite")
        return real(self)

    monkeypatch.setattr(GPRegression, "predictor", cholesky_fails_below_threshold)
    gp = GPRegression(X, Y, RBFKernel(2, lengthscale=np.ones(2)), noise_var=1e-6, name="backward_k")
    failures = []
    pred = _predictor(gp, failures)
    noise = float(gp.noise_var.detach())
    assert 1e-3 <= noise < 1.1e-2
    assert len(failures) == 1 and failures[0].startswith("backward_k: noise variance raised from 1e-06 to 0.01")
    assert "not positive definite" in failures[0]
    ref = real(gp)  # the real predictor at the raised noise
    Z = rng.standard_normal((5, 2))
    np.testing.assert_allclose(pred.mean_var(Z)[0], ref.mean_var(Z)[0], rtol=1e-12)
    # a GP that is fine keeps its noise and reports nothing
    ok = GPRegression(X, Y, RBFKernel(2, lengthscale=np.ones(2)), noise_var=0.05, name="forward_d")
    _predictor(ok, failures)
    assert len(failures) == 1 and abs(float(ok.noise_var.detach()) - 0.05) < 1e-12
    # where even the largest noise variance does not help: the error, not a silent fit
    threshold["noise"] = 10 * MAX_RAISED_NOISE
    bad = GPRegression(X, Y, RBFKernel(2, lengthscale=np.ones(2)), noise_var=1e-6, name="action")
    with pytest.raises(NumericalError, match="action"):
        _predictor(bad, [])
