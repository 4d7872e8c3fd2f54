"""Pictures of a flown run, drawn with matplotlib (Agg): the 3D scene, an animation, the tracking error.

MuJoCo's renderer needs OpenGL (EGL or OSMesa), which these headless machines lack; matplotlib's 3D
axes draw the same boxes and trails in software.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.physics.seam import Layout

_SEVERITY = ("#d9bf59", "#e68033", "#cc3326")


def _draw(ax, layout: Layout, uavs: np.ndarray, debris: np.ndarray, trails: np.ndarray | None = None) -> None:
    c = layout.cell_m
    X, Y, Z = layout.size
    xs, ys = np.nonzero(layout.height_map > 0)
    if len(xs):
        colours = [_SEVERITY[min(int(layout.severity_map[x, y]), 2)] for x, y in zip(xs, ys, strict=True)]
        ax.bar3d(xs * c, ys * c, np.zeros(len(xs)), c, c, layout.height_map[xs, ys] * c, color=colours,
                 alpha=0.35, shade=True, linewidth=0)
    if len(debris):
        ax.scatter(*debris.T, marker="s", s=40, c="#6b5a45", alpha=0.8)
    if trails is not None:
        for i in range(trails.shape[1]):
            ax.plot(*trails[:, i].T, lw=1.2, color=f"C{i}")
    ax.scatter(*uavs.T, s=25, c=[f"C{i}" for i in range(len(uavs))], depthshade=False)
    ax.set_xlim(0, X * c)
    ax.set_ylim(0, Y * c)
    ax.set_zlim(0, (Z - 1) * c)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")


def scene_rgb(layout: Layout, uavs: np.ndarray, debris: np.ndarray, size: tuple[int, int] = (640, 480)) -> np.ndarray:
    """An (H, W, 3) uint8 image of the scene: buildings by severity, debris, the quadrotors."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig = plt.figure(figsize=(size[0] / 100, size[1] / 100), dpi=100)
    ax = fig.add_subplot(projection="3d")
    _draw(ax, layout, uavs, debris)
    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return rgb


def write_gif(path: Path, layout: Layout, trail: np.ndarray, debris: np.ndarray, uavs: int, title: str = "",
              fps: int = 10) -> None:
    """An animation of the first ``uavs`` quadrotors' (F, A, 3) ``trail`` (the last 20 frames drawn as a
    line), over the static scene with the (F, D, 3) ``debris``."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt
    from PIL import Image

    frames = []
    fig = plt.figure(figsize=(6.4, 4.8), dpi=80)
    for f in range(len(trail)):
        fig.clf()
        ax = fig.add_subplot(projection="3d")
        _draw(ax, layout, trail[f, :uavs], debris[f], trail[max(0, f - 20):f + 1, :uavs])
        ax.set_title(f"{title} t = {f}", fontsize=9)
        fig.canvas.draw()
        frames.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()))
    plt.close(fig)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)


def plot_tracking(path: Path, series: np.ndarray, dt: float, samples: np.ndarray, step_s: float,
                  title: str) -> None:
    """Tracking error of a few UAVs over time (left) and its distribution over all UAVs and ticks (right)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    t = np.arange(len(series)) * dt
    for i in range(series.shape[1]):
        a.plot(t, series[:, i], lw=0.8, label=f"UAV {i}")
    a.set_xlabel("time (s)")
    a.set_ylabel("|true position - reference| (m)")
    a.set_title(f"first episode, step = {step_s:g} s")
    a.legend(fontsize=7, ncol=2)
    s = np.sort(samples)
    b.plot(s, np.linspace(0, 1, len(s)), lw=1.2)
    for q in (50, 95):
        b.axvline(np.percentile(samples, q), ls=":", c="grey")
    b.set_xscale("log")
    b.set_xlabel("tracking error (m), log scale")
    b.set_ylabel("share of ticks")
    b.set_title("all UAVs, all episodes (dotted: p50, p95)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
