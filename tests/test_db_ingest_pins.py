"""The ingester's details that the mutation run (``mutmut``, ``docs/TESTING.md``) found unpinned, on a real
SQLite file: the mission row, what a new ingester resumes, the bus queryables' contents, the counters, the
dead letters' rows and log lines, the dropped face thumbnails."""

from __future__ import annotations

import logging
import uuid

import cv2
import numpy as np
import pytest
from sqlalchemy import func, select, text
from sqlalchemy.exc import OperationalError

from services.common import codec
from services.db import admit
from services.db import models as m
from services.db.engine import open_db
from services.db.ingest import LOG_EVERY_S, Ingestor, MissionInfo, Write

FEAR = [0, 0, 1, 0, 0, 0, 0]
LIMITS = admit.Limits(size_x=24, size_y=24, size_z=6, uavs=10, max_steps=100, step_s=2.0)


@pytest.fixture
def db(tmp_path):
    engine, sessions = open_db(f"sqlite:///{tmp_path / 'db.sqlite'}")
    yield sessions
    engine.dispose()


class Records(logging.Handler):
    """The ingester's log records, whatever another test did to the ``dreus`` loggers."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def at(self, level: int) -> list[tuple[str, dict]]:
        return [(r.getMessage(), r.fields) for r in self.records if r.levelno == level]


@pytest.fixture
def logged():
    log = logging.getLogger("dreus.db.ingest")
    handler, level, disabled = Records(), log.level, log.disabled
    log.addHandler(handler)
    log.setLevel(logging.DEBUG)
    log.disabled = False
    yield handler
    log.removeHandler(handler)
    log.setLevel(level)
    log.disabled = disabled


def sighting(x: float, y: float, t: float, emotion=None, uav: int = 1, write_id: str | None = None,
             face_jpeg: bytes = b"", enc: np.ndarray | None = None) -> Write:
    return Write("sighting", ("uav", str(uav)), codec.Sighting(
        schema=1, write_id=write_id or uuid.uuid4().hex, uav_id=uav, tick=int(t), time_s=t, x=x, y=y, confidence=0.9,
        emotion_scores=emotion or [], encoding=[] if enc is None else enc.tolist(), face_jpeg=face_jpeg))


def cells(tick: int, episode: int, idx: list[int], write_id: str | None = None) -> Write:
    return Write("cells", ("env", "0"), codec.CoveredCells(schema=1, write_id=write_id or uuid.uuid4().hex, tick=tick,
                                                           episode=episode, cells=idx))


def damage(write_id: str, building: int = 1, severity: int = 1, tick: int = 1, x: int = 1, y: int = 1) -> Write:
    return Write("damage", ("env", "0"), codec.DamageAssessment(schema=1, write_id=write_id, building_id=building,
                                                                severity=severity, uav_id=0, tick=tick, x=x, y=y))


def count(sessions, table) -> int:
    with sessions() as s:
        return s.execute(select(func.count()).select_from(table)).scalar()


def rewards(rm: codec.RewardMap) -> np.ndarray:
    return np.frombuffer(rm.rewards, "<f4").reshape(rm.size_x, rm.size_y)


# ---------------------------------------------------------------------------------------------- the mission row
def test_a_new_mission_is_stored_with_its_scenario_grid_and_rewards_and_starts_at_zero(db):
    ing = Ingestor(db, MissionInfo("m1", 12, 8, scenario="small", cell_m=5.0, initial_cell_reward=7.5))
    with db() as s:
        row = s.get(m.Mission, "m1")
        assert (row.scenario, row.size_x, row.size_y, row.cell_m, row.initial_cell_reward) == ("small", 12, 8, 5.0, 7.5)
        assert (row.last_tick, row.last_episode, row.last_time_s) == (0, 0, 0.0)
    assert ing.stats() == {"survivors": 0, "tick": 0, "episode": 0, "world_time_s": 0.0}
    assert (ing.tick, ing.episode, ing.survivors.now_s, ing.episode_start) == (0, 0, 0.0, None)
    assert not ing.clock.known


def test_a_new_ingester_resumes_the_latest_episode_of_its_own_mission_only(db):
    a = Ingestor(db, MissionInfo("m1", 4, 4))
    other = Ingestor(db, MissionInfo("m2", 4, 4))
    a.apply([cells(2, 0, [1, 2]), sighting(1, 1, 9.5)])
    a.apply([cells(30, 1, [3]), cells(34, 1, [3, 4])])
    other.apply([cells(50, 1, [9, 10]), cells(60, 2, [11])])  # another mission in the same database
    b = Ingestor(db, MissionInfo("m1", 4, 4))
    assert (b.tick, b.episode, b.episode_start) == (34, 1, 30)
    assert b.stats()["world_time_s"] == 9.5 and b.clock.known and (b.clock.tick, b.clock.episode) == (34, 1)
    assert np.flatnonzero(b.map_last >= 0).tolist() == [3, 4] and b.map_last[[3, 4]].tolist() == [34, 34]
    rm = b.reward_map()
    assert (rm.episode, rm.tick, rm.covered) == (1, 34, 2)
    assert rewards(rm)[0, 3] == 0 and rewards(rm)[0, 0] == 10 + (34 - 30)
    assert (Ingestor(db, MissionInfo("m2", 4, 4)).episode, other.episode) == (2, 2)


# ---------------------------------------------------------------------------------------------- counters
def test_stats_are_the_counters_and_the_state(db):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    ing.apply([sighting(5, 5, 0.0, FEAR, write_id="a"), sighting(40, 40, 3.0, write_id="b"), cells(7, 0, [1])])
    ing.apply([sighting(5, 5, 70.0, FEAR, write_id="c")])  # afraid and still for 70 s: an alert (see test_db_ingest)
    st = ing.stats()
    assert (st["survivors"], st["tick"], st["episode"], st["world_time_s"]) == (2, 70, 0, 70.0)
    assert st["alerts_raised"] == 1 and count(db, m.Alert) == 1  # the survivors' own counters are the ingester's
    assert (st["batches"], st["applied_sighting"], st["applied_cells"]) == (2, 3, 1)
    ing.load()  # a reload (after a failed batch) keeps counting into the same counters
    ing.apply([sighting(50, 5, 75.0, FEAR), sighting(50, 5, 150.0, FEAR)])
    assert ing.stats()["alerts_raised"] == 2


# ---------------------------------------------------------------------------------------------- refresh
def test_refresh_stores_the_world_time_of_its_own_mission_only(db):
    a, b = Ingestor(db, MissionInfo("m1", 16, 16)), Ingestor(db, MissionInfo("m2", 16, 16))
    b.apply([sighting(3, 3, 40.0)])
    a.apply([sighting(3, 3, 20.0)])
    assert a.refresh(500.0) == 0
    with db() as s:
        times = dict(s.execute(select(m.Mission.id, m.Mission.last_time_s)).all())
    assert times == {"m1": 500.0, "m2": 40.0}
    assert Ingestor(db, MissionInfo("m1", 16, 16)).stats()["world_time_s"] == 500.0


# ---------------------------------------------------------------------------------------------- the reward map
def test_the_reward_map_of_a_fresh_mission_is_the_initial_reward_everywhere(db):
    rm = Ingestor(db, MissionInfo("m1", 3, 5, initial_cell_reward=7.5)).reward_map()
    assert (rm.mission, rm.episode, rm.tick, rm.size_x, rm.size_y, rm.covered) == ("m1", 0, 0, 3, 5, 0)
    assert rewards(rm).shape == (3, 5) and (rewards(rm) == 7.5).all()


def test_a_cell_covered_at_tick_zero_is_covered(db):
    ing = Ingestor(db, MissionInfo("m1", 3, 5, initial_cell_reward=7.5))
    ing.apply([cells(0, 0, [0]), cells(4, 0, [6])])
    rm = ing.reward_map()
    assert (rm.mission, rm.episode, rm.tick, rm.size_x, rm.size_y, rm.covered) == ("m1", 0, 4, 3, 5, 2)
    r = rewards(rm)
    assert r[0, 0] == 4 and r[1, 1] == 0 and r[2, 4] == 7.5 + 4  # cell 6 is x 1, y 1 (row x, then y)


# ---------------------------------------------------------------------------------------------- known survivors
def _survivor(mission: str, i: int, priority: float, **kw) -> m.Survivor:
    return m.Survivor(mission=mission, first_seen_s=float(i), last_seen_s=10.0 + i, last_reacq_s=float(i),
                      x=1.5 + i, y=20.25 - i, first_x=0.0, first_y=0.0, priority=priority, **kw)


def test_known_survivors_are_this_missions_by_priority_then_id_with_their_fields(db):
    ing, _ = Ingestor(db, MissionInfo("m1", 64, 64)), Ingestor(db, MissionInfo("m2", 64, 64))
    with db.begin() as s:
        s.add_all([_survivor("m1", 0, 0.25), _survivor("m2", 1, 0.875),
                   _survivor("m1", 2, 0.75, emotion="fear", status="alerted"), _survivor("m1", 3, 0.25)])
    with db() as s:
        ids = {r.last_seen_s: r.id for r in s.execute(select(m.Survivor)).scalars()}
    ks = ing.known_survivors()
    assert ks.mission == "m1"
    assert [(k.id, k.x, k.y, k.last_seen_s, k.priority, k.emotion, k.status) for k in ks.survivors] == [
        (ids[12.0], 3.5, 18.25, 12.0, 0.75, "fear", "alerted"),
        (ids[10.0], 1.5, 20.25, 10.0, 0.25, "unknown", "located"),
        (ids[13.0], 4.5, 17.25, 13.0, 0.25, "unknown", "located")]
    assert [k.id for k in ing.known_survivors(limit=2).survivors] == [ids[12.0], ids[10.0]]


def test_known_survivors_serve_at_most_a_thousand_by_default(db):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    with db.begin() as s:
        s.add_all([_survivor("m1", i, 0.5) for i in range(1001)])
    assert len(ing.known_survivors().survivors) == 1000
    assert len(ing.known_survivors(limit=1001).survivors) == 1001


# ---------------------------------------------------------------------------------------------- dead letters
def _clash(db) -> Write:
    """A damage write whose id the database already holds (applied elsewhere): refused by the database."""
    with db.begin() as s:
        s.add(m.DamageAssessment(write_id="clash", mission="m1", building_id=1, severity="minor", uav_id=0, tick=0,
                                 x=0, y=0))
    return damage("clash", tick=1)


def test_a_dead_letter_keeps_the_sender_the_reason_and_marks_the_write_applied_as_dead(db, logged):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    bad = _clash(db)
    ing.apply([bad, sighting(3, 3, 1.0, write_id="fine")])
    with db() as s:
        dead = s.execute(select(m.DeadLetter)).scalar_one()
        kinds = dict(s.execute(select(m.AppliedWrite.write_id, m.AppliedWrite.kind)).all())
    assert (dead.write_id, dead.kind, dead.sender) == ("clash", "damage", "env/0")
    assert dead.reason.startswith("IntegrityError: (sqlite3.IntegrityError) UNIQUE constraint failed")
    assert "\n" not in dead.reason and "[SQL" not in dead.reason  # the first line of the message only
    assert codec.decode(dead.payload, codec.DamageAssessment) == bad.msg
    assert kinds == {"clash": "dead", "fine": "sighting"}
    assert logged.at(logging.ERROR) == [("write refused by the database (kept in dead_letters)", {
        "write_id": "clash", "kind": "damage", "reason": dead.reason, "refused_so_far": 1})]


def test_dead_letters_are_counted_and_logged_once_per_reason_tag(db, logged):
    ing = Ingestor(db, MissionInfo("m1", 24, 24), limits=LIMITS)
    ing.apply([sighting(3, 3, 1.0)])
    off = [sighting(100, 3, 2.0, write_id=f"off{i}") for i in range(3)]  # off the grid: refused by admission
    ing.apply([*off, sighting(3, 3, 2.0, uav=12, write_id="nouav"), _clash(db)])
    assert ing.stats()["dead_letters"] == 5 and count(db, m.DeadLetter) == 5
    assert ing.stats()["rejected_sighting_outside_grid"] == 3 and ing.stats()["rejected_sighting_unknown_uav"] == 1
    lines = logged.at(logging.ERROR)
    assert [f["write_id"] for _, f in lines] == ["off0", "nouav", "clash"]  # one line per tag a minute
    assert [f["refused_so_far"] for _, f in lines] == [1, 4, 5]
    assert lines[0][1]["reason"].startswith("refused: outside_grid: (100, 3)")
    assert lines[1][1]["reason"].startswith("refused: unknown_uav: uav 12")
    assert LOG_EVERY_S == 60.0


def test_a_dead_letters_reason_is_cut_at_a_thousand_characters(db):
    """The column is ``String(1000)`` (PostgreSQL enforces it); a longer message must not fail the dead letter."""
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    ing._dead_letter(damage("long"), ValueError("x" * 3000 + "\nsecond line"))
    ing._dead_letter(damage("str"), "refused: " + "y" * 2000)
    with db() as s:
        reasons = dict(s.execute(select(m.DeadLetter.write_id, m.DeadLetter.reason)).all())
    assert reasons == {"long": ("ValueError: " + "x" * 3000)[:1000], "str": ("refused: " + "y" * 2000)[:1000]}


# ---------------------------------------------------------------------------------------------- face thumbnails
def _jpeg(side: int = 8) -> bytes:
    ok, data = cv2.imencode(".jpg", np.full((side, side, 3), 128, np.uint8))
    assert ok
    return data.tobytes()


def test_a_bad_face_thumbnail_is_dropped_counted_and_logged_once_per_tag_and_the_sighting_kept(db, logged):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    good, big = _jpeg(), _jpeg()[:2] + b"\xff\xfe" + (65535).to_bytes(2, "big") + b"x" * 65533 + _jpeg()[2:]
    batch = [sighting(5, 5, 1.0, write_id="good", face_jpeg=good),
             sighting(30, 30, 1.0, write_id="junk1", face_jpeg=b"not a jpeg"),
             sighting(50, 50, 1.0, write_id="big", face_jpeg=big),
             sighting(10, 50, 1.0, write_id="junk2", face_jpeg=b"\xff\xd8 nor this"),
             Write("damage", ("env", "0"), codec.DamageAssessment(schema=1, write_id="d", building_id=1, severity=1,
                                                                   uav_id=0, tick=1, x=1, y=1))]
    acks = ing.apply(batch)
    assert sorted(acks[("uav", "1")]) == ["big", "good", "junk1", "junk2"]
    assert [w.msg.face_jpeg for w in batch[:4]] == [good, b"", b"", b""]
    st = ing.stats()
    assert (st["rejected_face_crop_malformed"], st["rejected_face_crop_too_large"], st["applied_sighting"]) == (2, 1, 4)
    assert count(db, m.Sighting) == 4 and count(db, m.Survivor) == 4
    with db() as s:
        assert s.execute(select(m.SurvivorFace.jpeg)).scalars().all() == [good]
    lines = logged.at(logging.WARNING)
    assert [f["write_id"] for _, f in lines] == ["junk1", "big"]
    assert lines[0] == ("dropped a sighting's face thumbnail (the sighting is kept)", {
        "write_id": "junk1", "sender": "uav/1", "reason": codec.face_jpeg_problem(b"not a jpeg"),
        "dropped_so_far": 1})
    assert lines[1][1]["reason"].startswith("too_large:") and lines[1][1]["dropped_so_far"] == 1


# ---------------------------------------------------------------------------------------------- upserts across batches
def test_cells_across_batches_keep_the_earliest_first_and_latest_last_tick_and_count_every_visit(db):
    ing = Ingestor(db, MissionInfo("m1", 4, 4, initial_cell_reward=10.0))
    ing.apply([cells(10, 0, [5, 6])])
    ing.apply([cells(4, 0, [5]), cells(12, 0, [16, 17])])  # a late report of cell 5; two cells off the grid
    ing.apply([cells(20, 0, [5]), cells(8, 0, [6, 99])])
    with db() as s:
        rows = {c.cell: (c.episode, c.first_tick, c.last_tick, c.visits) for c in s.execute(select(m.Cell)).scalars()}
    assert rows == {5: (0, 4, 20, 3), 6: (0, 8, 10, 2)}
    assert ing.stats()["cells_out_of_grid"] == 3  # cell 16 is the first past a 4 x 4 grid
    assert (ing.stats().get("batch_errors", 0), count(db, m.DeadLetter)) == (0, 0)  # the rest of such a write is taken
    rm = ing.reward_map()  # the map of the episode so far: batches add up; it began at tick 4, the earliest covered
    assert (rm.tick, rm.covered) == (20, 2)
    assert rewards(rm)[1, 1] == 0 and rewards(rm)[1, 2] == 20 - 10 and rewards(rm)[0, 0] == 10 + (20 - 4)


def test_cells_of_a_later_episode_are_stored_under_it(db):
    ing = Ingestor(db, MissionInfo("m1", 4, 3))
    ing.apply([cells(3, 0, [7])])
    ing.apply([cells(40, 1, [7, 2]), cells(41, 1, [7])])
    with db() as s:
        rows = sorted((c.episode, c.cell, c.first_tick, c.last_tick, c.visits)
                      for c in s.execute(select(m.Cell)).scalars())
    assert rows == [(0, 7, 3, 3, 1), (1, 2, 40, 40, 1), (1, 7, 40, 41, 2)]
    assert (ing.episode, ing.episode_start, ing.reward_map().covered) == (1, 40, 2)


SEVERE, MODERATE, MINOR = (codec.DamageAssessment.SEVERE, codec.DamageAssessment.MODERATE,
                           codec.DamageAssessment.MINOR)


def test_a_building_keeps_its_latest_assessment_and_a_tie_goes_to_the_newer_write(db):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))

    def buildings():
        with db() as s:
            return {b.building_id: (b.severity, b.assessed_tick, b.x, b.y)
                    for b in s.execute(select(m.Building)).scalars()}

    # in one batch the latest tick wins, whatever the order of the messages
    ing.apply([damage("a", 1, SEVERE, tick=5, x=3, y=4), damage("b", 1, MINOR, tick=3, x=3, y=4),
               damage("c", 2, MODERATE, tick=2, x=7, y=8)])
    assert buildings() == {1: ("severe", 5, 3, 4), 2: ("moderate", 2, 7, 8)}
    assert ing.stats().get("batch_errors", 0) == 0  # taken as one batch, not one write at a time after a failure
    ing.apply([damage("d", 1, MINOR, tick=4, x=3, y=4)])  # late: older than what is stored
    assert buildings() == {1: ("severe", 5, 3, 4), 2: ("moderate", 2, 7, 8)}
    ing.apply([damage("e", 1, MODERATE, tick=5, x=3, y=4), damage("f", 2, SEVERE, tick=9, x=7, y=8)])
    assert buildings() == {1: ("moderate", 5, 3, 4), 2: ("severe", 9, 7, 8)}
    with db() as s:
        rows = s.execute(select(m.DamageAssessment.write_id, m.DamageAssessment.mission, m.DamageAssessment.building_id,
                                m.DamageAssessment.severity, m.DamageAssessment.uav_id, m.DamageAssessment.tick,
                                m.DamageAssessment.x, m.DamageAssessment.y).order_by(m.DamageAssessment.write_id)).all()
    assert [tuple(r) for r in rows] == [
        ("a", "m1", 1, "severe", 0, 5, 3, 4), ("b", "m1", 1, "minor", 0, 3, 3, 4),
        ("c", "m1", 2, "moderate", 0, 2, 7, 8), ("d", "m1", 1, "minor", 0, 4, 3, 4),
        ("e", "m1", 1, "moderate", 0, 5, 3, 4), ("f", "m1", 2, "severe", 0, 9, 7, 8)]


def test_a_uav_keeps_its_newest_state_a_tie_goes_to_the_later_message_and_every_collision_counts(db):
    ing = Ingestor(db, MissionInfo("m1", 12, 12))

    def st(tick, x, hits=0, status=codec.UavState.FLYING, episode=0, z=2, reward=0.0):
        return Write("state", ("uav", "3"), codec.UavState(schema=1, tick=tick, episode=episode, uav_id=3, x=x, y=1,
                                                           z=z, collisions=hits, status=status, reward=reward))

    def uav():
        with db() as s:
            u = s.execute(select(m.Uav)).scalar_one()
            row = (u.mission, u.uav_id, u.tick, u.episode, u.x, u.y, u.z, u.status, u.collisions, u.reward)
            return row, u.updated_at

    ing.apply([st(5, 5, 1, codec.UavState.HOVERING, 1, 3, 1.5), st(5, 6, 2, codec.UavState.LOST, 1, 4, -2.0)])
    assert uav()[0] == ("m1", 3, 5, 1, 6, 1, 4, "lost", 3, -2.0)  # the same tick in one batch: the later message
    first = uav()[1]
    ing.apply([st(5, 7, 0, codec.UavState.FLYING, 1, 1, 0.5)])  # the same tick in a later batch: it wins
    assert uav()[0] == ("m1", 3, 5, 1, 7, 1, 1, "flying", 3, 0.5)
    second = uav()[1]
    assert second > first
    ing.apply([st(4, 1, 1, codec.UavState.HOVERING, 0, 5, 9.0)])  # older: its collision counts, nothing else
    assert uav() == (("m1", 3, 5, 1, 7, 1, 1, "flying", 4, 0.5), second)
    ing.apply([st(9, 2, 0, codec.UavState.STATUS_UNSPECIFIED, 2, 0, 3.25)])  # a status the ingester does not know
    assert uav()[0] == ("m1", 3, 9, 2, 2, 1, 0, "unknown", 4, 3.25)
    assert ing.stats().get("batch_errors", 0) == 0


# ---------------------------------------------------------------------------------------------- counters over batches
def test_duplicates_and_batch_errors_add_up_over_batches(db):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    s1, c1 = sighting(3, 3, 1.0, write_id="s1"), cells(1, 0, [1], write_id="c1")
    ing.apply([s1, c1])
    ing.apply([s1])
    ing.apply([s1, c1, sighting(9, 9, 2.0, write_id="s2")])
    assert ing.stats()["duplicates"] == 3 and ing.stats()["applied_sighting"] == 2
    s3 = sighting(20, 20, 3.0, write_id="s3")
    ing.apply([s3, s3])  # twice in one batch: applied once, the batch taken whole
    assert (ing.stats()["duplicates"], ing.stats()["applied_sighting"], ing.stats().get("batch_errors", 0)) == (4, 3, 0)
    for i in range(2):  # two batches refused for their data
        with db.begin() as s:
            s.add(m.DamageAssessment(write_id=f"clash{i}", mission="m1", building_id=1, severity="minor", uav_id=0,
                                     tick=0, x=0, y=0))
        ing.apply([damage(f"clash{i}")])
    assert ing.stats()["batch_errors"] == 2 and ing.stats()["dead_letters"] == 2


def test_a_resend_of_more_writes_than_one_query_checks_applies_nothing_twice(db):
    """``applied_writes`` is asked in chunks of ``IN_CHUNK`` ids (500): a resend of 1,200 writes is all found."""
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    batch = [cells(1, 0, [i], write_id=f"c{i}") for i in range(1200)]
    ing.apply(batch)
    acks = ing.apply(batch)
    assert len(acks[("env", "0")]) == 1200
    st = ing.stats()
    assert (st["duplicates"], st["applied_cells"], st.get("batch_errors", 0)) == (1200, 1200, 0)
    with db() as s:
        assert s.execute(select(func.max(m.Cell.visits))).scalar() == 1


def test_a_transient_failure_raises_counts_and_rolls_the_memory_back(db):
    """An ``OperationalError`` (here: a table gone) is not the data's fault: nothing is acked or dead-lettered,
    the batch raises, and the in-memory map is rebuilt from the database, which has none of the batch."""
    ing = Ingestor(db, MissionInfo("m1", 12, 12))
    ing.apply([cells(1, 0, [1])])
    with db.begin() as s:
        s.execute(text("DROP TABLE uavs"))
    state = Write("state", ("uav", "3"), codec.UavState(schema=1, tick=2, uav_id=3, x=1, y=1, z=2,
                                                        status=codec.UavState.FLYING))
    for n in (1, 2):
        with pytest.raises(OperationalError):
            ing.apply([cells(5, 0, [7], write_id=f"c{n}"), state])
        assert ing.stats()["batch_errors"] == n
    assert (ing.tick, ing.reward_map().covered, count(db, m.Cell), count(db, m.DeadLetter)) == (1, 1, 1, 0)
    # the same inside the one-write-at-a-time retry of a batch refused for its data
    with pytest.raises(OperationalError):
        ing.apply([_clash(db), cells(6, 0, [8], write_id="c3"), state])
    assert ing.stats()["batch_errors"] == 3 and ing.stats()["dead_letters"] == 1
    assert (ing.tick, ing.reward_map().covered) == (6, 2)  # the cells before the failing write were committed


def test_writes_a_little_ahead_of_the_clock_are_counted_as_deferred_each(db):
    ing = Ingestor(db, MissionInfo("m1", 24, 24), limits=LIMITS)
    ing.apply([cells(1, 0, [1])])
    ahead = [cells(1, 3, [2]), cells(1, 4, [3])]  # more than two episodes ahead, not far ahead
    assert ing.apply(ahead) == {}
    assert ing.stats()["deferred_cells_ahead_of_clock"] == 2 and count(db, m.DeadLetter) == 0


def test_the_clock_follows_the_applied_writes_and_an_empty_batch_leaves_it(db):
    ing = Ingestor(db, MissionInfo("m1", 24, 24), limits=LIMITS)
    assert ing.apply([]) == {} and not ing.clock.known
    ing.apply([cells(1, 0, [1])])
    assert (ing.clock.known, ing.clock.tick, ing.clock.episode) == (True, 1, 0)
    assert Ingestor(db, MissionInfo("m1", 24, 24), limits=LIMITS).clock.known  # a mission at tick 1 has a known clock
    ing.apply([sighting(3, 3, 2.5, write_id="s")])
    assert (ing.clock.tick, ing.clock.time_s) == (2, 2.5)
    again = Ingestor(db, MissionInfo("m1", 24, 24), limits=LIMITS)
    assert again.clock.known and (again.clock.tick, again.clock.time_s) == (2, 2.5)


def test_a_new_episode_starting_with_no_cell_on_the_grid_gives_the_map_a_restart_gives(db):
    """A crash must not change the shared map: the running ingester and one restarted from the file agree,
    also when the new episode's earliest report covers nothing on the grid (it is not stored)."""
    ing = Ingestor(db, MissionInfo("m1", 4, 4, initial_cell_reward=10.0))
    ing.apply([cells(3, 0, [7])])
    ing.apply([cells(40, 1, [99]), cells(45, 1, [2])])  # episode 1 begins with a cell off the grid
    restarted = Ingestor(db, MissionInfo("m1", 4, 4, initial_cell_reward=10.0))
    assert (ing.episode_start, restarted.episode_start) == (45, 45)
    np.testing.assert_array_equal(rewards(ing.reward_map()), rewards(restarted.reward_map()))


def test_a_report_of_no_cells_is_applied_and_covers_nothing(db):
    ing = Ingestor(db, MissionInfo("m1", 4, 4))
    assert ing.apply([cells(3, 0, [], write_id="none")]) == {("env", "0"): ["none"]}
    assert ing.apply([cells(4, 0, [], write_id="none2"), cells(5, 0, [2], write_id="two")]) == {
        ("env", "0"): ["none2", "two"]}
    assert (ing.stats().get("batch_errors", 0), count(db, m.DeadLetter), ing.stats()["applied_cells"]) == (0, 0, 3)
    assert (ing.tick, ing.reward_map().covered, count(db, m.Cell)) == (5, 1, 1)


def test_only_severe_damage_raises_the_priority_of_a_survivor_next_to_it(db):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    ing.apply([damage("sev", 1, SEVERE, x=10, y=10), damage("min", 2, MINOR, x=40, y=40)])
    ing.apply([sighting(10.5, 10, 1.0, FEAR), sighting(40.5, 40, 1.0, FEAR)])  # alike but for the building
    near_severe, near_minor = (k.priority for k in sorted(ing.known_survivors().survivors, key=lambda k: k.x))
    assert near_severe > near_minor
