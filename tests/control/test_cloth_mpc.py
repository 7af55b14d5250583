"""Cloth MPC on small real problems: a tiny CGPDM, short references, the PyBullet cloth."""

import math

import numpy as np
import pytest
from mpc_model import reference, tiny_model

from gpfactors.control.cloth_mpc import (ModelWorld, MPCController, MPCOptions, SamplingPlanner, SimWorld,
                                        run_episode)
from gpfactors.control.cloth_mpc_graph import CornerStepFactor, CornerTargetFactor
from gpfactors.control.cloth_mpc_plant import ClothPlant
from gpfactors.control.cloth_mpc_tasks import (controller_episodes, lower_corners, observed_mask, parse_mismatch,
                                                prediction_corner_rms, run_task)
from gpfactors.models.gp.threads import limited_threads
from gpfactors.sim.cloth import ClothBlowUpError, ClothParams

MISMATCH = "mass=1.3,stiffness=0.7"
KEYS = {"corner_rms_m", "replay_corner_rms_m", "open_loop_plan_corner_rms_m", "tracking_error", "replay_error",
        "step_ms", "solver", "horizon", "mismatch"}


@pytest.fixture(scope="module")
def plant():
    model, _, _ = tiny_model()
    return ClothPlant.from_model(model)


def test_options_name_the_bad_setting():
    with pytest.raises(ValueError, match="^solver:"):
        MPCOptions(solver="newton")
    with pytest.raises(ValueError, match="^horizon:"):
        MPCOptions(horizon=0)
    with pytest.raises(ValueError, match="^history:"):
        MPCOptions(history=1)
    with pytest.raises(ValueError, match="^track_sigma:"):
        MPCOptions(track_sigma=-1.0)
    with pytest.raises(ValueError, match="^refine:"):
        MPCOptions(refine=-1)


def test_parse_mismatch():
    assert parse_mismatch("mass=1.3, stiffness=0.7") == {"mass": 1.3, "stiffness": 0.7, "damping": 1.0}
    assert parse_mismatch(None) == {"mass": 1.0, "stiffness": 1.0, "damping": 1.0}
    for bad, what in (("mas=1.3", "unknown key"), ("mass=-1", "positive"), ("mass=x", "not a number"),
                      ("mass=1,mass=2", "twice")):
        with pytest.raises(ValueError, match=f"^mismatch: .*{what}"):
            parse_mismatch(bad)


def test_lift_inverts_reduce_on_the_training_controls(plant):
    model, _, _ = tiny_model()
    U = model.train_U
    np.testing.assert_allclose(plant.lift(plant.reduce(U)), U, atol=1e-9)
    V = np.random.default_rng(0).standard_normal((7, plant.r))
    np.testing.assert_allclose(plant.reduce(plant.lift(V)), V, atol=1e-9)
    M, m = plant.lift_linear()
    np.testing.assert_allclose(V @ M + m, plant.lift(V), atol=1e-12)


def test_batched_rollout_equals_the_models_rollout(plant):
    model, _, data = tiny_model()
    rng = np.random.default_rng(1)
    x0, x1 = model.X[rng.integers(0, len(model.X), 3)], model.X[rng.integers(0, len(model.X), 3)]
    U = np.stack([data[k].controls[:8] for k in range(3)])
    X = plant.rollout(x0, x1, plant.reduce(U.reshape(-1, 6)).reshape(3, 8, plant.r))
    for b in range(3):
        Uk = np.vstack([np.zeros((1, 6)), U[b], np.zeros((1, 6))])  # rollout uses U[1 .. T-2]
        np.testing.assert_allclose(X[b], model.rollout(x0[b], x1[b], Uk)[2:], rtol=1e-9, atol=1e-12)


def test_readout_is_the_mapping_of_the_lower_corners(plant):
    model, _, data = tiny_model()
    X = model.X[:5]
    corner = data[0].states[:5, 3 * 56:3 * 56 + 3]
    full = model.map_to_observations(X, corner)
    np.testing.assert_allclose(plant.readout(X) + plant.corner_offsets(corner), lower_corners(full, 8), atol=1e-10)
    _, J = plant.readout_jacobian(X[:1])
    eps = 1e-6
    for i in range(plant.d):
        e = np.zeros(plant.d)
        e[i] = eps
        fd = (plant.readout(X[:1] + e) - plant.readout(X[:1] - e)) / (2 * eps)
        np.testing.assert_allclose(J[0, :, i], fd[0], rtol=1e-5, atol=1e-8)


def test_dynamics_jacobian_matches_central_differences(plant):
    model, _, data = tiny_model()
    V = plant.reduce(data[0].controls[1:4])
    Z = np.hstack([model.X[:3], model.X[1:4], V])
    m, J = plant.dynamics_jacobian(Z)
    np.testing.assert_allclose(m, plant.dynamics.mean(Z), atol=1e-12)
    eps = 1e-6
    for i in range(Z.shape[1]):
        e = np.zeros(Z.shape[1])
        e[i] = eps
        fd = (plant.dynamics.mean(Z + e) - plant.dynamics.mean(Z - e)) / (2 * eps)
        np.testing.assert_allclose(J[:, :, i], fd, rtol=1e-5, atol=1e-8)


def _plan_problem(plant, rng, H=6):
    """A start, targets 1 cm off the model's own rollout of random controls, the controls."""
    i = 5
    x_prev, x_curr = plant.X_train[i - 1], plant.X_train[i]
    V = 0.3 * rng.standard_normal((H, plant.r))
    X = plant.rollout(x_prev[None], x_curr[None], V[None])[0]
    corner = np.array([0.0, 0.1, 0.5])
    targets = plant.readout(X) + plant.corner_offsets(corner)[0] + 0.01
    return x_prev, x_curr, corner, targets, V


def test_refine_solves_the_quadratic_cost_of_a_linear_plant_in_one_step():
    """The linear plant's rollout and readout are linear in the controls, so its cost is
    quadratic and one Gauss-Newton step (length 1) lands on the minimum: the cost's
    central-difference gradient vanishes there, and a second step changes nothing."""
    _, _, data = tiny_model()
    lin = ClothPlant.linear_latent(data, latent_dim=4)
    planner = SamplingPlanner(lin, MPCOptions(horizon=6))
    x_prev, x_curr, corner, targets, V = _plan_problem(lin, np.random.default_rng(3))
    v_prev = V[0] + 0.1

    def cost(W):
        return planner.costs(x_prev, x_curr, corner, targets, v_prev, W[None])[0]

    c0 = cost(V)
    V1, c1 = planner.refine(x_prev, x_curr, corner, targets, v_prev, V)
    assert c1 < c0 and c1 == pytest.approx(cost(V1), rel=1e-12)
    eps = 1e-5
    grad = np.array([(cost(V1 + eps * e.reshape(V.shape)) - cost(V1 - eps * e.reshape(V.shape))) / (2 * eps)
                     for e in np.eye(V.size)])
    assert np.abs(grad).max() < 1e-5 * max(1.0, c0)
    V2, c2 = planner.refine(x_prev, x_curr, corner, targets, v_prev, V1)
    assert c2 >= c1 - 1e-9 * c1


def test_refine_converges_to_a_stationary_plan_of_a_gp_plant(plant):
    """Repeated Gauss-Newton steps on the GP plant (grasp frame: corner A's path enters the
    cost too) reach a plan where the cost's central-difference gradient is a hundredth of
    where they started; a wrong Jacobian would stall the line search short of that."""
    planner = SamplingPlanner(plant, MPCOptions(horizon=6))
    x_prev, x_curr, corner, targets, V = _plan_problem(plant, np.random.default_rng(4))
    assert plant.grasp_node is not None

    def cost(W):
        return planner.costs(x_prev, x_curr, corner, targets, V[0], W[None])[0]

    def grad(W, eps=1e-6):
        return np.array([(cost(W + eps * e.reshape(W.shape)) - cost(W - eps * e.reshape(W.shape))) / (2 * eps)
                         for e in np.eye(W.size)])

    W, c = V, cost(V)
    costs = [c]
    for _ in range(10):
        W, c = planner.refine(x_prev, x_curr, corner, targets, V[0], W)
        costs.append(c)
    assert all(b <= a for a, b in zip(costs, costs[1:]))  # never worse
    assert c == pytest.approx(cost(W), rel=1e-12)
    assert np.linalg.norm(grad(W)) < 1e-2 * np.linalg.norm(grad(V))


def _numerical(factor, batch, key, eps=1e-6):
    out = []
    for i in range(batch[key].shape[1]):
        up = {k: v.copy() for k, v in batch.items()}
        dn = {k: v.copy() for k, v in batch.items()}
        up[key][0, i] += eps
        dn[key][0, i] -= eps
        out.append((factor.residual(up)[0][0] - factor.residual(dn)[0][0]) / (2 * eps))
    return np.stack(out, 1)


def test_corner_factors_jacobians_match_central_differences(plant):
    rng = np.random.default_rng(2)
    M, m = plant.lift_linear()
    step = CornerStepFactor(1, 2, 3, M[:, :3], m[:3], 1e-3)
    batch = {1: rng.standard_normal((1, 3)), 2: rng.standard_normal((1, 3)), 3: rng.standard_normal((1, plant.r))}
    _, J = step.residual(batch, jacobians=True)
    for k, key in enumerate((1, 2, 3)):
        np.testing.assert_allclose(J[k][0], _numerical(step, batch, key), rtol=1e-6, atol=1e-6)
    model, _, _ = tiny_model()
    target = CornerTargetFactor(plant, 4, 5, rng.standard_normal(6) * 0.1, 0.01)
    batch = {4: model.X[3:4].copy(), 5: rng.standard_normal((1, 3)) * 0.1}
    _, J = target.residual(batch, jacobians=True)
    for k, key in enumerate((4, 5)):
        np.testing.assert_allclose(J[k][0], _numerical(target, batch, key), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("solver", ["sampling", "graph"])
def test_controller_beats_the_replay_under_mismatch(plant, solver):
    ref = reference()
    options = MPCOptions(solver=solver, samples=32, iterations=2)
    with limited_threads(1):
        r = run_task(plant, ref.states, ref.controls, "track", options, mismatch=MISMATCH, open_loop=False)
    assert r["corner_rms_m"] < 0.8 * r["replay_corner_rms_m"], r
    assert r["tracking_error"] < r["replay_error"]


def test_both_solvers_report_finite_figures_with_the_pinned_keys(plant):
    ref = reference()
    for solver in ("graph", "sampling"):
        options = MPCOptions(solver=solver, samples=16, iterations=2, horizon=5)
        with limited_threads(1):
            r = run_task(plant, ref.states[:15], ref.controls[:15], "reach", options, mismatch=MISMATCH)
        episodes = r.pop("episodes")
        assert KEYS <= set(r)
        for key in KEYS - {"solver", "horizon", "mismatch"}:
            assert math.isfinite(r[key]) and r[key] >= 0, (solver, key, r[key])
        assert r["solver"] == solver and r["horizon"] == 5
        assert math.isfinite(r["open_loop_plan_model_corner_rms_m"]) and r["open_loop_plan_model_corner_rms_m"] >= 0
        assert set(episodes) == {"mpc", "replay", "open_loop_plan"}
        assert episodes["mpc"].states.shape == (15, 192)


def test_graph_solver_runs_on_partial_noisy_observations(plant):
    ref = reference()
    options = MPCOptions(solver="graph", iterations=2, horizon=4)
    with limited_threads(1):
        r = run_task(plant, ref.states[:10], ref.controls[:10], "track", options, mismatch=MISMATCH,
                     obs_noise=0.002, observe="lower_edge", open_loop=False)
    assert math.isfinite(r["corner_rms_m"]) and r["corner_rms_m"] < 0.05


def test_calibration_starts_the_integral_at_the_rest_offset(plant):
    """The heavier, softer cloth at rest hangs below the reference's first frame; calibrate()
    starts the integral there (clipped at integral_limit), and does nothing without the corners."""
    from gpfactors.control.cloth_mpc_tasks import world_params

    ref = reference()
    params = world_params(ref.states.shape[1], parse_mismatch(MISMATCH))
    corner_a = ref.states[0, 3 * params.corner_nodes[0]:3 * params.corner_nodes[0] + 3]
    with SimWorld(params, corner_a) as world:
        Y0 = world.observe()
    expected = lower_corners(ref.states[:1], params.n_side)[0]
    offset = Y0[[3 * n + i for n in plant.lower_nodes for i in range(3)]] - expected
    assert offset[2] < -1e-3 and offset[5] < -1e-3, offset  # both lower corners sag (metres)
    options = MPCOptions(integral_limit=0.5)
    controller = MPCController(plant, options)
    controller.calibrate(Y0, expected)
    np.testing.assert_allclose(controller.integral, offset, atol=1e-12)
    tight = MPCController(plant, MPCOptions(integral_limit=1e-3))
    tight.calibrate(Y0, expected)
    assert np.max(np.abs(tight.integral)) == pytest.approx(1e-3)
    n = params.n_side
    blind = MPCController(plant, options, observed=observed_mask(ref.states.shape[1], range(n * (n // 2), n * n)))
    blind.calibrate(Y0, expected)
    assert not blind.integral.any()


def test_calibration_lowers_the_early_tracking_error(plant):
    ref = reference()
    early = []
    for calibrate in (False, True):
        options = MPCOptions(samples=32, iterations=2, calibrate=calibrate)
        with limited_threads(1):
            r = run_task(plant, ref.states, ref.controls, "track", options, mismatch=MISMATCH, open_loop=False)
        X = r["episodes"]["mpc"].states
        n = int(round(np.sqrt(X.shape[1] // 3)))
        e = lower_corners(X[1:11], n) - lower_corners(ref.states[1:11], n)
        early.append(float(np.sqrt(np.mean(e ** 2))))
    assert early[1] < 0.8 * early[0], early


def test_observed_mask_and_controller_checks(plant):
    mask = observed_mask(192, "lower_edge")
    assert mask.sum() == 24 and mask[:24].all()
    with pytest.raises(ValueError, match="^observe:"):
        observed_mask(192, "top")
    with pytest.raises(ValueError, match="^observed:"):
        MPCController(plant, MPCOptions(), observed=np.ones(5, bool))


def test_bad_reference_and_task_are_named(plant):
    ref = reference()
    with pytest.raises(ValueError, match="^reference:"):
        run_task(plant, ref.states[:, :108], ref.controls, "track")
    with pytest.raises(ValueError, match="^task:"):
        run_task(plant, ref.states, ref.controls, "fold")
    with pytest.raises(ValueError, match="^mismatch:"):
        run_task(plant, ref.states, ref.controls, "track", mismatch="gravity=2")


def test_a_cloth_that_blows_up_is_reported(plant):
    ref = reference()
    with pytest.raises(ClothBlowUpError, match="blew up"):
        run_task(plant, ref.states[:5], ref.controls[:5], "track", MPCOptions(samples=8, iterations=1),
                 mismatch="stiffness=10")


def test_linear_latent_plant_runs_the_same_controller():
    _, _, data = tiny_model()
    lin = ClothPlant.linear_latent(data, latent_dim=4)
    assert lin.grasp_node is None and lin.name == "linear_latent"
    ref = reference()
    with limited_threads(1):
        r = run_task(lin, ref.states[:10], ref.controls[:10], "track", MPCOptions(samples=16, iterations=1),
                     mismatch=MISMATCH, open_loop=False)
    assert math.isfinite(r["corner_rms_m"])


def test_prediction_error_is_zero_on_the_models_own_trajectory_and_not_on_the_cloths():
    """The linear plant encodes its own observations exactly, so predicting a trajectory
    its own model made is exact at every k; the PyBullet cloth's trajectory under the
    same controls is not."""
    _, _, data = tiny_model()
    lin = ClothPlant.linear_latent(data, latent_dim=4)
    ref = reference()
    T = 14
    corners = np.stack([ref.states[0, 3 * k:3 * k + 3] for k in ClothParams().corner_nodes])
    own = run_episode(ModelWorld(lin, ref.states[0], corners), T, controls=ref.controls[:T])
    exact = prediction_corner_rms(lin, own.states, ref.controls[:T], steps=(1, 4, 10))
    assert set(exact) == {1, 4, 10}
    assert max(exact.values()) < 1e-9, exact
    cloth = prediction_corner_rms(lin, ref.states[:T], ref.controls[:T], steps=(1, 4, 10))
    assert min(cloth.values()) > 1e-4, cloth


def test_prediction_error_names_bad_steps_and_states(plant):
    ref = reference()
    with pytest.raises(ValueError, match="^steps:"):
        prediction_corner_rms(plant, ref.states[:10], ref.controls[:10], steps=(0,))
    with pytest.raises(ValueError, match="^steps:"):
        prediction_corner_rms(plant, ref.states[:10], ref.controls[:10], steps=(9,))
    with pytest.raises(ValueError, match="^states:"):
        prediction_corner_rms(plant, ref.states[:10, :-3], ref.controls[:10])
    with pytest.raises(ValueError, match="^controls:"):
        prediction_corner_rms(plant, ref.states[:10], ref.controls[:9])
    r = prediction_corner_rms(plant, ref.states[:12], ref.controls[:12], steps=(1, 5))
    assert all(math.isfinite(v) and v > 0 for v in r.values()), r


def test_controller_episodes_are_trajectories_their_controls_reproduce(plant):
    """Each episode keeps its reference's index, and replaying its controls in the nominal
    world gives back its states: states and controls belong together, as training data
    must; its lower corners are the tracking run's."""
    ref = reference()
    short = type(ref)(index=7, states=ref.states[:12], controls=ref.controls[:12], source="test")
    with limited_threads(1):
        (ep,) = controller_episodes(plant, [short], MPCOptions(samples=16, iterations=1))
    assert ep.index == 7 and ep.states.shape == (12, 192) and ep.controls.shape == (12, 6)
    assert np.abs(ep.controls[:-1]).max() > 1e-4 and not ep.controls[-1].any()
    corner_a = ref.states[0, 3 * ClothParams().corner_nodes[0]:3 * ClothParams().corner_nodes[0] + 3]
    with SimWorld(ClothParams(), corner_a) as world:
        again = run_episode(world, 12, controls=ep.controls)
    np.testing.assert_allclose(again.states, ep.states, rtol=0, atol=1e-9)
    tracked = np.sqrt(((lower_corners(ep.states, 8) - lower_corners(short.states, 8))[1:].reshape(-1, 2, 3) ** 2)
                      .sum(2).mean())
    assert ep.meta["corner_rms_m"] == pytest.approx(tracked, rel=1e-12)
