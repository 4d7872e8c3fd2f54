"""Padded flat indexing of the voxel volume and of the ground plane, for a batch of E worlds.

The world keeps its grids as flat arrays with a margin of padding around the real cells, so that
"the cubes around every UAV" or "the ground under every camera" is one fancy-index gather of
``base[:, None] + offsets[None, :]`` with no bounds checks and no Python loop. Padding cells are
marked as the boundary in the volume and as "outside" on the ground.

Volume: ``v = ((x + p) * PY + (y + p)) * PZ + (z + p)`` with ``PY = Y + 2p``, ``PZ = Z + 2p``.
Ground: ``g = (x + q) * QY + (y + q)`` with ``QY = Y + 2q``.
A batch of E worlds stacks E such arrays: world e's cells are at ``e * vol_size + v`` and
``e * ground_size + g``. The padding keeps every gather inside its own world.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

MAX_LAYERS = 4


@dataclass(frozen=True)
class Geometry:
    """Index arithmetic for an X x Y x Z volume and its X x Y ground plane."""

    size_x: int
    size_y: int
    size_z: int
    ground_pad: int  # q: at least the largest footprint half-width and the reward window
    vol_pad: int = MAX_LAYERS  # p: at least the largest observation layer count

    @property
    def vol_shape(self) -> tuple[int, int, int]:
        p = self.vol_pad
        return (self.size_x + 2 * p, self.size_y + 2 * p, self.size_z + 2 * p)

    @property
    def ground_shape(self) -> tuple[int, int]:
        q = self.ground_pad
        return (self.size_x + 2 * q, self.size_y + 2 * q)

    @property
    def vol_size(self) -> int:
        return int(np.prod(self.vol_shape))

    @property
    def ground_size(self) -> int:
        return int(np.prod(self.ground_shape))

    @cached_property
    def vol_strides(self) -> np.ndarray:
        _, py, pz = self.vol_shape
        return np.array([py * pz, pz, 1], dtype=np.intp)

    @cached_property
    def vol_origin(self) -> int:
        return int(self.vol_pad * self.vol_strides.sum())

    @cached_property
    def ground_strides(self) -> np.ndarray:
        return np.array([self.ground_shape[1], 1], dtype=np.intp)

    @cached_property
    def ground_origin(self) -> int:
        return int(self.ground_pad * self.ground_strides.sum())

    def vol_index(self, xyz: np.ndarray) -> np.ndarray:
        """Flat padded volume index of integer positions (..., 3)."""
        return xyz @ self.vol_strides + self.vol_origin

    def cube_offsets(self, layers: int) -> np.ndarray:
        """Offsets of the (2L+1)^3 cubes around a cell, ordered by (dx, dy, dz) with dz fastest."""
        r = np.arange(-layers, layers + 1)
        d = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
        return d @ self.vol_strides

    def square_offsets(self, half: int) -> tuple[np.ndarray, np.ndarray]:
        """Ground offsets of the (2h+1)^2 square around a cell (dy fastest), and its Chebyshev radii."""
        r = np.arange(-half, half + 1)
        dx, dy = np.meshgrid(r, r, indexing="ij")
        offsets = dx.ravel() * self.ground_strides[0] + dy.ravel()
        return offsets.astype(np.intp), np.maximum(abs(dx), abs(dy)).ravel()

    def interior_ground(self, grid: np.ndarray) -> np.ndarray:
        """The (E, X, Y) view of E stacked padded ground arrays (flat or not)."""
        q = self.ground_pad
        return grid.reshape(-1, *self.ground_shape)[:, q:q + self.size_x, q:q + self.size_y]

    def interior_vol(self, grid: np.ndarray) -> np.ndarray:
        """The (E, X, Y, Z) view of E stacked padded volume arrays (flat or not)."""
        p = self.vol_pad
        return grid.reshape(-1, *self.vol_shape)[:, p:p + self.size_x, p:p + self.size_y, p:p + self.size_z]
