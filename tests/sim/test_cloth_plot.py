"""Plot and animation helper on a tiny trajectory."""

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from gpfactors.sim.cloth_plot import animate_trajectory, plot_corner_paths, plot_snapshots
from gpfactors.sim.swing_dataset import simulate_swing


@pytest.fixture(scope="module")
def traj():
    return simulate_swing(90, "small", seed=0, index=0, n_steps=6)


def test_gif_has_one_frame_per_kept_step(traj, tmp_path):
    from PIL import Image

    path = animate_trajectory(traj, tmp_path / "swing.gif", stride=2)
    with Image.open(path) as im:
        assert im.n_frames == 3


def test_unknown_format_and_bad_states_are_refused(traj, tmp_path):
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        animate_trajectory(traj, tmp_path / "swing.avi")
    with pytest.raises(ValueError, match="square grid"):
        plot_snapshots(np.zeros((3, 15)))


def test_static_plots_draw(traj):
    import matplotlib.pyplot as plt

    fig = plot_snapshots(traj, steps=[0, 5])
    assert len(fig.axes[0].collections) >= 2
    fig2 = plot_corner_paths([traj, traj.states])
    assert len(fig2.axes[0].lines) == 4
    plt.close("all")
