"""The 11 discrete actions of a UAV and the check that a batch of them is valid.

Axes: x grows to the right, y grows forward, z grows up. The four diagonals move in the
horizontal plane only, as in the paper.
"""

from __future__ import annotations

import numpy as np

ACTION_NAMES: tuple[str, ...] = (
    "up", "down", "forward", "backward", "left", "right",
    "forward_left", "forward_right", "backward_left", "backward_right", "hover",
)
N_ACTIONS = len(ACTION_NAMES)
HOVER = ACTION_NAMES.index("hover")

#: DELTAS[a] is the (dx, dy, dz) move of action a.
DELTAS = np.array(
    [
        (0, 0, 1), (0, 0, -1), (0, 1, 0), (0, -1, 0), (-1, 0, 0), (1, 0, 0),
        (-1, 1, 0), (1, 1, 0), (-1, -1, 0), (1, -1, 0), (0, 0, 0),
    ],
    dtype=np.intp,
)


def check_actions(actions: object, n_agents: int) -> np.ndarray:
    """Return ``actions`` as an intp array of shape (n_agents,), or raise ``ValueError`` saying why.

    Floats are accepted only when they are whole numbers (a policy's argmax cast to float is fine;
    0.5 or NaN is a bug upstream and must not be truncated silently).
    """
    arr = np.asarray(actions)
    if arr.shape != (n_agents,):
        raise ValueError(f"actions: expected shape ({n_agents},), got {arr.shape}")
    kind = arr.dtype.kind
    if kind in "iu":
        out = arr.astype(np.intp, copy=False)
    elif kind == "f":
        if not np.isfinite(arr).all():
            raise ValueError("actions: NaN or infinite values")
        if (arr != np.round(arr)).any():
            raise ValueError("actions: non-integer values")
        out = arr.astype(np.intp)
    elif kind == "b":
        raise ValueError("actions: expected integers, got booleans")
    else:
        raise ValueError(f"actions: expected integers, got dtype {arr.dtype}")
    if n_agents and (out.min() < 0 or out.max() >= N_ACTIONS):
        bad = out[(out < 0) | (out >= N_ACTIONS)][0]
        raise ValueError(f"actions: {bad} is out of range [0, {N_ACTIONS - 1}]")
    return out
