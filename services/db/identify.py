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

_CHUNK = 256  # batch rows per encoding-distance block: memory ~ _CHUNK * (S + B) * 4 bytes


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
    N = S0 + B  # column space: the old survivors' values, then the batch rows'
    enc_b = batch.encoding
    has_b = np.isfinite(enc_b).all(axis=1)
    has_k0 = np.isfinite(known.encoding).all(axis=1)
    ecol = np.flatnonzero(np.concatenate([has_k0, has_b]))  # columns that carry an encoding, ascending
    ecol_of = np.full(N, -1)
    ecol_of[ecol] = np.arange(len(ecol))
    E = np.concatenate([known.encoding[has_k0], enc_b[has_b]]).astype(np.float32)
    E_sq = np.einsum("ij,ij->i", E, E)
    col_pos = np.concatenate([np.asarray(known.pos, np.float64).reshape(-1, 2), batch.pos])
    by_x = np.argsort(col_pos[:, 0], kind="stable")  # positions never change per column: a sorted strip
    xs = col_pos[by_x, 0]
    brow = np.cumsum(has_b) - 1  # batch row -> its row in E[S_enc:] (valid where has_b)
    S_enc = int(has_k0.sum())

    # Per-survivor state for up to S0 + B survivors; a survivor's encoding/position is a column index.
    last_seen = np.concatenate([known.last_seen, np.zeros(B)])
    last_reacq = np.concatenate([known.last_reacq, np.zeros(B)])
    ar = np.arange(S0)
    pos_src = np.concatenate([ar, np.full(B, -1)])
    enc_src = np.concatenate([np.where(has_k0, ar, -1), np.full(B, -1)])
    pos_owner = pos_src.copy()  # column -> survivor whose current position it is, or -1
    enc_owner = enc_src.copy()  # column -> survivor whose encoding it is, or -1

    row, is_new, reacq = np.empty(B, np.int64), np.zeros(B, bool), np.zeros(B, bool)
    distance = np.full(B, np.nan, np.float32)
    how: list[str] = []
    maxd2 = np.float32(cfg.max_distance) ** 2
    po = cfg.position_only_cells
    walk, slack_m, cell_m = cfg.walk_speed_mps, cfg.slack_cells * cfg.cell_m, cfg.cell_m
    ttl, reacq_s, tracks = cfg.track_ttl_s, cfg.reacquaintance_s, dict(known.tracks)  # known stays intact on error
    times, uavs, tids, has_l = batch.time_s.tolist(), batch.uav_id.tolist(), batch.track_id.tolist(), has_b.tolist()
    n = S0

    for c0 in range(0, B, _CHUNK):
        c1 = min(B, c0 + _CHUNK)
        # encoded columns that can own a survivor while this block runs: old ones and batch rows < c1
        Me = S_enc + int(has_b[:c1].sum())
        q0 = S_enc + int(has_b[:c0].sum())
        q = E[q0:Me]
        d2 = E_sq[q0:Me, None] + E_sq[None, :Me] - 2.0 * (q @ E[:Me].T)
        np.maximum(d2, 0.0, out=d2)
        for i in range(c0, c1):
            t, has = times[i], has_l[i]
            x, y = batch.pos[i]
            d2r = d2[brow[i] - (q0 - S_enc)] if has else None
            s, kind, dist = -1, "new", math.nan
            key = (uavs[i], tids[i])
            ent = tracks.get(key) if key[1] != 0 else None
            if ent is not None and abs(t - ent[1]) <= ttl:
                src = enc_src[ent[0]]
                if has and src >= 0:
                    dv = d2r[ecol_of[src]]
                    if dv <= maxd2:
                        s, kind, dist = ent[0], "track", math.sqrt(dv)
                else:
                    s, kind = ent[0], "track"
            if s < 0 and has:
                cand = np.flatnonzero(d2r < maxd2)
                own = enc_owner[ecol[cand]]
                keep = own >= 0
                cand, own = cand[keep], own[keep]
                if len(own):
                    dp = col_pos[pos_src[own]] - (x, y)
                    dc = np.sqrt(dp[:, 0] * dp[:, 0] + dp[:, 1] * dp[:, 1])
                    ok = dc * cell_m <= walk * np.abs(t - last_seen[own]) + slack_m
                    if ok.any():
                        cand, own = cand[ok], own[ok]
                        j = int(np.argmin(d2r[cand]))
                        s, kind, dist = int(own[j]), "face", math.sqrt(d2r[cand[j]])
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
                    enc_src[s], enc_owner[col] = col, s
            else:
                if has and enc_src[s] < 0:  # a faceless survivor adopts the first face that reaches it
                    enc_src[s], enc_owner[col] = col, s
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
    enc = np.full((n, FACE_ENCODING_DIM), np.nan, np.float32)
    enc[:S0] = known.encoding
    adopted = np.flatnonzero(enc_src[:n] >= S0)
    enc[adopted] = enc_b[enc_src[adopted] - S0]
    known.ids = np.concatenate([np.asarray(known.ids, np.int64), ids])
    known.pos = col_pos[pos_src[:n]]
    known.last_seen, known.last_reacq = last_seen[:n].copy(), last_reacq[:n].copy()
    known.encoding = enc
    if B:
        cutoff = float(batch.time_s.max()) - ttl
        for key in [key for key, (_, ts) in tracks.items() if ts < cutoff]:
            del tracks[key]
    known.tracks = tracks
    return Matches(row, is_new, reacq, distance, np.array(how, dtype=object))
