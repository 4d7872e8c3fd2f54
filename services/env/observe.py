"""What a UAV observes, built for all UAVs at once from the world's flat grids.

One observation is a flat float32 vector made of four named segments (``ObsLayout``):

- ``cube``: the (2L+1)^3 cubes around the UAV, ordered by (dx, dy, dz) with dz fastest, each with
  three channels (obstacle, survivor, other UAV). The boundary, the ground and buildings are
  obstacles, and so is debris. Survivors walk on the ground (z = 0), so a UAV sees them in its
  cube only when flying at most L levels high; higher up, its camera finds them instead.
- ``window``: the (2W+1)^2 egocentric window of the shared ground reward map, each value divided
  by ``initial_cell_reward + max_steps`` (so in [0, 1]); buildings and cells outside the grid = -1.
- ``looks`` (only when ``look_window`` V > 0): the (2V+1)^2 egocentric window of the look map: per
  ground cell, the chance that a survivor standing there would still be missed by every camera
  look so far (1 before any look, times ``1 - p(d)`` at each look from distance d); -1 for
  buildings and outside. Coverage says where a UAV has been; this says how well the cameras saw.
- ``summary``: the reward map averaged over C x C blocks of the whole ground, same scale, -1 for a
  block with no free ground. It is the same for every UAV and gives a sense of where work is left.
- ``position``: the UAV's own position divided by (X-1, Y-1, Z-1).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from services.common.actions import DELTAS, HOVER, N_ACTIONS
from services.env.config import WorldConfig

UP, DOWN = 0, 1  # action indices of the vertical moves (DELTAS)

# bits of the volume's cell code
BOUNDARY, BUILDING, DEBRIS, SURVIVOR, UAV = 1, 2, 4, 8, 16
OBSTACLE = BOUNDARY | BUILDING | DEBRIS

#: CHANNELS[code] = (obstacle, survivor, uav) as float32, for any cell code.
CHANNELS = np.stack(
    [(np.arange(32) & OBSTACLE) > 0, (np.arange(32) & SURVIVOR) > 0, (np.arange(32) & UAV) > 0], axis=1
).astype(np.float32)


@dataclass(frozen=True)
class ObsLayout:
    """Where each segment lies in the flat observation vector."""

    layers: int
    window: int
    summary: int
    looks: int = 0  # V; 0 = no look-map segment

    @property
    def cube_cells(self) -> int:
        return (2 * self.layers + 1) ** 3

    @property
    def sizes(self) -> dict[str, int]:
        sizes = {"cube": 3 * self.cube_cells, "window": (2 * self.window + 1) ** 2}
        if self.looks:
            sizes["looks"] = (2 * self.looks + 1) ** 2
        return {**sizes, "summary": self.summary ** 2, "position": 3}

    @property
    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, size in self.sizes.items():
            out[name] = slice(start, start + size)
            start += size
        return out

    @property
    def size(self) -> int:
        return sum(self.sizes.values())

    @classmethod
    def of(cls, cfg: WorldConfig) -> ObsLayout:
        return cls(cfg.layers, cfg.reward_window, cfg.summary_cells, cfg.look_window)

    def unflatten(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Split observations (..., size) into named segments; the cube as (..., (2L+1)^3, 3)."""
        parts = {name: obs[..., s] for name, s in self.slices.items()}
        parts["cube"] = parts["cube"].reshape(*obs.shape[:-1], self.cube_cells, 3)
        return parts


def build_observations(
    code: np.ndarray, uav_v: np.ndarray, cube_offsets: np.ndarray,
    stamp_windows: np.ndarray, env: np.ndarray, xy: np.ndarray, t: int, value_scale: float,
    summary: np.ndarray, pos_scaled: np.ndarray, out: np.ndarray | None = None,
    look_windows: np.ndarray | None = None,
) -> np.ndarray:
    """Observations (A, size) of UAVs at volume indices ``uav_v`` and ground cells ``xy``.

    ``stamp_windows`` is a sliding-window view of the padded ground maps' step of last coverage,
    indexed by world and interior cell (the map's value is ``t - stamp``; buildings and padding
    hold a huge stamp so that their value clips to -1). ``summary`` is one row for all UAVs, or one
    row per UAV. ``look_windows``, when given, is the same kind of view of the padded look maps.
    """
    A = len(uav_v)
    cells = code[uav_v[:, None] + cube_offsets]
    cells[:, len(cube_offsets) // 2] &= ~np.uint8(UAV)  # the centre cell holds the UAV itself
    cube = np.take(CHANNELS, cells, axis=0).reshape(A, -1)
    window = stamp_windows[env, xy[:, 0], xy[:, 1]].reshape(A, -1)
    np.subtract(t, window, out=window)
    window *= np.float32(value_scale)
    np.maximum(window, -1.0, out=window)
    parts = [cube, window, np.broadcast_to(summary, (A, summary.shape[-1])), pos_scaled]
    if look_windows is not None:
        parts.insert(2, look_windows[env, xy[:, 0], xy[:, 1]].reshape(A, -1))
    if out is None:
        return np.concatenate(parts, axis=1, dtype=np.float32)
    return np.concatenate(parts, axis=1, out=out, casting="same_kind")


@functools.cache
def move_channels(layout: ObsLayout) -> tuple[np.ndarray, np.ndarray]:
    """Indices into the flat observation of the obstacle and UAV channels of the cube each of the
    11 actions moves into (hover: the UAV's own cube)."""
    L, n = layout.layers, 2 * layout.layers + 1
    cell = ((DELTAS[:, 0] + L) * n + (DELTAS[:, 1] + L)) * n + (DELTAS[:, 2] + L)
    start = layout.slices["cube"].start
    return start + 3 * cell, start + 3 * cell + 2


def blocked_moves(obs, layout: ObsLayout):
    """(..., 11) True where the cube an action moves into holds an obstacle or another UAV.

    Works on numpy arrays and torch tensors alike (the baselines use the one, the learner the
    other). Such a move would be refused and penalised; hover is never blocked. It reads only
    the UAV's own observation, so a policy masked by it needs no extra knowledge of the world.
    """
    obstacle, uav = move_channels(layout)
    blocked = (obs[..., obstacle] > 0) | (obs[..., uav] > 0)
    blocked[..., HOVER] = False
    return blocked


#: outside the altitude band, the moves left: toward the band, or hover (never blocked)
_ONLY_UP = np.ones(N_ACTIONS, dtype=bool)
_ONLY_UP[[UP, HOVER]] = False
_ONLY_DOWN = np.ones(N_ACTIONS, dtype=bool)
_ONLY_DOWN[[DOWN, HOVER]] = False


def band_moves(obs, layout: ObsLayout, size_z: int, band: tuple[int, int]):
    """(..., 11) True for the moves the altitude band ``(lo, hi)`` forbids. Inside the band: up at
    ``hi`` and down at ``lo``. Below it every move but up (and hover), above it every move but down
    (and hover): a UAV that starts outside the band goes straight to it, as greedy and lawnmower
    climb to their survey altitude first, and waits (hovers) while that way is blocked.

    Works on numpy arrays and torch tensors alike, and reads only the UAV's own position (the
    observation's last segment), like ``blocked_moves``.
    """
    z = obs[..., layout.slices["position"].start + 2] * (size_z - 1)
    lo, hi = band
    out = obs[..., :N_ACTIONS] != obs[..., :N_ACTIONS]  # all False, in obs's library
    out[..., UP] = z >= hi - 0.5
    out[..., DOWN] = z <= lo + 0.5
    only_up, only_down = ((r if isinstance(obs, np.ndarray) else obs.new_tensor(r).bool())
                          for r in (_ONLY_UP, _ONLY_DOWN))
    below, above = (z < lo - 0.5)[..., None], (z > hi + 0.5)[..., None]
    return (out & ~below & ~above) | (only_up & below) | (only_down & above)


def forbidden_moves(obs, layout: ObsLayout, size_z: int, shield: bool = True, band: tuple = ()):
    """(..., 11) the moves a learned policy never takes nor bootstraps from: those the observation
    shows blocked (with ``shield``) and those the altitude ``band`` forbids; None when neither is on."""
    blocked = blocked_moves(obs, layout) if shield else None
    if band:
        moves = band_moves(obs, layout, size_z, band)
        blocked = moves if blocked is None else blocked | moves
    return blocked
