"""The forward model's slice-dependent parts: the phase input and the time-varying local linear mean."""

import numpy as np
import pytest

from gpfactors.models.imitation.forward_models import ForwardModels, k_slice_errors
from gpfactors.models.imitation.local_linear import LinearMeanPredictor, TimeVaryingLinear
from gpfactors.models.imitation.predictors import FixedInputPredictor
from gpfactors.models.imitation.records import TransitionData

T = 12


def _phase_data(seed=0, n_trials=10):
    """Trials of T slices whose d dynamics flip sign over the motion: ``d_{t+1} = 0.5 d_t +
    cos(2 pi t / T) a_t[0]`` (the state does not tell the phase: the actions are iid), the
    kinematics track the command (``k_{t+1} = a_t``); small noise."""
    rng = np.random.default_rng(seed)
    data = TransitionData.empty(10, 4)
    for tr in range(1, n_trials + 1):
        s = np.zeros(10)
        S, A, S1 = [], [], []
        for t in range(T):
            a = 0.7 * rng.standard_normal(4)
            nxt = np.empty(10)
            nxt[:4] = a
            nxt[4:] = 0.5 * s[4:] + np.cos(2 * np.pi * t / T) * a[0] + 0.01 * rng.standard_normal(6)
            S.append(s), A.append(a), S1.append(nxt)
            s = nxt
        data = data.add(np.array(S), np.array(A), np.array(S1), trial=tr)
    return data


@pytest.fixture(scope="module")
def fitted():
    data = _phase_data()
    train = data.subset(np.nonzero(data.trial <= 8)[0])
    models = {name: ForwardModels.fit(train, 4, None, True, 40, n_slices=T, **kw)
              for name, kw in (("plain", {}), ("phase", {"phase": True}),
                               ("local", {"local_linear": (1.0, 1.0)}))}
    return data, models


def test_phase_and_local_linear_predict_slice_dependent_dynamics_better(fitted):
    """Held-out trials 9-10: both slice-aware models' k-slice errors are at most 0.6x the
    plain GP's (which cannot tell the phase from the state) for k = 1 and 5."""
    data, models = fitted
    err = {name: k_slice_errors(m, data, [9, 10], ks=(1, 5)) for name, m in models.items()}
    for name in ("phase", "local"):
        for k in ("1", "5"):
            assert err[name][k] < 0.6 * err["plain"][k], (name, k, err)


def test_slice_predictors_agree_with_the_vectorised_prediction(fitted):
    data, models = fitted
    S, A = data.S[:5], data.A[:5]
    for name, m in models.items():
        for t in (0, 3, T - 1):
            fwd, bs, ba = m.at(t)
            assert (fwd.input_dim, bs.input_dim, ba.input_dim) == (14, 14, 20)
            mean, var = fwd.mean_var(np.hstack([S, A]))
            m2, v2 = m.predict(S, A, t)
            np.testing.assert_allclose(mean, m2, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(var, v2, rtol=1e-12, atol=1e-12)
        roll = m.rollout(S[0], A[:4], start=2)
        np.testing.assert_allclose(roll[1], m.predict(S[:1], A[:1], 2)[0][0], rtol=1e-12)
    plain = models["plain"]
    assert plain.at(4)[0] is plain.forward           # nothing slice-dependent: the predictors themselves


class _Smooth:
    """A smooth predictor with exact Jacobians: ``mean = tanh(Z W)``, ``var = exp(Z V)``."""

    def __init__(self, q, n, seed=0):
        rng = np.random.default_rng(seed)
        self.W, self.V = 0.3 * rng.standard_normal((q, n)), 0.1 * rng.standard_normal((q, n))
        self.input_dim, self.output_dim = q, n

    def mean_var(self, Z):
        return np.tanh(Z @ self.W), np.exp(Z @ self.V)

    def mean_var_jacobian(self, Z):
        m, v = self.mean_var(Z)
        return m, v, (1 - m**2)[:, :, None] * self.W.T[None], v[:, :, None] * self.V.T[None]


def _check_jacobian(pred, Z, eps=1e-6, tol=1e-7):
    mean, var, dmean, dvar = pred.mean_var_jacobian(Z)
    m0, v0 = pred.mean_var(Z)
    np.testing.assert_allclose(mean, m0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(var, v0, rtol=1e-12, atol=1e-12)
    assert dmean.shape == dvar.shape == (Z.shape[0], pred.output_dim, pred.input_dim)
    for j in range(Z.shape[1]):
        dz = np.zeros_like(Z)
        dz[:, j] = eps
        mp, vp = pred.mean_var(Z + dz)
        mm, vm = pred.mean_var(Z - dz)
        np.testing.assert_allclose(dmean[:, :, j], (mp - mm) / (2 * eps), atol=tol)
        np.testing.assert_allclose(dvar[:, :, j], (vp - vm) / (2 * eps), atol=tol)


def test_slice_predictor_jacobians_match_finite_differences(fitted):
    """The wrappers of ``at(t)`` (phase fixed, local linear mean added) keep exact Jacobians."""
    data, models = fitted
    Z = np.hstack([data.S[:4], data.A[:4]])
    raw = _Smooth(15, 10)
    _check_jacobian(FixedInputPredictor(raw, [0.25]), Z)
    tv = models["local"].local_linear
    _check_jacobian(tv.predictor(5, _Smooth(14, 10, seed=1)), Z)
    _check_jacobian(tv.predictor(5, FixedInputPredictor(raw, [0.25])), Z)
    # and the fitted models' slice predictors carry the GP's own Jacobians through
    fwd = models["local"].at(5)[0]
    _, _, dm, _ = fwd.mean_var_jacobian(Z)
    _, _, dr, _ = models["local"].forward.mean_var_jacobian(Z)
    idx = np.arange(4)
    expect = dr + tv.M[5].T[None]
    expect[:, idx, idx] += 1.0
    np.testing.assert_allclose(dm, expect, rtol=1e-12, atol=1e-12)


def test_fixed_input_and_linear_mean_predictors_check_their_arguments(fitted):
    _, models = fitted
    raw = models["phase"].forward                     # input 14 + the phase
    assert raw.input_dim == 15
    with pytest.raises(ValueError, match="fixed"):
        FixedInputPredictor(raw, [np.nan])
    with pytest.raises(ValueError, match="fixed"):
        FixedInputPredictor(raw, np.zeros(15))
    with pytest.raises(ValueError, match="Z"):
        FixedInputPredictor(raw, [0.5]).mean_var(np.zeros((2, 15)))
    with pytest.raises(ValueError, match="M, b"):
        LinearMeanPredictor(models["plain"].forward, np.zeros((14, 3)), np.zeros(10), 4)
    with pytest.raises(ValueError, match="phase_slices"):
        models["plain"].phase(3)


def test_time_varying_linear_recovers_a_linear_system_and_checks_its_arguments():
    data = _phase_data(1)
    Z = np.hstack([data.S, data.A])
    tv = TimeVaryingLinear.fit(Z, data.S_next, data.slice_index, T, 0.5, 1e-3, skip=4)
    pred = tv.mean(Z, data.slice_index)
    assert np.sqrt(np.mean((pred - data.S_next) ** 2)) < 0.05      # noise 0.01; narrow weights
    with pytest.raises(ValueError, match="width"):
        TimeVaryingLinear.fit(Z, data.S_next, data.slice_index, T, 0.0, 1.0, skip=4)
    with pytest.raises(ValueError, match="ridge"):
        TimeVaryingLinear.fit(Z, data.S_next, data.slice_index, T, 1.0, np.nan, skip=4)
    with pytest.raises(ValueError, match="n_slices"):
        TimeVaryingLinear.fit(Z, data.S_next, data.slice_index, 0, 1.0, 1.0, skip=4)
    with pytest.raises(ValueError, match="Z, Y, slices"):
        TimeVaryingLinear.fit(Z, data.S_next[:3], data.slice_index, T, 1.0, 1.0, skip=4)
    with pytest.raises(ValueError, match="n_slices"):
        ForwardModels.fit(data, 4, None, False, 0, phase=True)
    with pytest.raises(ValueError, match="local_linear"):
        ForwardModels.fit(data, 4, None, False, 0, n_slices=T, local_linear=(1.0,))


def test_transition_data_keeps_the_slice_index():
    data = _phase_data(2, n_trials=2)
    np.testing.assert_array_equal(data.slice_index, np.tile(np.arange(T), 2))
    sub = data.subset(np.array([3, 13, 20]))
    np.testing.assert_array_equal(sub.slice_index, [3, 1, 8])
    rebuilt = TransitionData(data.S, data.A, data.S_next, data.trial)     # default: in order per trial
    np.testing.assert_array_equal(rebuilt.slice_index, data.slice_index)
    with pytest.raises(ValueError, match="slice_index"):
        TransitionData(data.S, data.A, data.S_next, data.trial, np.zeros(3))
