"""The survivors of one mission: identified from sightings, scored, alerted; in memory and in the database.

Identification (``identify.match``) needs every known survivor's face, position and clock at hand,
so they live here as arrays (``Known`` plus the per-survivor columns of ``Roster``), loaded from the
database when the ingester starts and kept in step with it afterwards: every change made here goes
into the caller's open transaction, and if that transaction fails the caller reloads (the database
is the truth). For a batch of sightings, ``apply``:

1. identifies each sighting (track, face, position, else a new survivor);
2. updates the survivors it touched: ``last_seen`` always; position and emotion (smoothed, see
   ``priority.smooth_emotion``) only on reacquaintance; sightings, reacquaintances, the farthest
   move from the first position (for immobility);
3. stores new survivors, updated rows, first face encodings, the sightings themselves and each
   survivor's latest face thumbnail (``survivor_faces``, replaced by a newer one);
4. re-scores the touched survivors and raises an alert for each that reached the threshold and has
   no open or acknowledged alert and was not resolved.

``refresh`` re-scores everyone as world time passes (time since last seen grows without sightings).
"""

from __future__ import annotations

import json
import logging
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from sqlalchemy import bindparam, func, insert, select, update
from sqlalchemy.orm import Session

from services.common import codec
from services.common.logs import event
from services.db import models as m
from services.db import priority as prio
from services.db.identify import Batch, Known, MatchConfig, match
from services.db.priority import PriorityConfig

log = logging.getLogger("dreus.db.survivors")
IN_CHUNK = 500  # ids per IN (...) query: under SQLite's bound-parameter limit


@dataclass
class Roster:
    """Per-survivor columns beyond what matching needs, row-aligned with ``Known``."""

    first_seen: np.ndarray = field(default_factory=lambda: np.zeros(0))
    first_pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    max_disp: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sightings: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    reacq: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    emotion: np.ndarray = field(default_factory=lambda: np.full((0, len(codec.EMOTIONS)), np.nan))
    priority: np.ndarray = field(default_factory=lambda: np.zeros(0))
    enc_saved: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def grow(self, n: int) -> None:
        """Append ``n`` blank rows (filled by the caller)."""
        for name, blank in (("first_seen", 0.0), ("max_disp", 0.0), ("sightings", 0), ("reacq", 0),
                            ("priority", 0.0), ("enc_saved", False)):
            old = getattr(self, name)
            setattr(self, name, np.concatenate([old, np.full(n, blank, dtype=old.dtype)]))
        self.first_pos = np.concatenate([self.first_pos, np.zeros((n, 2))])
        self.emotion = np.concatenate([self.emotion, np.full((n, len(codec.EMOTIONS)), np.nan)])


SIGHTING_COLS = ("write_id", "mission", "survivor_id", "uav_id", "tick", "time_s", "x", "y", "confidence",
                  "emotion_scores", "track_id", "matched_by", "face_distance", "reacquainted", "received_at")


def insert_raw(conn, dialect: str, table: str, columns: tuple[str, ...], rows: list[tuple]) -> None:
    """``executemany`` of already-converted values, past SQLAlchemy's per-row parameter processing.

    For the hottest insert only (sightings: thousands a second): at that rate SQLAlchemy's bind
    processing (JSON, datetime) cost as much CPU as SQLite itself. Values must be in the driver's
    form: JSON as text, datetimes as SQLite's text format (a datetime object for PostgreSQL).
    """
    mark = "?" if dialect == "sqlite" else "%s"
    conn.exec_driver_sql(f"INSERT INTO {table} ({', '.join(columns)}) VALUES ({', '.join([mark] * len(columns))})",
                         rows)



class Survivors:
    """The people one mission's database knows, as arrays for identification (see the module docstring)."""

    def __init__(self, mission: str, match_cfg: MatchConfig, priority_cfg: PriorityConfig,
                 counts: Counter[str] | None = None) -> None:
        self.mission, self.match_cfg, self.priority_cfg = mission, match_cfg, priority_cfg
        self.counts: Counter[str] = counts if counts is not None else Counter()
        self.known, self.roster = Known.empty(), Roster()
        self.severe = np.zeros((0, 2))  # ground cells of buildings assessed severe
        self.next_id, self.now_s = 1, 0.0
        self.notifier = None  # a webhooks.Notifier: new alerts are queued for the webhooks in their transaction
        self.track_changes = False  # True while consoles listen: rows touched by sightings are kept for them
        self.touched: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self.known)

    def load(self, s: Session) -> None:
        """Rebuild everything from the database (in ``s``)."""
        surv = s.execute(select(m.Survivor).where(m.Survivor.mission == self.mission)
                         .order_by(m.Survivor.id)).scalars().all()
        encodings = s.execute(select(m.SurvivorEncoding.survivor_id, m.SurvivorEncoding.encoding).join(
            m.Survivor, m.Survivor.id == m.SurvivorEncoding.survivor_id).where(
            m.Survivor.mission == self.mission)).all()
        severe = s.execute(select(m.Building.x, m.Building.y).where(
            m.Building.mission == self.mission, m.Building.severity == "severe")).all()
        self.next_id = (s.execute(select(func.max(m.Survivor.id))).scalar() or 0) + 1
        self.known, self.roster = Known.empty(), Roster()
        n = len(surv)
        if n:
            k = self.known
            k.ids = np.array([r.id for r in surv], dtype=np.int64)
            k.pos = np.array([[r.x, r.y] for r in surv], dtype=np.float64)
            k.last_seen = np.array([r.last_seen_s for r in surv], dtype=np.float64)
            k.last_reacq = np.array([r.last_reacq_s for r in surv], dtype=np.float64)
            k.encoding = np.full((n, codec.FACE_ENCODING_DIM), np.nan, dtype=np.float32)
            row_of = {r.id: i for i, r in enumerate(surv)}
            for sid, blob in encodings:
                k.encoding[row_of[sid]] = np.frombuffer(blob, dtype="<f4")
            ro = self.roster
            ro.grow(n)
            ro.first_seen[:] = [r.first_seen_s for r in surv]
            ro.first_pos[:] = [[r.first_x, r.first_y] for r in surv]
            ro.max_disp[:] = [r.max_disp for r in surv]
            ro.sightings[:] = [r.sightings for r in surv]
            ro.reacq[:] = [r.reacquaintances for r in surv]
            ro.priority[:] = [r.priority for r in surv]
            ro.enc_saved[:] = [r.has_encoding for r in surv]
            for i, r in enumerate(surv):
                if r.emotion_scores:
                    ro.emotion[i] = r.emotion_scores
        self.severe = np.array(severe, dtype=np.float64).reshape(-1, 2)

    def add_severe(self, cells: list[tuple[int, int]]) -> None:
        """Buildings newly assessed severe: nearness to them raises priority."""
        if cells:
            self.severe = np.concatenate([self.severe, np.array(cells, dtype=np.float64)])

    def _new_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        self.next_id += n
        return ids

    def apply(self, s: Session, msgs: list) -> int:
        """Identify a batch of sightings, store them and the survivors they touched (new, moved,
        re-scored) in the open transaction ``s``, raise the alerts that became due. Returns the
        batch's latest tick (0 for none)."""
        if not msgs:
            return 0
        B, E = len(msgs), codec.FACE_ENCODING_DIM
        pos = np.array([[g.x, g.y] for g in msgs], dtype=np.float64)
        t = np.array([g.time_s for g in msgs], dtype=np.float64)
        enc = np.full((B, E), np.nan, dtype=np.float32)
        for i, g in enumerate(msgs):
            if g.encoding:
                enc[i] = g.encoding
        batch = Batch(pos=pos, time_s=t, encoding=enc, uav_id=np.array([g.uav_id for g in msgs], dtype=np.int64),
                      track_id=np.array([g.track_id for g in msgs], dtype=np.int64))
        old_n = len(self.known)
        res = match(self.known, batch, self.match_cfg, new_ids=self._new_ids)
        k, ro, rows = self.known, self.roster, res.row
        ro.grow(len(k) - old_n)
        made = np.flatnonzero(res.new)
        ro.first_seen[rows[made]], ro.first_pos[rows[made]] = t[made], pos[made]
        np.add.at(ro.sightings, rows, 1)
        np.add.at(ro.reacq, rows[res.reacquainted & ~res.new], 1)
        np.maximum.at(ro.max_disp, rows, np.linalg.norm(pos - ro.first_pos[rows], axis=1))
        self._smooth(rows, res.reacquainted, msgs)
        self.now_s = max(self.now_s, float(t.max()))
        touched = np.unique(rows)
        self._score(touched)
        if self.track_changes:
            self.touched.append(touched)
        new_rows, old_rows = touched[touched >= old_n], touched[touched < old_n]
        conn = s.connection()
        enc_new = touched[~ro.enc_saved[touched] & ~np.isnan(k.encoding[touched, 0])]
        ro.enc_saved[enc_new] = True
        if new_rows.size:
            conn.execute(insert(m.Survivor.__table__), self._survivor_rows(new_rows, full=True))
        if old_rows.size:
            T = m.Survivor.__table__
            cols = {c: bindparam(f"v_{c}") for c in self._survivor_rows(old_rows[:1], full=False)[0] if c != "id"}
            conn.execute(update(T).where(T.c.id == bindparam("v_id")).values(cols),
                         [{f"v_{c}": v for c, v in r.items()} for r in self._survivor_rows(old_rows, full=False)])
        if enc_new.size:  # a survivor's first face: stored once, then only matched against
            conn.execute(insert(m.SurvivorEncoding.__table__), [
                {"survivor_id": int(k.ids[r]), "encoding": k.encoding[r].astype("<f4").tobytes()} for r in enc_new])
        mission, ids, how = self.mission, k.ids[rows].tolist(), res.how.tolist()
        dist, reacq = res.distance.tolist(), res.reacquainted.tolist()
        now, dialect = m.utcnow(), s.get_bind().dialect.name
        stamp = now if dialect == "postgresql" else now.strftime("%Y-%m-%d %H:%M:%S.%f")
        insert_raw(conn, dialect, "sightings", SIGHTING_COLS, [
            (g.write_id, mission, ids[i], g.uav_id, g.tick, g.time_s, g.x, g.y, g.confidence,
             json.dumps([round(v, 6) for v in g.emotion_scores]) if g.emotion_scores else None, g.track_id, how[i],
             None if math.isnan(dist[i]) else dist[i], reacq[i], stamp) for i, g in enumerate(msgs)])
        self._faces(s, dialect, msgs, ids, now)
        self._raise_alerts(s, touched)
        return max(g.tick for g in msgs)

    def _faces(self, s: Session, dialect: str, msgs: list, ids: list[int], now) -> None:
        """Keep each survivor's latest face thumbnail (``survivor_faces``, one row per survivor): of the batch's
        sightings with one, the newest per survivor by world time (the later in the batch on a tie), replacing the
        stored one unless that is newer. The ingester has dropped malformed and oversized ones already."""
        latest: dict[int, tuple[object, tuple[int, int]]] = {}
        for i, g in enumerate(msgs):
            if not g.face_jpeg:
                continue
            try:
                size = codec.jpeg_size(g.face_jpeg)
            except ValueError:  # not through the ingester's check (a direct caller): never stored
                continue
            held = latest.get(ids[i])
            if held is None or g.time_s >= held[0].time_s:
                latest[ids[i]] = (g, size)
        if not latest:
            return
        rows = [{"survivor_id": sid, "jpeg": g.face_jpeg, "width": w, "height": h, "time_s": g.time_s,
                 "uav_id": g.uav_id, "write_id": g.write_id, "updated_at": now} for sid, (g, (w, h)) in latest.items()]
        if dialect == "postgresql":
            from sqlalchemy.dialects.postgresql import insert as dialect_insert
        else:
            from sqlalchemy.dialects.sqlite import insert as dialect_insert
        T = m.SurvivorFace.__table__
        stmt = dialect_insert(T)
        ex = stmt.excluded
        s.execute(stmt.on_conflict_do_update(
            index_elements=["survivor_id"], set_={c: getattr(ex, c) for c in rows[0] if c != "survivor_id"},
            where=ex.time_s >= T.c.time_s), rows)
        self.counts["faces_stored"] += len(rows)

    def _smooth(self, rows: np.ndarray, reacquainted: np.ndarray, msgs: list) -> None:
        """Fold each reacquainted sighting's emotion scores into its survivor's, in arrival order: in
        rounds of one sighting per survivor, so a survivor seen twice in a batch is smoothed twice."""
        pick = np.array([bool(reacquainted[i]) and bool(g.emotion_scores) for i, g in enumerate(msgs)], dtype=bool)
        idx = np.flatnonzero(pick)
        if not idx.size:
            return
        scores = np.array([msgs[i].emotion_scores for i in idx], dtype=np.float64)
        who, emotion = rows[idx], self.roster.emotion
        while who.size:
            _, first = np.unique(who, return_index=True)
            emotion[who[first]] = prio.smooth_emotion(emotion[who[first]], scores[first], self.priority_cfg)
            rest = np.ones(who.size, dtype=bool)
            rest[first] = False
            who, scores = who[rest], scores[rest]

    def _survivor_rows(self, rows: np.ndarray, full: bool) -> list[dict]:
        k, ro = self.known, self.roster
        scores = ro.emotion[rows]
        names = prio.dominant(scores).tolist()
        unknown = np.isnan(scores).any(1).tolist()
        scores_l = np.round(scores, 6).tolist()
        cols = {"id": k.ids[rows], "last_seen_s": k.last_seen[rows], "last_reacq_s": k.last_reacq[rows],
                "x": k.pos[rows, 0], "y": k.pos[rows, 1], "max_disp": ro.max_disp[rows],
                "sightings": ro.sightings[rows], "reacquaintances": ro.reacq[rows], "priority": ro.priority[rows]}
        if full:
            cols.update(first_seen_s=ro.first_seen[rows], first_x=ro.first_pos[rows, 0], first_y=ro.first_pos[rows, 1])
        cols["has_encoding"] = ro.enc_saved[rows]
        lists = {c: v.tolist() for c, v in cols.items()}
        out = []
        for j in range(len(rows)):
            row = {c: v[j] for c, v in lists.items()}
            row["emotion"], row["emotion_scores"] = names[j], None if unknown[j] else scores_l[j]
            if full:
                row.update(mission=self.mission, status="located", created_at=m.utcnow())
            out.append(row)
        return out

    def take_changes(self) -> np.ndarray:
        """The rows touched by sightings since the last call (while ``track_changes``), each once."""
        parts, self.touched = self.touched, []
        rows = np.unique(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)
        return rows[rows < len(self.known)]  # a reload after a failed batch may have shrunk the arrays

    def changes(self, rows: np.ndarray) -> dict[str, list]:
        """The console's view of ``rows`` (from memory, no query), column by column: compact to push."""
        k, ro = self.known, self.roster
        return {"id": k.ids[rows].tolist(), "x": np.round(k.pos[rows, 0], 3).tolist(),
                "y": np.round(k.pos[rows, 1], 3).tolist(), "priority": np.round(ro.priority[rows], 4).tolist(),
                "emotion": prio.dominant(ro.emotion[rows]).tolist(),
                "last_seen_s": np.round(k.last_seen[rows], 3).tolist(), "sightings": ro.sightings[rows].tolist()}

    # ------------------------------------------------------------------ priority and alerts
    def _score(self, rows: np.ndarray) -> np.ndarray:
        k, ro, cfg = self.known, self.roster, self.priority_cfg
        still = prio.immobile(ro.first_seen[rows], k.last_seen[rows], ro.max_disp[rows], cfg)
        near = prio.nearest_severe(k.pos[rows], self.severe)
        p = prio.priority(ro.emotion[rows], self.now_s - k.last_seen[rows], still, near, cfg)
        ro.priority[rows] = p
        return p

    def _raise_alerts(self, s: Session, rows: np.ndarray) -> int:
        due = rows[prio.alerts_due(self.roster.priority[rows], self.priority_cfg)]
        if not due.size:
            return 0
        ids = [int(i) for i in self.known.ids[due]]
        busy: set[int] = set()
        for lo in range(0, len(ids), IN_CHUNK):
            part = ids[lo:lo + IN_CHUNK]
            busy.update(s.execute(select(m.Alert.survivor_id).where(
                m.Alert.survivor_id.in_(part), m.Alert.state.in_(("open", "acknowledged")))).scalars())
            busy.update(s.execute(select(m.Survivor.id).where(
                m.Survivor.id.in_(part), m.Survivor.status == "resolved")).scalars())
        score = dict(zip(ids, self.roster.priority[due].tolist(), strict=True))
        raise_ids = [i for i in ids if i not in busy]
        if raise_ids:
            rows = [{"mission": self.mission, "survivor_id": i, "priority": score[i]} for i in raise_ids]
            if self.notifier is None:
                s.execute(insert(m.Alert), rows)
            else:
                cols = [getattr(m.Alert, f) for f in ("id", "survivor_id", "state", "priority", "raised_at",
                                                      "acknowledged_by", "acknowledged_at", "resolved_by",
                                                      "resolved_at", "note")]
                made = s.execute(insert(m.Alert).returning(*cols, sort_by_parameter_order=True), rows)
                self.notifier.enqueue(s, self.mission, [dict(r._mapping) for r in made])
            s.execute(update(m.Survivor).where(m.Survivor.id.in_(raise_ids), m.Survivor.status == "located")
                      .values(status="alerted"))
            self.counts["alerts_raised"] += len(raise_ids)
            event(log, "alerts raised", survivors=raise_ids[:20], count=len(raise_ids))
        return len(raise_ids)

    def refresh(self, s: Session, now_s: float | None = None) -> int:
        """Re-score every survivor at world time ``now_s`` (time since last seen grows without sightings);
        store priorities that moved and raise the alerts that became due, in ``s``. Returns alerts raised."""
        if now_s is not None:
            self.now_s = max(self.now_s, float(now_s))
        if not len(self.known):
            return 0
        before = self.roster.priority.copy()
        rows = np.arange(len(self.known))
        after = self._score(rows)
        moved = rows[np.abs(after - before) > 1e-3]
        if moved.size:
            s.execute(update(m.Survivor), [{"id": int(self.known.ids[r]), "priority": float(after[r])} for r in moved])
        return self._raise_alerts(s, moved)
