"""The ground a camera frame shows, and the mapping between its pixels and ground cells.

Shared by the renderer (``services.env.camera``: ground -> pixels, where to draw) and the perception
side (pixels -> ground, where a detected person stands), so both agree to the sub-pixel on one
convention. Pure numpy, no env imports.

The view is a top-down orthographic projection centred on the UAV's cell centre: world x runs to the
right (u) and world y "up" the frame, so image rows (v) grow as y falls. Pixel coordinates are
continuous, with pixel (i, j) covering ``[i, i+1) x [j, j+1)``; ground coordinates are in cells, with
cell (x, y) covering ``[x, x+1) x [y, y+1)``. Orthographic, not perspective: the footprint of a
real down-looking camera is a frustum, but the world's footprint is a square of cells, and a linear
map is what lets ``feet`` be inverted exactly. People are drawn as upright billboards standing on
this ground plane, so the bottom-centre of a person's box, not its centre, is where they stand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def _points(a: np.ndarray, name: str, cols: int) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == cols:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise ValueError(f"{name}: expected shape (K, {cols}), got {arr.shape}")
    return arr


@dataclass(frozen=True)
class GroundView:
    """The ground rectangle a frame shows: a top-down orthographic view centred on the UAV's cell centre.

    ``cx``, ``cy``: the centre in cells (UAV cell x + 0.5, y + 0.5); ``view_cells``: the ground width
    shown across the frame's width, in cells; ``width``, ``height``: the frame size in px. Pixels are
    square, so a non-square frame shows ``height / px_per_cell`` cells vertically.
    """

    cx: float
    cy: float
    view_cells: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("cx", "cy", "view_cells"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"{name}: expected a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise ValueError(f"{name}: must be finite, got {value!r}")
        if self.view_cells <= 0:
            raise ValueError(f"view_cells: must be positive, got {self.view_cells!r}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")

    @property
    def px_per_cell(self) -> float:
        return self.width / float(self.view_cells)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """The ground shown, ``(x0, y0, x1, y1)`` in cells (x0 at the left edge, y0 at the bottom)."""
        hw, hh = 0.5 * self.width / self.px_per_cell, 0.5 * self.height / self.px_per_cell
        return self.cx - hw, self.cy - hh, self.cx + hw, self.cy + hh

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(K, 2) ground positions in cells -> (K, 2) float64 pixels (u right, v down)."""
        p = _points(xy, "xy", 2)
        s = self.px_per_cell
        return np.stack([0.5 * self.width + (p[:, 0] - self.cx) * s,
                         0.5 * self.height - (p[:, 1] - self.cy) * s], axis=1)

    def to_ground(self, uv: np.ndarray) -> np.ndarray:
        """(K, 2) pixels (u right, v down) -> (K, 2) float64 ground positions in cells; inverse of ``to_pixels``."""
        p = _points(uv, "uv", 2)
        s = self.px_per_cell
        return np.stack([self.cx + (p[:, 0] - 0.5 * self.width) / s,
                         self.cy - (p[:, 1] - 0.5 * self.height) / s], axis=1)

    def feet(self, boxes: np.ndarray) -> np.ndarray:
        """(K, 4) xyxy px boxes -> (K, 2) ground cells of each box's bottom-centre (a standing person's feet).

        A box clipped at the frame's bottom edge has lost its feet: its result is the edge, not the person.
        """
        b = _points(boxes, "boxes", 4)
        return self.to_ground(np.stack([0.5 * (b[:, 0] + b[:, 2]), b[:, 3]], axis=1))
