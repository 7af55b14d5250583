"""The PyBullet cloth world: node order, exact corners, health monitor, determinism, presets."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from gpfactors.sim.cloth import (
    ClothBlowUpError,
    ClothParams,
    ClothWorld,
    StretchMonitor,
    grid_edges,
    grid_rest_positions,
    settled_positions,
    simulate_corner_path,
)
from gpfactors.sim.swing_dataset import make_swing_dataset, simulate_swing, swing_path
from gpfactors.sim.trajectories import ANGLES, AMPLITUDES, PRESETS

SHORT = 20  # control steps for the quick runs


def test_node_count_and_order():
    params = ClothParams()
    with ClothWorld(params) as world:
        pos = world.positions()
    assert pos.shape == (64, 3) and params.corner_nodes == (56, 63)
    # the mesh file is read as float32: positions agree with the ideal grid to float32 round-off
    np.testing.assert_allclose(pos, grid_rest_positions(params), atol=1e-7)
    grid = pos.reshape(8, 8, 3)
    assert (np.diff(grid[:, :, 0], axis=1) > 0).all()  # x grows along a row
    assert (np.diff(grid[:, :, 2], axis=0) > 0).all()  # z grows from row 0 (bottom) to row 7 (grasped top)
    assert pos[56, 0] < 0 < pos[63, 0] and pos[56, 2] == pos[63, 2] == pos[:, 2].max()
    small = ClothParams(n_side=4, size=0.2)
    with ClothWorld(small) as world:
        assert world.positions().shape == (16, 3) and small.corner_nodes == (12, 15)


def test_settled_cloth_hangs_below_its_fixed_corners():
    params = ClothParams()
    with ClothWorld(params) as world:
        rest = world.positions()
    hang = settled_positions(params)
    np.testing.assert_array_equal(hang[[56, 63]], rest[[56, 63]])  # corners held exactly
    assert hang[:8, 2].mean() < rest[:8, 2].mean() - 0.005  # the bottom edge sags under gravity
    assert np.abs(hang[:, 1] - 0.7).max() < 1e-9  # hanging straight down stays in the plane y = 0.7


def test_grasped_nodes_follow_commanded_corners_exactly():
    params = ClothParams()
    n = 40
    traj = simulate_swing(60, "large", seed=3, index=2, n_steps=n)
    path = swing_path(60, "large", 3, 2, params, n)
    start = settled_positions(params)[[56, 63]]
    commanded = start[None] + path.offset(np.arange(n) / params.control_hz)[:, None, :]  # (T, 2, 3)
    P = traj.positions()
    assert np.abs(P[:, [56, 63]] - commanded).max() < 1e-9
    assert np.ptp(P[:, 56, 1]) > 0.05  # the corners did move
    # controls: per-step displacement of the corners, A then B, triples equal
    np.testing.assert_allclose(np.diff(P[:, [56, 63]], axis=0).reshape(-1, 6), traj.controls[:-1], atol=1e-12)
    np.testing.assert_allclose(traj.controls[:, :3], traj.controls[:, 3:], atol=1e-12)
    last = path.offset(np.array([n, n - 1]) / params.control_hz)
    np.testing.assert_allclose(traj.controls[-1, :3], last[0] - last[1], atol=1e-12)


def test_same_seed_identical_different_seed_differs():
    a = simulate_swing(90, "small", seed=5, index=1, n_steps=SHORT)
    b = simulate_swing(90, "small", seed=5, index=1, n_steps=SHORT)
    c = simulate_swing(90, "small", seed=6, index=1, n_steps=SHORT)
    d = simulate_swing(90, "small", seed=5, index=2, n_steps=SHORT)
    assert a.states.shape == (SHORT, 192) and a.controls.shape == (SHORT, 6)
    assert np.array_equal(a.states, b.states) and np.array_equal(a.controls, b.controls)
    for other in (c, d):
        assert np.abs(a.states - other.states).max() > 1e-3
        assert np.abs(a.controls - other.controls).max() > 1e-4


def test_same_seed_identical_across_processes(tmp_path):
    out = tmp_path / "child.npz"
    code = textwrap.dedent(f"""
        import numpy as np
        from gpfactors.sim.swing_dataset import simulate_swing
        t = simulate_swing(120, "large", seed=11, index=4, n_steps={SHORT})
        np.savez({str(out)!r}, states=t.states, controls=t.controls)
    """)
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    simulate_swing(30, "small", seed=0, index=0, n_steps=SHORT)  # here the PyBullet client is a reused one
    here = simulate_swing(120, "large", seed=11, index=4, n_steps=SHORT)
    with np.load(out) as child:
        assert np.array_equal(child["states"], here.states)
        assert np.array_equal(child["controls"], here.controls)


def test_results_do_not_depend_on_worker_count():
    kw = dict(angle=30, amplitude="small", n_trajectories=3, seed=2, n_steps=8, progress=False)
    one = make_swing_dataset(workers=1, **kw)
    two = make_swing_dataset(workers=2, **kw)
    assert [t.index for t in one] == [t.index for t in two] == [0, 1, 2]
    for a, b in zip(one, two):
        assert np.array_equal(a.states, b.states) and np.array_equal(a.controls, b.controls)
    # trajectory k of a bigger dataset is the same trajectory k
    alone = simulate_swing(30, "small", seed=2, index=2, n_steps=8)
    assert np.array_equal(alone.states, one[2].states)


def test_unstable_parameters_raise_blow_up_error():
    params = ClothParams(stiffness=400.0, damping=0.1)
    with pytest.raises(ClothBlowUpError, match=r"stretched .*stiffness=400\.0.*damping=0\.1"):
        simulate_swing(60, "small", seed=0, params=params, n_steps=SHORT)


@pytest.mark.parametrize("amplitude", AMPLITUDES)
def test_every_preset_runs_without_blow_up(amplitude):
    params = ClothParams()
    for angle in ANGLES:
        traj = simulate_swing(angle, amplitude, seed=0, index=0, params=params)
        assert traj.n_steps == PRESETS[amplitude].n_steps  # 62 small, 102 large, like the real data
        assert np.isfinite(traj.states).all()
        assert 1.0 < traj.meta["max_stretch"] < 2.0, (angle, traj.meta["max_stretch"])


def test_stretch_monitor_flags_nan_and_stretch():
    params = ClothParams(n_side=3, size=1.0)
    rest = grid_rest_positions(params)
    mon = StretchMonitor(rest, grid_edges(3), max_stretch=1.5, context="unit test")
    assert mon.check(rest, "rest") == pytest.approx(1.0)
    stretched = rest.copy()
    stretched[0, 0] -= 0.9  # edge 0-1 of length 0.5 becomes 1.4
    with pytest.raises(ClothBlowUpError, match=r"step 7.*edge 0-1 stretched 2\.80x.*unit test"):
        mon.check(stretched, "step 7")
    broken = rest.copy()
    broken[4, 1] = np.nan
    with pytest.raises(ClothBlowUpError, match="non-finite position of node 4"):
        mon.check(broken, "step 8")


def test_corner_path_is_validated():
    with pytest.raises(ValueError, match="offset_fn"):
        simulate_corner_path(ClothParams(), lambda t: np.zeros((len(t), 2)), 3)
    with pytest.raises(ValueError, match="n_steps"):
        simulate_corner_path(ClothParams(), lambda t: np.zeros((len(t), 3)), 0)
    with pytest.raises(ValueError, match="stiffness"):
        ClothParams(stiffness=-1.0)


def test_rest_mesh_matches_the_real_data_node_order(cloth_data_dir):
    """Frame 0 of the real small swings is a flat 0.3 m cloth: same x, z grid, same node order as ours."""
    from gpfactors.sim.dataset import load_cloth_dataset

    real = load_cloth_dataset(cloth_data_dir / "8x8_small_swing_30_deg", [0])[0].positions()[0]
    ours = grid_rest_positions(ClothParams(size=0.3))
    np.testing.assert_allclose(real[:, [0, 2]], ours[:, [0, 2]], atol=1e-5)  # the files hold 5 digits
    assert np.abs(real[:, 1] - ours[:, 1]).max() < 0.01  # real frame 0 bulges by < 1 cm in y
