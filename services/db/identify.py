"""Identification and reacquaintance: which known survivor, if any, a sighting shows.

Each sighting in a batch is resolved in arrival order by the first rule that applies:

1. **Track**: the UAV's tracker already named this person: ``(uav_id, track_id)`` (``track_id != 0``) was
   seen within ``track_ttl_s``. A tracker can swap IDs between two people, so when both sides carry a face
   encoding that is farther than ``max_distance`` the track is ignored and the face decides.
2. **Face**: the sighting's encoding is nearer than ``max_distance`` to a survivor's and the move is
   physically plausible: ``dist_cells * cell_m <= walk_speed_mps * |dt| + slack_cells * cell_m``. The
   nearest encoding wins.
3. **Position**: the nearest plausible survivor within ``position_only_cells``, but never a pair that both
   carry encodings: their faces were compared in rule 2 and disagreed.
4. **New** survivor otherwise.

The trade-off is false merges against duplicates. A false merge hides a person (the rescuers believe
someone already counted is the one they see), a duplicate only costs a second visit, so every rule leans
towards duplicates: faces must agree *and* the move must be walkable, and a faceless sighting, which
carries nothing but a noisy ground projection, only joins a survivor very close by whatever the time gap
(a long gap makes the walkable radius huge, and a crowd would then collapse into one person). A survivor
first seen without a face adopts the first encoding that reaches it.

A matched survivor's ``last_seen`` advances; its position (and, in the caller, its emotion) only moves at
*reacquaintance*, at most once per ``reacquaintance_s``, which bounds the database writes per person.

Speed: the rules are sequential (each sighting sees the survivors created, moved or given a face by the
earlier ones), so they run as one compiled loop (``identify_kernel.py``, numba) at a few microseconds per
sighting; numpy call overhead per row made the same loop ten times slower. Around it, what vectorises is
prepared here: positions in an x-sorted strip, and far survivors preselected by blocks of matrix products.
This stays exact for survivors created or moved within the batch because a survivor's encoding and position
are always one of the columns (an old survivor's initial value or a batch row's); only ownership changes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from services.common.codec import FACE_ENCODING_DIM
from services.common.config import check, setting
from services.db.identify_kernel import HOW, resolve

_CHUNK = 256  # batch rows per encoding-distance block against the far survivors
_STRIP_CELLS = 4.0  # half-width of the x-strip searched for near survivors (widened for long batches)
_PRESELECT_MARGIN = 1e-3  # relative slack of the float32 far preselection (its rounding is ~1e-6)


@dataclass(frozen=True)
class MatchConfig:
    """Thresholds of :func:`match`; see the module docstring for the rules they feed."""

    max_distance: float = setting(0.6, 1e-9, 1e9, doc="encodings nearer than this are one person (dlib's 0.6)")
    walk_speed_mps: float = setting(1.5, 0.0, 1e9, doc="fastest plausible walk of a survivor")
    cell_m: float = setting(10.0, 1e-9, 1e9, doc="metres per grid cell")
    slack_cells: float = setting(1.5, 0.0, 1e9, doc="ground-projection error of one sighting, in cells")
    position_only_cells: float = setting(2.0, 0.0, 1e9, doc="a faceless sighting matches only this close")
    track_ttl_s: float = setting(30.0, 0.0, 1e9, doc="a (uav, track) pair names one survivor this long")
    reacquaintance_s: float = setting(10.0, 0.0, 1e9, doc="seen again this long after: update position/emotion")

    def __post_init__(self) -> None:
        check(self)


@dataclass
class Known:
    """The survivors the database knows, as arrays; rows only ever get appended, so row indices are stable."""

    ids: np.ndarray  # (S,) int64 database primary keys (-1 until the caller fills them)
    pos: np.ndarray  # (S, 2) float64 position at last reacquaintance (cells)
    last_seen: np.ndarray  # (S,) float64 world time of the last sighting
    last_reacq: np.ndarray  # (S,) float64 world time of the last reacquaintance
    encoding: np.ndarray  # (S, 128) float32, NaN rows where no encoding is known yet
    tracks: dict[tuple[int, int], tuple[int, float]] = field(default_factory=dict)  # -> (row, time last seen)
    enc_sq: np.ndarray | None = None  # (S,) squared norms of the encodings (NaN: none), kept by match

    @classmethod
    def empty(cls) -> Known:
        return cls(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros(0),
                   np.zeros((0, FACE_ENCODING_DIM), np.float32), {})

    def __len__(self) -> int:
        return len(self.ids)


@dataclass
class Batch:
    """One batch of incoming sightings, in arrival order (dtypes are coerced on construction)."""

    pos: np.ndarray  # (B, 2) float64 cells
    time_s: np.ndarray  # (B,) float64 world time
    encoding: np.ndarray  # (B, 128) float32, NaN rows where a sighting has no face encoding
    uav_id: np.ndarray  # (B,) int64
    track_id: np.ndarray  # (B,) int64; 0 = no track

    def __post_init__(self) -> None:
        self.pos = np.asarray(self.pos, np.float64).reshape(-1, 2)
        self.time_s = np.asarray(self.time_s, np.float64).reshape(-1)
        self.encoding = np.asarray(self.encoding, np.float32).reshape(-1, FACE_ENCODING_DIM)
        self.uav_id = np.asarray(self.uav_id, np.int64).reshape(-1)
        self.track_id = np.asarray(self.track_id, np.int64).reshape(-1)
        b = len(self.pos)
        if not len(self.time_s) == len(self.encoding) == len(self.uav_id) == len(self.track_id) == b:
            raise ValueError("Batch: all fields must have the same number of rows")

    def __len__(self) -> int:
        return len(self.pos)


@dataclass
class Matches:
    """Per sighting of a batch: which survivor row it names and how it was decided."""

    row: np.ndarray  # (B,) int64 row in the updated Known; rows >= the old len(known) are new survivors
    new: np.ndarray  # (B,) bool: this sighting created its survivor
    reacquainted: np.ndarray  # (B,) bool: this sighting updates its survivor's position and emotion
    distance: np.ndarray  # (B,) float32 encoding distance to the survivor when both had one (face/track), else NaN
    how: np.ndarray  # (B,) object: "new", "track", "face" or "position"


def match(known: Known, batch: Batch, cfg: MatchConfig,
          new_ids: Callable[[int], np.ndarray] | None = None) -> Matches:
    """Resolve every sighting of ``batch`` to a survivor, updating ``known`` in place.

    New survivors get ids from ``new_ids(n)`` (called once) or -1 placeholders for the caller to fill via
    ``known.ids[rows] = ...``. Later sightings of the batch see the survivors created by earlier ones.
    Track entries older than the batch's latest time minus ``track_ttl_s`` are dropped afterwards (this
    assumes world time runs roughly forward across batches).
    """
    S0, B = len(known), len(batch)
    D = FACE_ENCODING_DIM
    enc_k = np.ascontiguousarray(known.encoding, np.float32).reshape(-1, D)
    enc_b, times = np.ascontiguousarray(batch.encoding), np.ascontiguousarray(batch.time_s)
    sq_k = known.enc_sq if known.enc_sq is not None and len(known.enc_sq) == S0 else np.einsum("ij,ij->i", enc_k, enc_k)
    sq_b = np.einsum("ij,ij->i", enc_b, enc_b)
    has_k0, has_b = np.isfinite(sq_k), np.isfinite(sq_b)
    col_pos = np.concatenate([np.asarray(known.pos, np.float64).reshape(-1, 2), batch.pos])  # old rows, then batch
    by_x = np.argsort(col_pos[:, 0], kind="stable")  # positions never change per column: a sorted strip
    xs, ys = np.ascontiguousarray(col_pos[by_x, 0]), np.ascontiguousarray(col_pos[by_x, 1])

    # Per-survivor state for up to S0 + B survivors; a survivor's encoding/position is a column index.
    last_seen = np.concatenate([np.asarray(known.last_seen, np.float64), np.zeros(B)])
    last_reacq = np.concatenate([np.asarray(known.last_reacq, np.float64), np.zeros(B)])
    ar = np.arange(S0, dtype=np.int64)
    pos_src = np.concatenate([ar, np.full(B, -1, np.int64)])
    enc_src = np.concatenate([np.where(has_k0, ar, -1), np.full(B, -1, np.int64)])
    pos_owner = pos_src.copy()  # column -> survivor whose current position it is, or -1
    track_of, tr_keys, tr_row, tr_time = _track_slots(known.tracks, batch)

    # Spatial pruning of the face search (exact): a survivor can only match where it could have walked, so
    # one whose plausible reach stays under W cells for the whole batch is looked for in an x-strip around
    # the sighting (by its current position column, like the position rule); the others ("far": seen long
    # ago, reach > W) are preselected by blocks of matrix products.
    walk, slack_m, cell_m = cfg.walk_speed_mps, cfg.slack_cells * cfg.cell_m, cfg.cell_m
    t_lo, t_hi = (float(batch.time_s.min()), float(batch.time_s.max())) if B else (0.0, 0.0)
    W = max(_STRIP_CELLS, (walk * (t_hi - t_lo) + slack_m) / cell_m + 1e-6)
    ls0 = last_seen[:S0]
    reach0 = (walk * np.maximum.reduce([t_hi - ls0, ls0 - t_lo, np.full(S0, t_hi - t_lo)]) + slack_m) / cell_m
    far_s = np.flatnonzero(has_k0 & (reach0 > W))  # old survivors with a face searched exhaustively
    is_far = np.zeros(S0 + B, bool)
    is_far[far_s] = True
    far_ptr, far_idx = _far_candidates(enc_b, sq_b, enc_k[far_s], sq_k[far_s], far_s, cfg.max_distance)

    row, is_new, reacq = np.empty(B, np.int64), np.zeros(B, bool), np.zeros(B, bool)
    distance = np.full(B, np.nan, np.float32)
    how = np.zeros(B, np.int8)
    n = resolve(enc_k, enc_b, has_b, col_pos, by_x, xs, ys, times, track_of, tr_row, tr_time,
                far_ptr, far_idx, reach0 > W, last_seen, last_reacq, pos_src, enc_src, pos_owner, is_far,
                float(cfg.max_distance) ** 2, float(cfg.position_only_cells), float(walk), float(slack_m),
                float(cell_m), float(cfg.track_ttl_s), float(cfg.reacquaintance_s), float(W),
                row, is_new, reacq, distance, how)

    k = n - S0
    ids = np.full(k, -1, np.int64) if new_ids is None else np.asarray(new_ids(k), np.int64).reshape(-1)
    if len(ids) != k:
        raise ValueError(f"new_ids({k}) returned {len(ids)} ids")
    enc = np.concatenate([enc_k, np.full((k, D), np.nan, np.float32)])
    adopted = np.flatnonzero(enc_src[:n] >= S0)  # new survivors' faces, and old faceless ones that got one
    enc[adopted] = enc_b[enc_src[adopted] - S0]
    sq = np.concatenate([sq_k, np.full(k, np.nan, np.float32)])
    sq[adopted] = sq_b[enc_src[adopted] - S0]
    known.ids = np.concatenate([np.asarray(known.ids, np.int64), ids])
    known.pos = col_pos[pos_src[:n]]
    known.last_seen, known.last_reacq = last_seen[:n].copy(), last_reacq[:n].copy()
    known.encoding, known.enc_sq = enc, sq
    tracks = dict(known.tracks)
    for key, r, ts in zip(tr_keys, tr_row.tolist(), tr_time.tolist(), strict=True):
        if r >= 0:
            tracks[key] = (r, ts)
    if B:
        cutoff = t_hi - cfg.track_ttl_s
        for key in [key for key, (_, ts) in tracks.items() if ts < cutoff]:
            del tracks[key]
    known.tracks = tracks
    return Matches(row, is_new, reacq, distance, HOW[how])


def _track_slots(tracks: dict[tuple[int, int], tuple[int, float]], batch: Batch):
    """The batch's (uav_id, track_id) pairs as small integers, for the compiled loop.

    Returns ``track_of`` (per row: its slot, -1 without a track), the slots' keys, and per slot the known
    survivor row (-1: none) and time last seen, which the loop updates.
    """
    slot: dict[tuple[int, int], int] = {}
    track_of = np.full(len(batch), -1, np.int64)
    for i, key in enumerate(zip(batch.uav_id.tolist(), batch.track_id.tolist(), strict=True)):
        if key[1] != 0:
            track_of[i] = slot.setdefault(key, len(slot))
    ents = [tracks.get(key, (-1, math.nan)) for key in slot]
    tr_row = np.array([e[0] for e in ents], np.int64)
    tr_time = np.array([e[1] for e in ents], np.float64)
    return track_of, list(slot), tr_row, tr_time


def _far_candidates(enc_b: np.ndarray, sq_b: np.ndarray, enc_far: np.ndarray, sq_far: np.ndarray,
                    far_s: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Per batch row, the far survivors whose encoding may be nearer than ``max_distance``, in far order.

    A CSR pair: row ``i``'s candidates are ``far_idx[far_ptr[i]:far_ptr[i + 1]]``. The float32 products
    only preselect, with a margin well above their rounding error; the compiled loop recomputes every
    candidate's distance exactly.
    """
    B = len(enc_b)
    rows, cols = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    if len(far_s):
        lim, keep = np.float32(max_distance) ** 2, np.float32(1.0 - _PRESELECT_MARGIN)
        for c0 in range(0, B, _CHUNK):
            q = np.flatnonzero(np.isfinite(sq_b[c0:c0 + _CHUNK])) + c0
            g = enc_b[q] @ enc_far.T  # in place from here: d2 - margin * (|q|^2 + |f|^2) = keep * (...) - 2 q.f
            g *= -2.0
            g += keep * sq_b[q, None]
            g += keep * sq_far[None, :]
            r, c = np.nonzero(g < lim)  # row-major: rows ascending, then far order
            rows.append(q[r])
            cols.append(far_s[c])
    far_ptr = np.concatenate([[0], np.cumsum(np.bincount(np.concatenate(rows), minlength=B))]).astype(np.int64)
    return far_ptr, np.concatenate(cols).astype(np.int64)
