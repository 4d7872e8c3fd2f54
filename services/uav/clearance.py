"""The clearance shield: keep out of cubes next to drifting debris when it costs little value.

Debris drifts: each step a cube moves with chance ``debris_move_prob`` to one of its 26
neighbours (or stays), and a cube that lands on a UAV strikes it. Those strikes are nearly all the
collisions left once the observation shield and the traffic shield are on (every one of them, in
the held-out episodes of the look-map swarm at 50 UAVs). The observation shield only keeps a UAV
out of cubes that hold debris now; the strike comes from debris *next to* the cube it moves into.

A move is ``risky`` when a debris cube lies next to the cube it reaches. With the 5x5x5 cube
(``layers`` >= 2) a UAV sees the whole neighbourhood of every cube one move away; with 3x3x3 only
the part inside its cube (measured: that part is not enough to cut strikes). The observation's
obstacle channel does not tell debris from buildings, but their shapes do: a building is a column
standing on the ground, so an obstacle cell whose column inside the cube is obstacle all the way
down to the cube's floor is read as building or boundary, and a cell with free air somewhere below
it as debris. The ceiling (the boundary above the top level) is a building there, not debris.
Debris resting on a roof or on other debris reads as building: a rare miss, never a false alarm
that would cost a move.

The swarm keeps its learned choice unless a safe move is nearly as good: among the moves it may
take, the risky ones are dropped when the best safe one's Q value is within ``margin`` of the best
move's (``margin`` in the Q's own units, the discounted return). A margin of 0 is off; a huge
margin drops risky moves whenever a safe move is left (hover always is one). The trade-off: each
detour costs some coverage, so the margin is a dial between strikes and coverage.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

from services.common.actions import DELTAS
from services.env.observe import ObsLayout

_NEIGHBOURS = torch.tensor([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                            if (i, j, k) != (0, 0, 0)])


@functools.cache
def _neighbour_cells(layers: int) -> tuple[Tensor, Tensor]:
    """(11, 26) cube-cell indices of each move's target's neighbours (clamped inside the cube) and
    whether each lies inside the cube at all."""
    n = 2 * layers + 1
    off = torch.as_tensor(DELTAS)[:, None, :] + _NEIGHBOURS[None, :, :] + layers  # (11, 26, 3) in [-1, 2L+1]
    inside = ((off >= 0) & (off < n)).all(-1)
    off = off.clamp(0, n - 1)
    return (off[..., 0] * n + off[..., 1]) * n + off[..., 2], inside


def debris_cells(obs: Tensor, layout: ObsLayout, size_z: int) -> Tensor:
    """(A, (2L+1)^3) True where the UAV's cube shows an obstacle read as debris: an obstacle with free
    air somewhere below it in its column inside the cube, and below the grid's ceiling."""
    L, n = layout.layers, 2 * layout.layers + 1
    cube = obs[:, layout.slices["cube"]].reshape(len(obs), n, n, n, 3)[..., 0] > 0  # (A, x, y, z)
    # standing[..., k]: obstacle from the cube's floor up to level k (a building or the ground)
    standing = torch.cummin(cube.to(torch.uint8), dim=3).values.bool()
    z = torch.round(obs[:, layout.slices["position"].start + 2] * (size_z - 1)).long()
    level = z[:, None] + torch.arange(-L, L + 1)[None, :]  # (A, n): the grid level of each cube layer
    below_ceiling = (level < size_z)[:, None, None, :]
    return (cube & ~standing & below_ceiling).reshape(len(obs), -1)


def risky_moves(obs: Tensor, layout: ObsLayout, size_z: int) -> Tensor:
    """(A, 11) True where the cube a move reaches (hover: the UAV's own) has debris next to it."""
    debris = debris_cells(obs, layout, size_z)
    cells, inside = _neighbour_cells(layout.layers)
    return (debris[:, cells] & inside).any(-1)


def clearance(q: Tensor, blocked: Tensor, obs: Tensor, layout: ObsLayout, size_z: int, margin: float) -> Tensor:
    """``blocked`` with the risky moves added for the UAVs whose best safe move is within ``margin``
    of their best allowed move; ``blocked`` itself where no safe move is left or margin is 0."""
    if margin <= 0:
        return blocked
    risky = risky_moves(obs, layout, size_z) & ~blocked
    allowed = q.masked_fill(blocked, -torch.inf)
    best = allowed.max(dim=1).values
    safe_best = allowed.masked_fill(risky, -torch.inf).max(dim=1).values
    use = torch.isfinite(safe_best) & (safe_best >= best - margin)
    return blocked | (risky & use[:, None])
