"""The ingester on a real SQLite file: idempotent writes, identification into survivors, alerts, reload."""

from __future__ import annotations

import uuid

import numpy as np
import pytest
from sqlalchemy import func, select

from services.common import codec
from services.common.config import ConfigError
from services.db import models as m
from services.db.engine import open_db
from services.db.ingest import Ingestor, MissionInfo, Write

FEAR = [0, 0, 1, 0, 0, 0, 0]
HAPPY = [0, 0, 0, 1, 0, 0, 0]


@pytest.fixture(params=["sqlite", "postgresql"])
def db(request, tmp_path):
    """Every ingestion test runs on SQLite and on a real PostgreSQL server (skipped where there is none)."""
    url = f"sqlite:///{tmp_path / 'db.sqlite'}" if request.param == "sqlite" else request.getfixturevalue("postgres_db")
    engine, sessions = open_db(url)
    yield sessions
    engine.dispose()


def faces(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 0.09, (n, 128)).astype(np.float32)


def sighting(x: float, y: float, t: float, enc: np.ndarray | None = None, emotion=None, track: int = 0,
             uav: int = 1, write_id: str | None = None) -> Write:
    g = codec.Sighting(schema=1, write_id=write_id or uuid.uuid4().hex, uav_id=uav, tick=int(t), time_s=t, x=x, y=y,
                       confidence=0.9, emotion_scores=emotion or [], track_id=track,
                       encoding=[] if enc is None else enc.tolist())
    return Write("sighting", ("uav", str(uav)), g)


def cells(write_id: str, tick: int, episode: int, idx: list[int]) -> Write:
    return Write("cells", ("env", "0"), codec.CoveredCells(schema=1, write_id=write_id, tick=tick, episode=episode,
                                                           cells=idx))


def count(sessions, table) -> int:
    with sessions() as s:
        return s.execute(select(func.count()).select_from(table)).scalar()


def test_a_resent_write_is_acked_again_but_applied_once(db):
    ing = Ingestor(db, MissionInfo("m1", 12, 12))
    f = faces(1)[0]
    batch = [sighting(2, 2, 1.0, f, FEAR, write_id="s1"), cells("c1", 1, 0, [5, 6]),
             Write("damage", ("env", "0"), codec.DamageAssessment(schema=1, write_id="d1", building_id=3, severity=3,
                                                                   uav_id=1, tick=1, x=4, y=4))]
    first = ing.apply(batch)
    again = ing.apply(batch + [batch[0]])  # a resend, and a duplicate inside the batch
    assert first == {("uav", "1"): ["s1"], ("env", "0"): ["c1", "d1"]}
    assert again[("uav", "1")] == ["s1", "s1"] and again[("env", "0")] == ["c1", "d1"]
    assert count(db, m.Sighting) == 1 and count(db, m.Survivor) == 1 and count(db, m.DamageAssessment) == 1
    with db() as s:
        assert [c.visits for c in s.execute(select(m.Cell)).scalars()] == [1, 1]
    assert ing.stats()["duplicates"] == 4


def test_cells_accumulate_visits_and_the_map_follows_the_latest_episode(db):
    ing = Ingestor(db, MissionInfo("m1", 4, 3, initial_cell_reward=10.0))
    ing.apply([cells("a", 2, 0, [0, 1]), cells("b", 5, 0, [1, 2]), cells("bad", 5, 0, [12, 99])])
    with db() as s:
        rows = {c.cell: (c.first_tick, c.last_tick, c.visits) for c in s.execute(select(m.Cell)).scalars()}
    assert rows == {0: (2, 2, 1), 1: (2, 5, 2), 2: (5, 5, 1)}
    assert ing.stats()["cells_out_of_grid"] == 2
    rm = ing.reward_map()
    r = np.frombuffer(rm.rewards, "<f4").reshape(4, 3)
    assert r[0, 0] == 3 and r[0, 1] == 0 and r[0, 2] == 0  # now = tick 5
    assert r[3, 2] == 10 + (5 - 2)  # never covered: initial + steps since the episode began
    ing.apply([cells("c", 41, 1, [7])])  # episode 1 starts: a fresh map
    rm = ing.reward_map()
    assert (rm.episode, rm.covered) == (1, 1)
    assert count(db, m.Cell) == 4


def test_sightings_become_survivors_by_face_track_and_position(db):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    f = faces(3)
    rng = np.random.default_rng(1)
    noisy = lambda i: f[i] + rng.normal(0, 0.01, 128).astype(np.float32)  # noqa: E731
    ing.apply([sighting(10, 10, 0.0, noisy(0), FEAR), sighting(40, 40, 0.0, noisy(1), HAPPY)])
    ing.apply([sighting(10.5, 10, 20.0, noisy(0), FEAR),   # same face, plausible -> survivor 1
               sighting(40, 41, 20.0, noisy(2), HAPPY),    # another face right there -> a new survivor
               sighting(10.2, 10.1, 21.0)])                # faceless, close to survivor 1 -> survivor 1
    with db() as s:
        surv = s.execute(select(m.Survivor).order_by(m.Survivor.id)).scalars().all()
        how = [g.matched_by for g in s.execute(select(m.Sighting).order_by(m.Sighting.time_s, m.Sighting.x))
               .scalars()]
    assert [x.sightings for x in surv] == [3, 1, 1]
    assert how.count("new") == 3 and "face" in how and "position" in how
    assert surv[0].emotion == "fear" and surv[1].emotion == "happy"
    with db() as s:
        blob = s.get(m.SurvivorEncoding, surv[0].id).encoding
    assert surv[0].has_encoding and len(blob) == 128 * 4


def test_reacquaintance_moves_a_survivor_only_after_the_interval(db):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    f = faces(1)[0]
    ing.apply([sighting(10, 10, 0.0, f)])
    ing.apply([sighting(10.8, 10, 5.0, f)])  # within 10 s: recorded, not moved
    with db() as s:
        x = s.execute(select(m.Survivor.x, m.Survivor.reacquaintances)).one()
    assert x == (10.0, 0)
    ing.apply([sighting(11.5, 10, 15.0, f)])
    with db() as s:
        x = s.execute(select(m.Survivor.x, m.Survivor.reacquaintances, m.Survivor.sightings)).one()
    assert x == (11.5, 1, 3)


def test_a_distressed_immobile_survivor_near_severe_damage_raises_one_alert(db):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    f = faces(2)
    ing.apply([Write("damage", ("env", "0"), codec.DamageAssessment(
        schema=1, write_id="d", building_id=1, severity=codec.DamageAssessment.SEVERE, uav_id=0, tick=1, x=20, y=20))])
    for t in (0.0, 40.0, 80.0, 120.0):  # still for two minutes, afraid, next to a severe building
        ing.apply([sighting(21, 20, t, f[0], FEAR), sighting(50, 50, t + 1, f[1], HAPPY)])
    with db() as s:
        surv = s.execute(select(m.Survivor).order_by(m.Survivor.id)).scalars().all()
        alerts = s.execute(select(m.Alert)).scalars().all()
    assert surv[0].priority > surv[1].priority
    assert [(a.survivor_id, a.state) for a in alerts] == [(surv[0].id, "open")]
    assert surv[0].status == "alerted" and surv[1].status == "located"
    ing.apply([sighting(21, 20, 200.0, f[0], FEAR)])
    assert count(db, m.Alert) == 1  # an open alert is not raised twice


def test_refresh_raises_alerts_as_time_passes_without_sightings(db):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    f = faces(1)[0]
    ing.apply([sighting(5, 5, 0.0, f, FEAR), sighting(5, 5, 70.0, f, FEAR)])  # afraid and still: 0.65
    assert count(db, m.Alert) == 1
    f2 = faces(2, seed=5)[1]
    ing.apply([sighting(30, 30, 70.0, f2, [0, 0, 0, 0, 0, 1, 0])])  # sad, just seen: below the threshold
    with db() as s:
        p0 = s.execute(select(m.Survivor.priority).where(m.Survivor.id == 2)).scalar()
    assert ing.refresh(70.0 + 3600.0) == 1  # an hour unseen pushes the sad one over
    with db() as s:
        p1 = s.execute(select(m.Survivor.priority).where(m.Survivor.id == 2)).scalar()
    assert p1 > p0 and count(db, m.Alert) == 2


def test_uav_states_keep_the_latest_tick_and_sum_collisions(db):
    ing = Ingestor(db, MissionInfo("m1", 12, 12))

    def st(tick, x, hits):
        return Write("state", ("uav", "3"), codec.UavState(schema=1, tick=tick, uav_id=3, x=x, y=1, z=2,
                                                           collisions=hits, status=codec.UavState.FLYING))

    ing.apply([st(5, 5, 1), st(4, 4, 1)])
    ing.apply([st(3, 3, 1)])  # late: counted, does not move the UAV back
    with db() as s:
        u = s.execute(select(m.Uav)).scalar_one()
    assert (u.tick, u.x, u.collisions, u.status) == (5, 5, 3, "flying")


def test_a_new_ingester_resumes_from_the_database(db):
    a = Ingestor(db, MissionInfo("m1", 64, 64))
    f = faces(2)
    a.apply([sighting(10, 10, 0.0, f[0], FEAR), sighting(30, 30, 0.0, f[1]), cells("c", 3, 0, [1, 2])])
    b = Ingestor(db, MissionInfo("m1", 64, 64))
    assert len(b.known) == 2 and np.allclose(b.known.encoding, a.known.encoding)
    assert (b.map_last == a.map_last).all() and b.tick == a.tick
    b.apply([sighting(10.5, 10, 30.0, f[0], FEAR)])  # matched to the survivor a made, not a new one
    assert count(db, m.Survivor) == 2
    with pytest.raises(ConfigError, match="already in the database"):
        Ingestor(db, MissionInfo("m1", 32, 32))


def test_a_write_the_database_refuses_goes_to_dead_letters_without_blocking_the_batch(db):
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    f = faces(2, 9)
    ing.apply([sighting(10, 10, 0.0, f[0], write_id="first")])
    with db.begin() as s:  # a row the sender could not know about: the same damage write id, applied elsewhere
        s.add(m.DamageAssessment(write_id="clash", mission="m1", building_id=1, severity="minor", uav_id=0, tick=0,
                                 x=0, y=0))
    bad = Write("damage", ("env", "0"), codec.DamageAssessment(schema=1, write_id="clash", building_id=1, severity=1,
                                                                uav_id=0, tick=1, x=1, y=1))
    acks = ing.apply([sighting(20, 20, 1.0, f[1], write_id="good"), bad])
    assert acks == {("uav", "1"): ["good"], ("env", "0"): ["clash"]}  # both acked: neither returns
    with db() as s:
        assert s.execute(select(m.Sighting.write_id).order_by(m.Sighting.write_id)).scalars().all() == ["first", "good"]
        dead = s.execute(select(m.DeadLetter)).scalar_one()
    assert dead.write_id == "clash" and "Integrity" in dead.reason
    assert codec.decode(dead.payload, codec.DamageAssessment).building_id == 1
    assert len(ing.known) == 2 and ing.stats()["batch_errors"] == 1 and ing.stats()["dead_letters"] == 1
    assert ing.apply([bad]) == {("env", "0"): ["clash"]} and ing.stats()["dead_letters"] == 1  # a resend: acked


@pytest.mark.parametrize("bad", ["tick", "severity"])
def test_a_write_that_raises_outside_sqlalchemy_is_dead_lettered_and_its_neighbours_acked(db, bad):
    """50 good sightings beside one whose tick overflows SQLite's INTEGER, or 20 damage assessments
    beside one with an unknown severity: every good write is applied and acked, the bad one is acked
    as dead, and a resend of the whole batch applies nothing twice."""
    ing = Ingestor(db, MissionInfo("m1", 64, 64))
    if bad == "tick":
        good = [sighting(1 + i % 60, 2, float(i), write_id=f"g{i}") for i in range(50)]
        wrong = sighting(5, 5, 1.0, write_id="bad")
        wrong.msg.tick = 2**64 - 1
    else:
        good = [Write("damage", ("env", "0"), codec.DamageAssessment(schema=1, write_id=f"g{i}", building_id=i,
                                                                      severity=1 + i % 3, uav_id=0, tick=1, x=1, y=1))
                for i in range(20)]
        wrong = Write("damage", ("env", "0"), codec.DamageAssessment(schema=1, write_id="bad", building_id=99,
                                                                      severity=4, uav_id=0, tick=1, x=1, y=1))
    batch = [*good[: len(good) // 2], wrong, *good[len(good) // 2:]]
    acks = ing.apply(batch)
    assert sorted(sum(acks.values(), [])) == sorted([w.write_id for w in good] + ["bad"])
    table = m.Sighting if bad == "tick" else m.DamageAssessment
    assert count(db, table) == len(good)
    with db() as s:
        dead = s.execute(select(m.DeadLetter)).scalar_one()
    assert dead.write_id == "bad" and dead.reason
    assert ing.stats()["dead_letters"] == 1
    again = ing.apply(batch)  # the sender never got the acks: everything is acked again, nothing applied twice
    assert sorted(sum(again.values(), [])) == sorted(sum(acks.values(), []))
    assert count(db, table) == len(good) and count(db, m.DeadLetter) == 1
