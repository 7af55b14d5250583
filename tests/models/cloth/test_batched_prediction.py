"""Batched prediction: ``step`` on a batch and ``rollout_batch`` equal the per-row ``step`` and
``rollout`` for CGPDM, MoCGPDM (stacked and per-expert paths) and the linear_latent baseline;
shapes, bad input and non-finite states."""

import numpy as np
import pytest
from pendulum_data import driven_pendulum

from gpfactors.errors import NumericalError
from gpfactors.models.cloth.baselines import LinearLatent
from gpfactors.models.cloth.cgpdm import CGPDM
from gpfactors.models.cloth.mixture_predictor import MixtureGPPredictor
from gpfactors.models.cloth.mocgpdm import MoCGPDM


def swing_data(n_traj=3, T=16, D=9, seed=0):
    """A driven, damped pendulum seen through a fixed map in D = 9 dimensions; controls
    (T, 2): the drive and its square (both kept by the control reduction)."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((3, D))
    out = []
    for _ in range(n_traj):
        u, Y = driven_pendulum(rng, A, T)
        Y = Y + 0.01 * rng.standard_normal((T, D))
        out.append((Y, np.stack([u, u * u], 1)))
    return out


@pytest.fixture(scope="module")
def models(one_thread):
    data = swing_data()
    with one_thread():
        cg = CGPDM(latent_dim=2)
        cg.fit(data, adam_steps=30, lbfgs_steps=10)
        moe = MoCGPDM(latent_dim=2, max_map_points=20, max_dyn_points=20, dyn_segment_length=4, seed=3,
                      min_gate=0.05)
        moe.fit(data, loops=1, adam_steps=10, gating_steps=5)
    lin = LinearLatent(latent_dim=2).fit(data)
    return {"cgpdm": cg, "mocgpdm": moe, "linear_latent": lin}


def batch_inputs(model, B=7, T=12, seed=1):
    rng = np.random.default_rng(seed)
    d, c = model.latent_dim, 2
    x0 = rng.normal(0.0, 0.7, (B, d))
    x1 = x0 + rng.normal(0.0, 0.1, (B, d))
    U = rng.normal(0.0, 1.0, (B, T, c))
    U[..., 1] = U[..., 0] ** 2
    return x0, x1, U


def per_expert_copy(moe):
    """The same trained MoCGPDM with its dynamics on the reference (per-expert) path."""
    dyn = moe.dynamics
    ref = MixtureGPPredictor(dyn.experts, dyn.gate_inputs, dyn.gate_labels, dyn.gate_lengthscales,
                             min_gate=dyn.min_gate, stacked=False)
    other = MoCGPDM.__new__(MoCGPDM)
    other.__dict__.update(moe.__dict__)
    other.dynamics = ref
    return other


@pytest.mark.parametrize("name", ["cgpdm", "mocgpdm", "linear_latent"])
def test_step_on_a_batch_equals_the_step_of_each_row(models, name):
    model = models[name]
    x0, x1, U = batch_inputs(model)
    out = model.step(x0, x1, U[:, 1])
    assert out.shape == x0.shape
    for b in range(x0.shape[0]):
        one = model.step(x0[b], x1[b], U[b, 1])
        assert one.shape == (model.latent_dim,)
        np.testing.assert_allclose(out[b], one, rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("name", ["cgpdm", "mocgpdm", "linear_latent"])
def test_rollout_batch_equals_rollout_of_each_row(models, name):
    model = models[name]
    x0, x1, U = batch_inputs(model, B=5, T=12)
    X = model.rollout_batch(x0, x1, U)
    assert X.shape == (5, 12, model.latent_dim)
    np.testing.assert_array_equal(X[:, 0], x0)
    np.testing.assert_array_equal(X[:, 1], x1)
    for b in range(5):
        np.testing.assert_allclose(X[b], model.rollout(x0[b], x1[b], U[b]), rtol=1e-11, atol=1e-12)
    one = model.rollout_batch(x0[:1], x1[:1], U[:1])
    np.testing.assert_allclose(one[0], model.rollout(x0[0], x1[0], U[0]), rtol=1e-12, atol=1e-12)


def test_rollout_batch_follows_the_step(models):
    model = models["cgpdm"]
    x0, x1, U = batch_inputs(model, B=4, T=6)
    X = model.rollout_batch(x0, x1, U)
    for t in range(1, 5):
        np.testing.assert_allclose(X[:, t + 1], model.step(X[:, t - 1], X[:, t], U[:, t]), rtol=1e-12, atol=1e-12)


def test_mocgpdm_batched_rollout_matches_the_per_expert_path(models):
    moe = models["mocgpdm"]
    assert moe.dynamics.stacked
    ref = per_expert_copy(moe)
    assert not ref.dynamics.stacked
    x0, x1, U = batch_inputs(moe, B=6, T=10)
    np.testing.assert_allclose(moe.rollout_batch(x0, x1, U), ref.rollout_batch(x0, x1, U), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(moe.step(x0, x1, U[:, 1]), ref.step(x0, x1, U[:, 1]), rtol=1e-9, atol=1e-10)
    Z = moe.Z[::3]
    for dyn in (moe.dynamics, ref.dynamics):  # the unchecked batched mean is the checked one
        np.testing.assert_array_equal(dyn.mean_batch(Z), dyn.mean(Z))


@pytest.mark.parametrize("name", ["cgpdm", "mocgpdm", "linear_latent"])
def test_bad_batched_inputs_name_the_argument(models, name):
    model = models[name]
    x0, x1, U = batch_inputs(model, B=3, T=5)
    with pytest.raises(ValueError, match="x_prev"):
        model.step(x0[:2], x1, U[:, 1])
    with pytest.raises(ValueError, match="u"):
        model.step(x0, x1, U[:2, 1])
    with pytest.raises(ValueError, match="x_curr"):
        model.step(x0[0], x1[0, :1], U[0, 1])
    with pytest.raises(ValueError, match="x_prev"):
        model.step(x0[0, :1], x1[0], U[0, 1])
    with pytest.raises(ValueError, match="x_curr"):
        model.step(x0, x1[:, :1], U[:, 1])
    with pytest.raises(ValueError, match="x_curr"):
        model.step(x0[:0], x1[:0], U[:0, 1])
    with pytest.raises(ValueError, match="x0"):
        model.rollout_batch(x0[0], x1, U)
    with pytest.raises(ValueError, match="x1"):
        model.rollout_batch(x0, x1[:2], U)
    with pytest.raises(ValueError, match="U"):
        model.rollout_batch(x0, x1, U[:, :1])
    with pytest.raises(ValueError, match="U"):
        model.rollout_batch(x0, x1, U[:2])
    bad = U.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="U: contains NaN"):
        model.rollout_batch(x0, x1, bad)
    with pytest.raises(ValueError, match="x0: contains NaN"):
        model.rollout_batch(np.where(x0 > 0, np.inf, x0), x1, U)


def test_rollout_batch_raises_numerical_error_on_a_blow_up(models):
    model = models["linear_latent"]
    x0, x1, U = batch_inputs(model, B=3, T=40)
    saved = model.A.copy()
    try:
        model.A = model.A * 0.0
        model.A[2:4] = 1e200 * np.eye(2)  # x_{t+1} = x_t + 1e200 x_t: overflows in two steps
        with pytest.raises(NumericalError, match="step"):
            model.rollout_batch(x0, x1, U)
    finally:
        model.A = saved
