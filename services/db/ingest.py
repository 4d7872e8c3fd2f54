"""Applying the swarm's writes to the database: one transaction per batch, each write exactly once.

The service's subscriber threads queue every write off the bus; one writer thread hands them here in
batches. For a batch, :meth:`Ingestor.apply`:

1. drops writes whose ``write_id`` is already in ``applied_writes`` (or twice in the batch): a
   resend after a lost ack. They are acked again but not applied again;
2. upserts covered cells (first / last tick, visits), damage assessments and buildings, UAV states
   (the latest tick wins);
3. hands the sightings to :class:`~services.db.survivors.Survivors` (identification, survivor
   updates, face thumbnails, priority and alerts, see ``survivors.py``); a sighting's malformed or
   oversized face thumbnail is dropped first and counted, and the sighting taken without it;
4. records every applied ``write_id`` and commits, all in the same transaction.

Only then are the write ids acked (the caller publishes the acks): a crash before the commit loses
nothing acked, the sender resends, and the resend is applied once.

Survivors (and the current episode's reward map) live in memory, rebuilt from the database at start,
so identification never queries the database. This makes the process the single writer of a
mission; two ingesters on one mission would each miss the other's survivors (for a multi-host
ground station, run one ingester against PostgreSQL). If a transaction fails, the in-memory state
is rebuilt from the database, which is the truth.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass

import numpy as np
from sqlalchemy import case, insert, select, update
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from services.common import codec
from services.common.config import ConfigError
from services.common.logs import Throttle, event
from services.db import admit
from services.db import models as m
from services.db.identify import Known, MatchConfig
from services.db.priority import PriorityConfig
from services.db.survivors import IN_CHUNK, Survivors

log = logging.getLogger("dreus.db.ingest")

KINDS = ("sighting", "cells", "damage", "state")
#: failures of the code, not of a write's data: never dead-lettered (the batch stays unacked, in the outboxes)
_BUGS = (AttributeError, NameError, ImportError, AssertionError)
LOG_EVERY_S = 60.0  # a refusal reason is logged at most this often (its count is on /metrics)
_SEVERITY = {codec.DamageAssessment.MINOR: "minor", codec.DamageAssessment.MODERATE: "moderate",
             codec.DamageAssessment.SEVERE: "severe"}
_STATUS = {codec.UavState.FLYING: "flying", codec.UavState.HOVERING: "hovering", codec.UavState.LOST: "lost"}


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


class Ingestor:
    """The database side of the bus writes for one mission (see the module docstring)."""

    def __init__(self, sessions: sessionmaker[Session], info: MissionInfo, match_cfg: MatchConfig | None = None,
                 priority_cfg: PriorityConfig | None = None, limits: admit.Limits | None = None) -> None:
        """``limits`` (the scenario's grid, swarm and clock bounds) turn on the mission checks of
        ``admit.py``; without them only the grid's cell indices are checked."""
        self.sessions, self.info = sessions, info
        self.match_cfg, self.priority_cfg = match_cfg or MatchConfig(), priority_cfg or PriorityConfig()
        self.limits = limits
        self.counts: Counter[str] = Counter()
        self._logged = Throttle(LOG_EVERY_S)  # by refusal reason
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
            self.tick, self.episode = row.last_tick or 0, row.last_episode or 0
            cells = s.execute(select(m.Cell.cell, m.Cell.first_tick, m.Cell.last_tick).where(
                m.Cell.mission == info.mission, m.Cell.episode == self.episode)).all()
            self.survivors = Survivors(info.mission, self.match_cfg, self.priority_cfg, self.counts)
            self.survivors.load(s)
            self.survivors.now_s = row.last_time_s or 0.0
        self.clock = admit.Clock(self.tick, self.episode, self.survivors.now_s, known=self.tick > 0)
        self.map_last = np.full(info.size_x * info.size_y, -1, dtype=np.int64)
        self.episode_start = min((c.first_tick for c in cells), default=None)  # None: no cell of the episode yet
        if cells:
            self.map_last[[c.cell for c in cells]] = [c.last_tick for c in cells]

    # ------------------------------------------------------------------ one batch
    def apply(self, writes: list[Write]) -> dict[tuple[str, str], list[str]]:
        """Apply a batch in one transaction; return the write ids to ack, by sender.

        First the mission's checks (``admit.py``): a write that makes no sense for the mission (off
        the grid, an unknown UAV, far ahead of its clock) goes to ``dead_letters`` with the reason and
        is acked. A transient failure (the database locked, a lost connection, a full disk) raises:
        nothing is acked and the senders resend. A batch refused for its data (a constraint violation,
        a value out of a column's range, an unknown enum: any other exception) is retried one write at
        a time; a write that still fails goes to ``dead_letters`` with the reason, and is acked, so
        that one bad write neither blocks the others nor returns forever.
        """
        acks: dict[tuple[str, str], list[str]] = {}
        self._check_faces(writes)
        writes, refused = self._admit(writes)
        for w in [*writes, *(w for w, _ in refused)]:
            if w.write_id:
                acks.setdefault(w.sender, []).append(w.write_id)
        for w, reason in refused:
            self._dead_letter(w, reason)
        try:
            self._apply(writes)
        except (OperationalError, *_BUGS):
            self.counts["batch_errors"] += 1
            self.load()  # memory may be ahead of the rolled-back database
            raise
        except Exception:  # noqa: BLE001 - the data: a constraint, an unknown enum, an out-of-range integer
            self.counts["batch_errors"] += 1
            self.load()
            for w in writes:
                try:
                    self._apply([w])
                except (OperationalError, *_BUGS):
                    self.load()
                    raise
                except Exception as exc:  # noqa: BLE001 - this write's own data: dead-lettered, acked
                    self.load()
                    self._dead_letter(w, exc)
        if writes:
            self.clock.advance(self.tick, self.episode, self.survivors.now_s)
        return acks

    def _check_faces(self, writes: list[Write]) -> None:
        """Drop each sighting's face thumbnail that is malformed or over the cap (``codec.face_jpeg_problem``),
        counted as ``rejected_face_crop_<tag>`` and logged at most once a minute per tag; the sighting itself
        goes on without it (a bad thumbnail must not cost the sighting)."""
        for w in writes:
            data = getattr(w.msg, "face_jpeg", b"") if w.kind == "sighting" else b""
            reason = codec.face_jpeg_problem(data) if data else None
            if reason is None:
                continue
            w.msg.face_jpeg = b""
            tag = admit.tag(reason)
            self.counts[f"rejected_face_crop_{tag}"] += 1
            if self._logged.due(f"face_crop_{tag}"):
                event(log, "dropped a sighting's face thumbnail (the sighting is kept)", level=logging.WARNING,
                      write_id=w.write_id, sender="/".join(w.sender), reason=reason,
                      dropped_so_far=self.counts[f"rejected_face_crop_{tag}"])

    def _admit(self, writes: list[Write]) -> tuple[list[Write], list[tuple[Write, str]]]:
        """Split off the writes the mission cannot take (``admit.problem``), each with its reason;
        drop (unacked, to come back) those only a little ahead of the clock."""
        if self.limits is None:
            return writes, []
        ok, refused = [], []
        for w in writes:
            reason = admit.problem(w.kind, w.msg, self.limits, self.clock)
            tag = reason and admit.tag(reason)
            if reason is None:
                ok.append(w)
            elif tag in admit.DEFERRABLE:  # not acked: its outbox resends it once the clock caught up
                self.counts[f"deferred_{w.kind}_{tag}"] += 1
            else:
                self.counts[f"rejected_{w.kind}_{tag}"] += 1
                refused.append((w, f"refused: {reason}"))
        return ok, refused

    def _apply(self, writes: list[Write]) -> None:
        with self.sessions.begin() as s:
            fresh = self._fresh(s, writes)
            by_kind = {k: [w.msg for w in fresh if w.kind == k] for k in KINDS}
            self._cells(s, by_kind["cells"])
            self._damage(s, by_kind["damage"])
            self._states(s, by_kind["state"])
            self.tick = max(self.tick, self.survivors.apply(s, by_kind["sighting"]))
            ids = [{"write_id": w.write_id, "kind": w.kind} for w in fresh if w.write_id]
            if ids:
                s.execute(insert(m.AppliedWrite), ids)
            s.execute(update(m.Mission).where(m.Mission.id == self.info.mission).values(
                last_tick=self.tick, last_episode=self.episode, last_time_s=self.survivors.now_s))
        self.counts["batches"] += 1
        for w in fresh:
            self.counts[f"applied_{w.kind}"] += 1
        self.counts["duplicates"] += sum(1 for w in writes if w.write_id) - sum(1 for w in fresh if w.write_id)

    def _dead_letter(self, w: Write, exc: Exception | str) -> None:
        reason = (exc if isinstance(exc, str) else f"{type(exc).__name__}: {str(exc).splitlines()[0]}")[:1000]
        with self.sessions.begin() as s:
            if w.write_id and not self._fresh(s, [w]):
                return  # applied after all (by an earlier write of the same batch)
            if w.write_id:
                s.add(m.DeadLetter(write_id=w.write_id, kind=w.kind, sender="/".join(w.sender), reason=reason,
                                   payload=codec.encode(w.msg, check=False)))
                s.add(m.AppliedWrite(write_id=w.write_id, kind="dead"))
        self.counts["dead_letters"] += 1
        tag = admit.tag(reason.removeprefix("refused: "))  # an admission tag, or the exception's type
        if self._logged.due(tag):
            event(log, "write refused by the database (kept in dead_letters)", level=logging.ERROR,
                  write_id=w.write_id, kind=w.kind, reason=reason, refused_so_far=self.counts["dead_letters"])

    def _fresh(self, s: Session, writes: list[Write]) -> list[Write]:
        ids = list({w.write_id for w in writes if w.write_id})
        done: set[str] = set()
        for lo in range(0, len(ids), IN_CHUNK):
            done.update(s.execute(select(m.AppliedWrite.write_id).where(
                m.AppliedWrite.write_id.in_(ids[lo:lo + IN_CHUNK]))).scalars())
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
            # its start is its earliest covered cell's tick (set below), the one thing a restart can read
            # back from the stored cells: a report with no cell on the grid is not stored
            self.episode, self.map_last[:], self.episode_start = newest, -1, None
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
        self.survivors.add_severe([(d.x, d.y) for d in latest.values() if d.severity == codec.DamageAssessment.SEVERE])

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

    def refresh(self, now_s: float | None = None) -> int:
        """Re-score every survivor at world time ``now_s``; returns the alerts raised (see ``Survivors``)."""
        with self.sessions.begin() as s:
            raised = self.survivors.refresh(s, now_s)
            s.execute(update(m.Mission).where(m.Mission.id == self.info.mission).values(
                last_time_s=self.survivors.now_s))
        return raised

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
        return {**self.counts, "survivors": len(self.survivors), "tick": self.tick, "episode": self.episode,
                "world_time_s": self.survivors.now_s}

    @property
    def known(self) -> Known:
        """The survivors as identification sees them (``Survivors.known``)."""
        return self.survivors.known
