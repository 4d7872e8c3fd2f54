"""The traffic shield: a UAV does not fly into a cube that another UAV has the right of way to.

The world refuses both moves when two UAVs move into one free cube in the same step, and counts a
collision for each. The observation shield (``observe.blocked_moves``) cannot prevent that: with
the 3x3x3 cube a UAV sees its neighbours' cubes, not the cubes *their* next move reaches, so two
UAVs two cells apart never see each other coming. At the survey altitude these clashes are most of
the learned swarm's collisions (497 of 547 in one held-out episode at 150 UAVs).

The traffic shield reads what a swarm's traffic link would carry (the positions of the UAVs, as
Remote ID broadcasts them to every aircraft nearby) and gives every cube one UAV with the right of
way: of the UAVs within one cell of a cube (the only ones that can enter it this step), the one
whose cell ranks first. The others do not move into it. Any two UAVs that could enter one cube see
the same candidates, so at most one of them may: no clash is possible, and no negotiation round
is needed (one vectorised pass over the batch). The rank is a fixed hash of the UAV's cell, so
the right of way favours no direction of the map.

Trade-off: it is conservative (the UAV with the right of way may hover or go elsewhere, and the
others yielded for nothing), and it needs the positions of all UAVs of a world in one batch (the
in-process evaluation has them; a UAV service sees only its own UAVs and does not use it).
"""

from __future__ import annotations

import threading

import numpy as np

from services.common.actions import DELTAS, HOVER

_NEIGHBOURS = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)


def _rank(pos: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """A distinct rank per cell: Knuth's multiplicative hash of the flat index (a bijection mod 2^32)."""
    X, Y, Z = shape
    flat = (pos[:, 0] * Y + pos[:, 1]) * Z + pos[:, 2]
    return (flat.astype(np.uint64) * np.uint64(2654435761)) % np.uint64(2**32)


def contested_moves(pos: np.ndarray, shape: tuple[int, int, int], world: np.ndarray | None = None) -> np.ndarray:
    """(A, 11) True where the cube a move reaches has another UAV with the right of way: one within
    one cell (Chebyshev) of it whose cell ranks before this UAV's.

    ``pos`` holds the UAVs' integer (x, y, z) cells (distinct within a world), ``shape`` the grid's
    (X, Y, Z); ``world`` the world index of each UAV when the batch holds several worlds (UAVs of
    different worlds never contest a cube). Hover is never contested. Moves that leave the grid
    read as uncontested (the observation shield blocks them as the boundary).

    The first rank near each cube is gathered in a padded grid kept between calls (one per thread)
    and only the 27 A cells written are reset afterwards: filling a fresh grid every step cost more
    than the rest of the shield (a 6x faster shield at 150 UAVs on the paper preset).
    """
    pos = np.asarray(pos, dtype=np.intp)
    A = len(pos)
    w = np.zeros(A, dtype=np.intp) if world is None else np.asarray(world, dtype=np.intp)
    n_worlds = int(w.max()) + 1 if A else 1
    X, Y, Z = shape
    rank = _rank(pos, shape)
    strides = np.array([(Y + 4) * (Z + 4), Z + 4, 1])
    first = _scratch((n_worlds, X + 4, Y + 4, Z + 4))
    at = w * ((X + 4) * strides[0]) + (pos + 2) @ strides  # each UAV's cell in the padded grids
    near = (at[:, None] + (_NEIGHBOURS @ strides)[None, :]).ravel()
    try:
        np.minimum.at(first, near, np.repeat(rank, len(_NEIGHBOURS)))
        # every target of a UAV is within one cell of the UAV itself, so first <= its own rank
        contested = first[at[:, None] + (DELTAS @ strides)[None, :]] < rank[:, None]
    finally:
        first[near] = _NOBODY
    contested[:, HOVER] = False
    return contested


_NOBODY = np.iinfo(np.uint64).max
_local = threading.local()


def _scratch(shape: tuple[int, ...]) -> np.ndarray:
    """A flat grid of ``shape`` holding ``_NOBODY`` everywhere, this thread's own, reused between calls."""
    grid = getattr(_local, "grid", None)
    if grid is None or _local.shape != shape:
        _local.grid, _local.shape = np.full(int(np.prod(shape)), _NOBODY, dtype=np.uint64), shape
    return _local.grid
