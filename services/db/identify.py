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

Speed: a batch's encodings are compared with all known ones in blocks of matrix products and positions are
looked up in an x-sorted strip, so the per-sighting Python work is a few ``flatnonzero``/``argmin`` calls.
This stays exact for survivors created or moved within the batch because a survivor's encoding and position
are always one of the columns (an old survivor's initial value or a batch row's); only ownership changes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields

import numpy as np

from services.common.codec import FACE_ENCODING_DIM
from services.common.config import ConfigError

_CHUNK = 256  # batch rows per encoding-distance block against the far survivors
_STRIP_CELLS = 4.0  # half-width of the x-strip searched for near survivors (widened for long batches)


@dataclass(frozen=True)
class MatchConfig:
    """Thresholds of :func:`match`; see the module docstring for the rules they feed."""

    max_distance: float = 0.6  # encoding distance under which two faces are one person (dlib's convention)
    walk_speed_mps: float = 1.5  # fastest plausible walk of a survivor
    cell_m: float = 10.0  # metres per grid cell
    slack_cells: float = 1.5  # ground-projection error of one sighting, in cells
    position_only_cells: float = 2.0  # a faceless sighting matches a survivor only this close, whatever the gap
    track_ttl_s: float = 30.0  # a (uav_id, track_id) pair names the same survivor this long after its last sighting
    reacquaintance_s: float = 10.0  # seen again this long after the last reacquaintance: update position/emotion

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"{f.name}: must be a finite number, got {v!r}")
            if f.name in ("max_distance", "cell_m") and v <= 0:
                raise ConfigError(f"{f.name}: must be > 0, got {v!r}")
            if v < 0:
                raise ConfigError(f"{f.name}: must be >= 0, got {v!r}")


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
    enc_k = np.asarray(known.encoding, np.float32).reshape(-1, D)
    enc_b = batch.encoding
    sq_k = known.enc_sq if known.enc_sq is not None and len(known.enc_sq) == S0 else np.einsum("ij,ij->i", enc_k, enc_k)
    sq_b = np.einsum("ij,ij->i", enc_b, enc_b)
    has_k0, has_b = np.isfinite(sq_k), np.isfinite(sq_b)
    sq_col = np.concatenate([sq_k, sq_b])  # column -> squared norm of its encoding (old survivors, then batch rows)
    col_pos = np.concatenate([np.asarray(known.pos, np.float64).reshape(-1, 2), batch.pos])
    by_x = np.argsort(col_pos[:, 0], kind="stable")  # positions never change per column: a sorted strip
    xs, col_y = col_pos[by_x, 0], col_pos[:, 1]

    def encodings(cols: np.ndarray) -> np.ndarray:
        """The encodings of columns (an old survivor's row, or a batch row), without building one matrix."""
        out = np.empty((len(cols), D), np.float32)
        old = cols < S0
        out[old] = enc_k[cols[old]]
        out[~old] = enc_b[cols[~old] - S0]
        return out

    # Per-survivor state for up to S0 + B survivors; a survivor's encoding/position is a column index.
    last_seen = np.concatenate([known.last_seen, np.zeros(B)])
    last_reacq = np.concatenate([known.last_reacq, np.zeros(B)])
    ar = np.arange(S0)
    pos_src = np.concatenate([ar, np.full(B, -1)])
    enc_src = np.concatenate([np.where(has_k0, ar, -1), np.full(B, -1)])
    pos_owner = pos_src.copy()  # column -> survivor whose current position it is, or -1

    row, is_new, reacq = np.empty(B, np.int64), np.zeros(B, bool), np.zeros(B, bool)
    distance = np.full(B, np.nan, np.float32)
    how: list[str] = []
    maxd2 = np.float32(cfg.max_distance) ** 2
    po = cfg.position_only_cells
    walk, slack_m, cell_m = cfg.walk_speed_mps, cfg.slack_cells * cfg.cell_m, cfg.cell_m
    ttl, reacq_s, tracks = cfg.track_ttl_s, cfg.reacquaintance_s, dict(known.tracks)  # known stays intact on error
    times, uavs, tids, has_l = batch.time_s.tolist(), batch.uav_id.tolist(), batch.track_id.tolist(), has_b.tolist()
    n = S0

    # Spatial pruning of the face search (exact): a survivor can only match where it could have walked, so
    # one whose plausible reach stays under W cells for the whole batch is looked for in an x-strip around
    # the sighting (by its current position column, like the position rule); the others ("far": seen long
    # ago, reach > W) are compared by blocks of matrix products, as are all when pruning cannot pay.
    t_lo, t_hi = (float(batch.time_s.min()), float(batch.time_s.max())) if B else (0.0, 0.0)
    W = max(_STRIP_CELLS, (walk * (t_hi - t_lo) + slack_m) / cell_m + 1e-6)
    ls0 = np.asarray(known.last_seen, np.float64)
    reach0 = (walk * np.maximum.reduce([t_hi - ls0, ls0 - t_lo, np.full(S0, t_hi - t_lo)]) + slack_m) / cell_m
    far_s = np.flatnonzero(has_k0 & (reach0 > W))  # old survivors with a face searched exhaustively
    is_far = np.zeros(S0 + B, bool)
    is_far[far_s] = True
    enc_far, sq_far = enc_k[far_s], sq_k[far_s]  # an old survivor's encoding column is its own index
    far_adopted: list[int] = []  # far survivors that adopt a face during the batch (rare): checked one by one

    for c0 in range(0, B, _CHUNK):
        c1 = min(B, c0 + _CHUNK)
        q_rows = np.flatnonzero(has_b[c0:c1]) + c0
        q_at = np.full(c1 - c0, -1)
        q_at[q_rows - c0] = np.arange(len(q_rows))
        d2far = np.maximum(sq_b[q_rows, None] + sq_far[None, :] - 2.0 * (enc_b[q_rows] @ enc_far.T), 0.0)
        for i in range(c0, c1):
            t, has = times[i], has_l[i]
            x, y = batch.pos[i]
            if has:
                qv, qsq = enc_b[i], sq_b[i]
            s, kind, dist = -1, "new", math.nan
            key = (uavs[i], tids[i])
            ent = tracks.get(key) if key[1] != 0 else None
            if ent is not None and abs(t - ent[1]) <= ttl:
                src = enc_src[ent[0]]
                if has and src >= 0:
                    dv = max(float(qsq + sq_col[src] - 2.0 * float(encodings(np.array([src]))[0] @ qv)), 0.0)
                    if dv <= maxd2:
                        s, kind, dist = ent[0], "track", math.sqrt(dv)
                else:
                    s, kind = ent[0], "track"
            if s < 0 and has:
                # near: survivors whose current position is in the strip and who have a face
                strip = by_x[np.searchsorted(xs, x - W, "left"):np.searchsorted(xs, x + W, "right")]
                strip = strip[np.abs(col_y[strip] - y) <= W]
                own = pos_owner[strip]
                own = own[own >= 0]
                own = own[(enc_src[own] >= 0) & ~is_far[own]]
                e = enc_src[own]
                dv = np.maximum(qsq + sq_col[e] - 2.0 * (encodings(e) @ qv), 0.0)
                keep = dv < maxd2
                own, dv = own[keep], dv[keep]
                rf = d2far[q_at[i - c0]]
                hit = np.flatnonzero(rf < maxd2)
                if hit.size:  # far: still the owner of their (old) encoding column
                    own = np.concatenate([own, far_s[hit]])
                    dv = np.concatenate([dv, rf[hit]])
                if far_adopted:
                    fa = np.asarray(far_adopted)
                    fe = enc_src[fa]
                    fd = np.maximum(qsq + sq_col[fe] - 2.0 * (encodings(fe) @ qv), 0.0)
                    own, dv = np.concatenate([own, fa[fd < maxd2]]), np.concatenate([dv, fd[fd < maxd2]])
                if len(own):
                    dp = col_pos[pos_src[own]] - (x, y)
                    dc = np.sqrt(dp[:, 0] * dp[:, 0] + dp[:, 1] * dp[:, 1])
                    ok = dc * cell_m <= walk * np.abs(t - last_seen[own]) + slack_m
                    if ok.any():
                        own, dv = own[ok], dv[ok]
                        j = int(np.argmin(dv))  # ties: the first of the strip order, then far order
                        s, kind, dist = int(own[j]), "face", math.sqrt(float(dv[j]))
            if s < 0:
                cand = by_x[np.searchsorted(xs, x - po, "left"):np.searchsorted(xs, x + po, "right")]
                own = pos_owner[cand]
                keep = own >= 0
                if has:
                    keep &= enc_src[np.maximum(own, 0)] < 0
                cand, own = cand[keep], own[keep]
                if len(own):
                    dp = col_pos[cand] - (x, y)
                    dc = np.sqrt(dp[:, 0] * dp[:, 0] + dp[:, 1] * dp[:, 1])
                    ok = (dc <= po) & (dc * cell_m <= walk * np.abs(t - last_seen[own]) + slack_m)
                    if ok.any():
                        j = int(np.argmin(np.where(ok, dc, np.inf)))
                        s, kind = int(own[j]), "position"
            col = S0 + i
            if s < 0:
                s, n = n, n + 1
                last_seen[s] = last_reacq[s] = t
                pos_src[s], pos_owner[col] = col, s
                is_new[i] = reacq[i] = True
                if has:
                    enc_src[s] = col
            else:
                if has and enc_src[s] < 0:  # a faceless survivor adopts the first face that reaches it
                    enc_src[s] = col
                    if s < S0 and reach0[s] > W:
                        is_far[s] = True
                        far_adopted.append(s)
                if t > last_seen[s]:
                    last_seen[s] = t
                if t - last_reacq[s] >= reacq_s:
                    reacq[i] = True
                    last_reacq[s] = t
                    pos_owner[pos_src[s]] = -1
                    pos_src[s], pos_owner[col] = col, s
            if key[1] != 0:
                tracks[key] = (s, t)
            row[i], distance[i] = s, dist
            how.append(kind)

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
    if B:
        cutoff = float(batch.time_s.max()) - ttl
        for key in [key for key, (_, ts) in tracks.items() if ts < cutoff]:
            del tracks[key]
    known.tracks = tracks
    return Matches(row, is_new, reacq, distance, np.array(how, dtype=object))
