"""Pictures of cloth MPC runs: the executed cloth against the reference, still and animated.

Built on :func:`gpfactors.sim.cloth_plot.plot_cloth` (matplotlib, the ``sim`` extra):
the reference in grey, the executed cloth in blue, the lower corners' targets as
red crosses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gpfactors.sim.cloth_plot import plot_cloth

__all__ = ["animate_against_reference", "plot_against_reference"]


def _limits(ax, *arrays) -> None:
    pts = np.vstack([np.asarray(a).reshape(-1, 3) for a in arrays])
    lo, hi = pts.min(0), pts.max(0)
    mid, half = (lo + hi) / 2.0, max(float((hi - lo).max()) / 2.0, 1e-3) * 1.05
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.view_init(18.0, -38.0)


def _draw(ax, executed, reference, target=None):
    artists = plot_cloth(ax, reference, color="0.6", alpha=0.6)
    artists += plot_cloth(ax, executed, color="tab:blue", alpha=0.9)
    if target is not None:
        t = np.asarray(target).reshape(-1, 3)
        artists.append(ax.scatter(t[:, 0], t[:, 1], t[:, 2], color="tab:red", marker="x", s=40))
    return artists


def plot_against_reference(executed, reference, steps, targets=None, title: str = "", fig=None):
    """The executed cloth (blue) over the reference (grey) at ``steps``, one 3D panel each.

    ``executed, reference: (T, D)``; ``targets: (T, 6)`` lower-corner targets (red crosses)
    or None. Returns the figure.
    """
    from gpfactors.sim.cloth_plot import _pyplot

    plt = _pyplot()
    steps = list(steps)
    fig = fig or plt.figure(figsize=(3.2 * len(steps), 3.4))
    for i, t in enumerate(steps):
        ax = fig.add_subplot(1, len(steps), i + 1, projection="3d")
        _draw(ax, executed[t], reference[t], None if targets is None else targets[t])
        _limits(ax, executed, reference)
        ax.set_title(f"{title} step {t}".strip(), fontsize=9)
        ax.locator_params(nbins=3)
    return fig


def animate_against_reference(executed, reference, path, targets=None, fps: float = 15.0, stride: int = 2,
                              dpi: int = 60) -> Path:
    """A GIF (Pillow) of the executed cloth against the reference, every ``stride``-th step.

    ``executed, reference: (T, D)``; ``targets: (T, 6)`` or None. Returns the path written.
    """
    from matplotlib import animation

    from gpfactors.sim.cloth_plot import _pyplot

    plt = _pyplot()
    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ValueError(f"path: {str(path)!r}: expected a .gif file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(4.5, 4))
    ax = fig.add_subplot(projection="3d")
    _limits(ax, executed, reference)
    ax.locator_params(nbins=4)
    writer = animation.PillowWriter(fps=fps)
    drawn = []
    try:
        with writer.saving(fig, str(path), dpi):
            for t in range(0, len(executed), max(1, int(stride))):
                while drawn:
                    drawn.pop().remove()
                drawn.extend(_draw(ax, executed[t], reference[t], None if targets is None else targets[t]))
                ax.set_title(f"step {t}: executed (blue), reference (grey)", fontsize=9)
                writer.grab_frame()
    finally:
        plt.close(fig)
    return path
