"""Applying the swarm's writes to the database: one transaction per batch, each write exactly once.

The service's subscriber threads queue every write off the bus; one writer thread hands them here in
batches. For a batch, :meth:`Ingestor.apply`:

1. drops writes whose ``write_id`` is already in ``applied_writes`` (or twice in the batch): a
   resend after a lost ack. They are acked again but not applied again;
2. upserts covered cells (first / last tick, visits), damage assessments and buildings, UAV states
   (the latest tick wins);
3. identifies each sighting (``identify.match``: track, face, position, else a new survivor),
   updates the survivors it touched (position and emotion only on reacquaintance, see
   ``identify.py``), recomputes their priority (``priority.py``) and raises an alert for any that
   crossed the threshold and has no open or acknowledged alert;
4. records every applied ``write_id`` and commits, all in the same transaction.

Only then are the write ids acked (the caller publishes the acks): a crash before the commit loses
nothing acked, the sender resends, and the resend is applied once.

Speed: survivors live in memory as arrays (``Known`` for matching plus a few per-survivor columns
here), rebuilt from the database at start, so identification never queries the database. This makes
the process the single writer of a mission's survivors; two ingesters on one mission would each
miss the other's survivors (for a multi-host ground station, run one ingester against PostgreSQL).
If a transaction fails, the in-memory state is rebuilt from the database, which is the truth.
"""

from __future__ import annotations

import json
import logging
import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from sqlalchemy import bindparam, case, func, insert, select, update
from sqlalchemy.exc import OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from services.common import codec
from services.common.config import ConfigError
from services.common.logs import event
from services.db import models as m
from services.db import priority as prio
from services.db.identify import Batch, Known, MatchConfig, match
from services.db.priority import PriorityConfig

log = logging.getLogger("dreus.db.ingest")

KINDS = ("sighting", "cells", "damage", "state")
_SEVERITY = {codec.DamageAssessment.MINOR: "minor", codec.DamageAssessment.MODERATE: "moderate",
             codec.DamageAssessment.SEVERE: "severe"}
_STATUS = {codec.UavState.FLYING: "flying", codec.UavState.HOVERING: "hovering", codec.UavState.LOST: "lost"}
_CHUNK = 500  # ids per IN (...) query: under SQLite's bound-parameter limit


@dataclass(frozen=True)
class MissionInfo:
    """The grid a mission's cell indices refer to (from its scenario)."""

    mission: str
    size_x: int
    size_y: int
    scenario: str = ""
    cell_m: float = 10.0
    initial_cell_reward: float = 10.0


@dataclass
class Write:
    """One message off the bus: ``kind`` in KINDS, the sender's ``(role, id)`` from its key."""

    kind: str
    sender: tuple[str, str]
    msg: object

    @property
    def write_id(self) -> str:
        return getattr(self.msg, "write_id", "")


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


_SIGHTING_COLS = ("write_id", "mission", "survivor_id", "uav_id", "tick", "time_s", "x", "y", "confidence",
                  "emotion_scores", "track_id", "matched_by", "face_distance", "reacquainted", "received_at")


def _insert_raw(conn, dialect: str, table: str, columns: tuple[str, ...], rows: list[tuple]) -> None:
    """``executemany`` of already-converted values, past SQLAlchemy's per-row parameter processing.

    For the hottest insert only (sightings: thousands a second): at that rate SQLAlchemy's bind
    processing (JSON, datetime) cost as much CPU as SQLite itself. Values must be in the driver's
    form: JSON as text, datetimes as SQLite's text format (a datetime object for PostgreSQL).
    """
    mark = "?" if dialect == "sqlite" else "%s"
    conn.exec_driver_sql(f"INSERT INTO {table} ({', '.join(columns)}) VALUES ({', '.join([mark] * len(columns))})",
                         rows)


class Ingestor:
    """The database side of the bus writes for one mission (see the module docstring)."""

    def __init__(self, sessions: sessionmaker[Session], info: MissionInfo, match_cfg: MatchConfig | None = None,
                 priority_cfg: PriorityConfig | None = None) -> None:
        self.sessions, self.info = sessions, info
        self.match_cfg, self.priority_cfg = match_cfg or MatchConfig(), priority_cfg or PriorityConfig()
        self.counts: Counter[str] = Counter()
        self.now_s = 0.0
        self.load()

    # ------------------------------------------------------------------ state from the database
    def load(self) -> None:
        """(Re)build the in-memory survivors, map and severe buildings from the database."""
        info = self.info
        with self.sessions.begin() as s:
            row = s.get(m.Mission, info.mission)
            if row is None:
                s.add(m.Mission(id=info.mission, scenario=info.scenario, size_x=info.size_x, size_y=info.size_y,
                                cell_m=info.cell_m, initial_cell_reward=info.initial_cell_reward))
                row = m.Mission(last_tick=0, last_episode=0, last_time_s=0.0)
            elif (row.size_x, row.size_y) != (info.size_x, info.size_y):
                raise ConfigError(f"mission: {info.mission!r} is already in the database with a "
                                  f"{row.size_x} x {row.size_y} grid, not {info.size_x} x {info.size_y}")
            self.tick, self.episode, self.now_s = row.last_tick or 0, row.last_episode or 0, row.last_time_s or 0.0
            surv = s.execute(select(m.Survivor).where(m.Survivor.mission == info.mission)
                             .order_by(m.Survivor.id)).scalars().all()
            cells = s.execute(select(m.Cell.cell, m.Cell.first_tick, m.Cell.last_tick).where(
                m.Cell.mission == info.mission, m.Cell.episode == self.episode)).all()
            encodings = s.execute(select(m.SurvivorEncoding.survivor_id, m.SurvivorEncoding.encoding).join(
                m.Survivor, m.Survivor.id == m.SurvivorEncoding.survivor_id).where(
                m.Survivor.mission == info.mission)).all()
            severe = s.execute(select(m.Building.x, m.Building.y).where(
                m.Building.mission == info.mission, m.Building.severity == "severe")).all()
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
        self.map_last = np.full(info.size_x * info.size_y, -1, dtype=np.int64)
        self.episode_start = min((c.first_tick for c in cells), default=None)  # None: no cell of the episode yet
        if cells:
            self.map_last[[c.cell for c in cells]] = [c.last_tick for c in cells]
        self.severe = np.array(severe, dtype=np.float64).reshape(-1, 2)

    # ------------------------------------------------------------------ one batch
    def apply(self, writes: list[Write]) -> dict[tuple[str, str], list[str]]:
        """Apply a batch in one transaction; return the write ids to ack, by sender.

        A transient failure (the database locked, a lost connection, a full disk) raises: nothing is
        acked and the senders resend. A batch refused for its data (a constraint violation) is
        retried one write at a time; a write that still fails goes to ``dead_letters`` with the
        reason, and is acked, so that one bad write neither blocks the others nor returns forever.
        """
        acks: dict[tuple[str, str], list[str]] = {}
        for w in writes:
            if w.write_id:
                acks.setdefault(w.sender, []).append(w.write_id)
        try:
            self._apply(writes)
        except OperationalError:
            self.counts["batch_errors"] += 1
            self.load()  # memory may be ahead of the rolled-back database
            raise
        except SQLAlchemyError:
            self.counts["batch_errors"] += 1
            self.load()
            for w in writes:
                try:
                    self._apply([w])
                except OperationalError:
                    self.load()
                    raise
                except SQLAlchemyError as exc:
                    self.load()
                    self._dead_letter(w, exc)
        return acks

    def _apply(self, writes: list[Write]) -> None:
        with self.sessions.begin() as s:
            fresh = self._fresh(s, writes)
            by_kind = {k: [w.msg for w in fresh if w.kind == k] for k in KINDS}
            self._cells(s, by_kind["cells"])
            self._damage(s, by_kind["damage"])
            self._states(s, by_kind["state"])
            self._sightings(s, by_kind["sighting"])
            ids = [{"write_id": w.write_id, "kind": w.kind} for w in fresh if w.write_id]
            if ids:
                s.execute(insert(m.AppliedWrite), ids)
            s.execute(update(m.Mission).where(m.Mission.id == self.info.mission).values(
                last_tick=self.tick, last_episode=self.episode, last_time_s=self.now_s))
        self.counts["batches"] += 1
        for w in fresh:
            self.counts[f"applied_{w.kind}"] += 1
        self.counts["duplicates"] += sum(1 for w in writes if w.write_id) - sum(1 for w in fresh if w.write_id)

    def _dead_letter(self, w: Write, exc: Exception) -> None:
        reason = f"{type(exc).__name__}: {str(exc).splitlines()[0]}"[:1000]
        with self.sessions.begin() as s:
            if w.write_id and not self._fresh(s, [w]):
                return  # applied after all (by an earlier write of the same batch)
            if w.write_id:
                s.add(m.DeadLetter(write_id=w.write_id, kind=w.kind, sender="/".join(w.sender), reason=reason,
                                   payload=codec.encode(w.msg, check=False)))
                s.add(m.AppliedWrite(write_id=w.write_id, kind="dead"))
        self.counts["dead_letters"] += 1
        event(log, "write refused by the database (kept in dead_letters)", level=logging.ERROR,
              write_id=w.write_id, kind=w.kind, reason=reason)

    def _fresh(self, s: Session, writes: list[Write]) -> list[Write]:
        ids = list({w.write_id for w in writes if w.write_id})
        done: set[str] = set()
        for lo in range(0, len(ids), _CHUNK):
            done.update(s.execute(select(m.AppliedWrite.write_id).where(
                m.AppliedWrite.write_id.in_(ids[lo:lo + _CHUNK]))).scalars())
        out = []
        for w in writes:
            if w.write_id:
                if w.write_id in done:
                    continue
                done.add(w.write_id)
            out.append(w)
        return out

    @staticmethod
    def _dialect(s: Session) -> str:
        return s.get_bind().dialect.name

    def _upsert(self, s: Session, table, rows: list[dict], keys: list[str], set_: dict) -> None:
        if not rows:
            return
        if self._dialect(s) == "postgresql":
            from sqlalchemy.dialects.postgresql import insert as dialect_insert
        else:
            from sqlalchemy.dialects.sqlite import insert as dialect_insert
        stmt = dialect_insert(table)
        s.execute(stmt.on_conflict_do_update(index_elements=keys, set_=set_(stmt.excluded)), rows)

    def _cells(self, s: Session, msgs: list) -> None:
        if not msgs:
            return
        X, Y = self.info.size_x, self.info.size_y
        ep = np.concatenate([np.full(len(c.cells), c.episode, dtype=np.int64) for c in msgs])
        tick = np.concatenate([np.full(len(c.cells), c.tick, dtype=np.int64) for c in msgs])
        cell = np.concatenate([np.asarray(c.cells, dtype=np.int64) for c in msgs])
        bad = cell >= X * Y
        if bad.any():
            self.counts["cells_out_of_grid"] += int(bad.sum())
            ep, tick, cell = ep[~bad], tick[~bad], cell[~bad]
        self.tick = max(self.tick, max(c.tick for c in msgs))
        newest = int(ep.max(initial=self.episode))
        if newest > self.episode:  # a new episode: a fresh map
            self.episode, self.map_last[:] = newest, -1
            self.episode_start = int(min(c.tick for c in msgs if c.episode == newest))
        now = ep == self.episode
        np.maximum.at(self.map_last, cell[now], tick[now])
        if now.any():
            start = int(tick[now].min())
            self.episode_start = start if self.episode_start is None else min(self.episode_start, start)
        key = ep * (X * Y) + cell
        order = np.argsort(key, kind="stable")
        key, tick = key[order], tick[order]
        uniq, start, visits = np.unique(key, return_index=True, return_counts=True)
        first, last = np.minimum.reduceat(tick, start), np.maximum.reduceat(tick, start)
        rows = [{"mission": self.info.mission, "episode": int(k // (X * Y)), "cell": int(k % (X * Y)),
                 "first_tick": int(f), "last_tick": int(t), "visits": int(v)}
                for k, f, t, v in zip(uniq, first, last, visits, strict=True)]
        C = m.Cell.__table__.c
        self._upsert(s, m.Cell.__table__, rows, ["mission", "episode", "cell"], lambda ex: {
            "first_tick": case((ex.first_tick < C.first_tick, ex.first_tick), else_=C.first_tick),
            "last_tick": case((ex.last_tick > C.last_tick, ex.last_tick), else_=C.last_tick),
            "visits": C.visits + ex.visits})

    def _damage(self, s: Session, msgs: list) -> None:
        if not msgs:
            return
        mission = self.info.mission
        s.execute(insert(m.DamageAssessment), [
            {"write_id": d.write_id, "mission": mission, "building_id": d.building_id,
             "severity": _SEVERITY[d.severity], "uav_id": d.uav_id, "tick": d.tick, "x": d.x, "y": d.y} for d in msgs])
        latest = {d.building_id: d for d in sorted(msgs, key=lambda d: d.tick)}
        rows = [{"mission": mission, "building_id": b, "x": d.x, "y": d.y, "severity": _SEVERITY[d.severity],
                 "assessed_tick": d.tick} for b, d in latest.items()]
        C = m.Building.__table__.c
        self._upsert(s, m.Building.__table__, rows, ["mission", "building_id"], lambda ex: {
            "severity": case((ex.assessed_tick >= C.assessed_tick, ex.severity), else_=C.severity),
            "assessed_tick": case((ex.assessed_tick >= C.assessed_tick, ex.assessed_tick), else_=C.assessed_tick)})
        sev = [(d.x, d.y) for d in latest.values() if d.severity == codec.DamageAssessment.SEVERE]
        if sev:
            self.severe = np.concatenate([self.severe, np.array(sev, dtype=np.float64)])

    def _states(self, s: Session, msgs: list) -> None:
        if not msgs:
            return
        latest: dict[int, object] = {}
        hits: Counter[int] = Counter()
        for st in msgs:
            hits[st.uav_id] += st.collisions
            if st.uav_id not in latest or st.tick >= latest[st.uav_id].tick:
                latest[st.uav_id] = st
        rows = [{"mission": self.info.mission, "uav_id": u, "tick": st.tick, "episode": st.episode, "x": st.x,
                 "y": st.y, "z": st.z, "status": _STATUS.get(st.status, "unknown"), "collisions": hits[u],
                 "reward": st.reward, "updated_at": m.utcnow()} for u, st in latest.items()]
        C = m.Uav.__table__.c
        newer = lambda ex: ex.tick >= C.tick  # noqa: E731
        self._upsert(s, m.Uav.__table__, rows, ["mission", "uav_id"], lambda ex: {
            **{c: case((newer(ex), getattr(ex, c)), else_=getattr(C, c))
               for c in ("tick", "episode", "x", "y", "z", "status", "reward", "updated_at")},
            "collisions": C.collisions + ex.collisions})

    def _new_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        self.next_id += n
        return ids

    def _sightings(self, s: Session, msgs: list) -> None:
        if not msgs:
            return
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
        self.tick = max(self.tick, max(g.tick for g in msgs))
        touched = np.unique(rows)
        self._score(touched)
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
        mission, ids, how = self.info.mission, k.ids[rows].tolist(), res.how.tolist()
        dist, reacq = res.distance.tolist(), res.reacquainted.tolist()
        now = m.utcnow()
        stamp = now if self._dialect(s) == "postgresql" else now.strftime("%Y-%m-%d %H:%M:%S.%f")
        _insert_raw(conn, self._dialect(s), "sightings", _SIGHTING_COLS, [
            (g.write_id, mission, ids[i], g.uav_id, g.tick, g.time_s, g.x, g.y, g.confidence,
             json.dumps([round(v, 6) for v in g.emotion_scores]) if g.emotion_scores else None, g.track_id, how[i],
             None if math.isnan(dist[i]) else dist[i], reacq[i], stamp) for i, g in enumerate(msgs)])
        self._raise_alerts(s, touched)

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
                row.update(mission=self.info.mission, status="located", created_at=m.utcnow())
            out.append(row)
        return out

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
        for lo in range(0, len(ids), _CHUNK):
            part = ids[lo:lo + _CHUNK]
            busy.update(s.execute(select(m.Alert.survivor_id).where(
                m.Alert.survivor_id.in_(part), m.Alert.state.in_(("open", "acknowledged")))).scalars())
            busy.update(s.execute(select(m.Survivor.id).where(
                m.Survivor.id.in_(part), m.Survivor.status == "resolved")).scalars())
        score = dict(zip(ids, self.roster.priority[due].tolist(), strict=True))
        raise_ids = [i for i in ids if i not in busy]
        if raise_ids:
            s.execute(insert(m.Alert), [{"mission": self.info.mission, "survivor_id": i, "priority": score[i]}
                                        for i in raise_ids])
            s.execute(update(m.Survivor).where(m.Survivor.id.in_(raise_ids), m.Survivor.status == "located")
                      .values(status="alerted"))
            self.counts["alerts_raised"] += len(raise_ids)
            event(log, "alerts raised", survivors=raise_ids[:20], count=len(raise_ids))
        return len(raise_ids)

    def refresh(self, now_s: float | None = None) -> int:
        """Re-score every survivor at world time ``now_s`` (time since last seen grows without sightings);
        store priorities that moved and raise the alerts that became due. Returns alerts raised."""
        if now_s is not None:
            self.now_s = max(self.now_s, float(now_s))
        if not len(self.known):
            return 0
        before = self.roster.priority.copy()
        rows = np.arange(len(self.known))
        after = self._score(rows)
        moved = rows[np.abs(after - before) > 1e-3]
        with self.sessions.begin() as s:
            if moved.size:
                s.execute(update(m.Survivor), [{"id": int(self.known.ids[r]), "priority": float(after[r])}
                                               for r in moved])
            s.execute(update(m.Mission).where(m.Mission.id == self.info.mission).values(last_time_s=self.now_s))
            return self._raise_alerts(s, moved)

    # ------------------------------------------------------------------ what the bus queryables serve
    def reward_map(self) -> codec.RewardMap:
        from services.db.coverage import reward_map

        covered = self.map_last >= 0
        rewards = reward_map(self.info.size_x, self.info.size_y, np.flatnonzero(covered), self.map_last[covered],
                             self.tick, self.tick if self.episode_start is None else self.episode_start,
                             self.info.initial_cell_reward)
        return codec.RewardMap(mission=self.info.mission, episode=self.episode, tick=self.tick,
                               size_x=self.info.size_x, size_y=self.info.size_y,
                               rewards=rewards.astype("<f4").tobytes(), covered=int(covered.sum()))

    def known_survivors(self, limit: int = 1000) -> codec.KnownSurvivors:
        with self.sessions() as s:
            rows = s.execute(select(m.Survivor.id, m.Survivor.x, m.Survivor.y, m.Survivor.last_seen_s,
                                    m.Survivor.priority, m.Survivor.emotion, m.Survivor.status)
                             .where(m.Survivor.mission == self.info.mission)
                             .order_by(m.Survivor.priority.desc(), m.Survivor.id).limit(limit)).all()
        return codec.KnownSurvivors(mission=self.info.mission, survivors=[
            codec.KnownSurvivor(id=r.id, x=r.x, y=r.y, last_seen_s=r.last_seen_s, priority=r.priority,
                                emotion=r.emotion, status=r.status) for r in rows])

    def stats(self) -> dict[str, int | float]:
        return {**self.counts, "survivors": len(self.known), "tick": self.tick, "episode": self.episode,
                "world_time_s": self.now_s}
