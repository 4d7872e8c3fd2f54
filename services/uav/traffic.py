"""The traffic shield: a UAV does not fly into a cube that another UAV could also fly into.

The world refuses both moves when two UAVs move into one free cube in the same step, and counts a
collision for each. The observation shield (``observe.blocked_moves``) cannot prevent that: with
the 3x3x3 cube a UAV sees its neighbours' cubes, not the cubes *their* next move reaches, so two
UAVs two cells apart never see each other coming. At the survey altitude these clashes are most of
the learned swarm's collisions (497 of 547 in one held-out episode at 150 UAVs).

The traffic shield reads what a swarm's traffic link would carry (the positions of the UAVs, as
Remote ID broadcasts them to every aircraft nearby) and forbids every move into a cube within one
cell of another UAV. Any two UAVs that could enter one cube are then both within one cell of it,
so each sees the other's cube as contested: no clash is possible, at the price of UAVs keeping
one cell apart (both yield; the move away is always free). It needs no intent exchange and no
round of negotiation, so it runs in one vectorised pass over the batch.

Trade-off: it is conservative (a UAV that would have stayed put still blocks the cubes around it)
and it needs the positions of all UAVs of a world in one batch (the in-process evaluation and
trainer have them; a UAV service sees only its own UAVs and does not use it).
"""

from __future__ import annotations

import numpy as np

from services.common.actions import DELTAS, HOVER

_NEIGHBOURS = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)


def contested_moves(pos: np.ndarray, shape: tuple[int, int, int], world: np.ndarray | None = None) -> np.ndarray:
    """(A, 11) True where the cube a move reaches lies within one cell (Chebyshev) of another UAV.

    ``pos`` holds the UAVs' integer (x, y, z) cells, ``shape`` the grid's (X, Y, Z); ``world`` the
    world index of each UAV when the batch holds several worlds (UAVs of different worlds never
    contest a cube). Hover is never contested. Moves that leave the grid read as uncontested (the
    observation shield blocks them as the boundary).
    """
    pos = np.asarray(pos, dtype=np.intp)
    A = len(pos)
    w = np.zeros(A, dtype=np.intp) if world is None else np.asarray(world, dtype=np.intp)
    n_worlds = int(w.max()) + 1 if A else 1
    X, Y, Z = shape
    # how many UAVs lie within one cell of each cube (a one-cell pad so that every sum stays inside)
    near = np.zeros((n_worlds, X + 4, Y + 4, Z + 4), dtype=np.int32)
    p = pos + 2
    for d in _NEIGHBOURS:
        np.add.at(near, (w, p[:, 0] + d[0], p[:, 1] + d[1], p[:, 2] + d[2]), 1)
    tgt = p[:, None, :] + DELTAS[None, :, :]
    # every target of a UAV is within one cell of the UAV itself: it counts once, not as another
    others = near[w[:, None], tgt[..., 0], tgt[..., 1], tgt[..., 2]] - 1
    contested = others > 0
    contested[:, HOVER] = False
    return contested
