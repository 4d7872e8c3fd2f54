"""The shared ground reward map, recomputed from the ``cells`` table on read (pure numpy, no I/O).

The world (``services.env.world``) stores its reward map lazily as the tick each cell was last covered:
a cell is worth ``now - last_tick`` (0 when just covered, one more every step after), and a cell never
covered in the episode starts at ``initial`` when the episode starts and also grows by one a step. The
database keeps exactly that stamp per cell (``cells.last_tick``), so the map it serves is the one the
swarm is chasing, never a stored value gone stale a tick later. Buildings, which the world marks NaN,
are not known cell by cell here and count as ground.
"""

from __future__ import annotations

import io
import threading

import numpy as np

_RENDER = threading.Lock()  # matplotlib is not thread-safe (font caches), even without pyplot


def _check_cells(size_x: int, size_y: int, cells: np.ndarray) -> np.ndarray:
    if size_x <= 0 or size_y <= 0:
        raise ValueError(f"grid {size_x}x{size_y} must be positive")
    cells = np.asarray(cells, dtype=np.int64).ravel()
    if cells.size and (cells.min() < 0 or cells.max() >= size_x * size_y):
        raise ValueError(f"cell index outside the {size_x}x{size_y} grid")
    return cells


def reward_map(size_x: int, size_y: int, cells: np.ndarray, last_tick: np.ndarray, now_tick: int,
               episode_start_tick: int, initial: float) -> np.ndarray:
    """The ground reward map (X, Y) float32 at ``now_tick``.

    ``cells`` are flat indices ``x * size_y + y`` of the cells covered in the episode and ``last_tick``
    the tick each was last covered. Uncovered cells are worth ``initial + (now_tick - episode_start_tick)``,
    covered ones ``now_tick - last_tick``; negatives (a clock behind a report) are clipped to 0.
    """
    cells = _check_cells(size_x, size_y, cells)
    last_tick = np.asarray(last_tick, dtype=np.float64).ravel()
    if last_tick.shape != cells.shape:
        raise ValueError(f"{cells.size} cells but {last_tick.size} last ticks")
    flat = np.full(size_x * size_y, float(initial) + float(now_tick - episode_start_tick), dtype=np.float64)
    flat[cells] = float(now_tick) - last_tick
    return np.clip(flat, 0.0, None).astype(np.float32).reshape(size_x, size_y)


def covered_mask(size_x: int, size_y: int, cells: np.ndarray) -> np.ndarray:
    """Which cells (X, Y) some camera covered in the episode."""
    cells = _check_cells(size_x, size_y, cells)
    flat = np.zeros(size_x * size_y, dtype=bool)
    flat[cells] = True
    return flat.reshape(size_x, size_y)


def coverage_png(reward: np.ndarray, covered: np.ndarray, title: str) -> bytes:
    """A PNG of the reward map, covered cells tinted white, with a colorbar.

    Drawn on a bare ``Figure`` with the Agg canvas (no pyplot global state), one at a time under a lock
    because matplotlib's font caches are shared between threads. Small and at 80 dpi: it is a glance for
    a rescue team, and it must not hold a worker (or the lock) for long.
    """
    reward = np.asarray(reward, dtype=np.float32)
    covered = np.asarray(covered, dtype=bool)
    if reward.shape != covered.shape or reward.ndim != 2:
        raise ValueError(f"reward {reward.shape} and covered {covered.shape} must be the same 2-D shape")
    with _RENDER:
        return _draw(reward, covered, title)


def _draw(reward: np.ndarray, covered: np.ndarray, title: str) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.0, 4.0), dpi=80)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    extent = (-0.5, reward.shape[0] - 0.5, -0.5, reward.shape[1] - 0.5)
    img = ax.imshow(reward.T, origin="lower", cmap="viridis", interpolation="nearest", extent=extent)
    overlay = np.zeros((*covered.T.shape, 4), dtype=np.float32)
    overlay[covered.T] = (1.0, 1.0, 1.0, 0.35)
    ax.imshow(overlay, origin="lower", interpolation="nearest", extent=extent)
    fig.colorbar(img, ax=ax, label="reward (steps since covered)")
    ax.set_xlabel("x (cells)")
    ax.set_ylabel("y (cells)")
    ax.set_title(title, fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
