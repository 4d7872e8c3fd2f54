"""The database's mission checks at the bus edge (``services/db/admit.py``) on a real SQLite file:
nonsense that decodes is refused with a reason, dead-lettered and acked, and changes nothing."""

from __future__ import annotations

import uuid

import pytest
from sqlalchemy import func, select

from services.common import codec
from services.db import admit
from services.db import models as m
from services.db.engine import open_db
from services.db.ingest import Ingestor, MissionInfo, Write
from services.env.config import load_scenario

SMALL = load_scenario("small")  # 24 x 24 x 6, 10 UAVs, 100 steps of 2 s
LIMITS = admit.Limits.of(SMALL)


@pytest.fixture
def ing(tmp_path):
    engine, sessions = open_db(f"sqlite:///{tmp_path / 'db.sqlite'}")
    yield Ingestor(sessions, MissionInfo("m1", SMALL.size_x, SMALL.size_y), limits=LIMITS)
    engine.dispose()


def sighting(x: float = 3.0, y: float = 4.0, t: float = 2.0, tick: int = 1, uav: int = 1) -> Write:
    return Write("sighting", ("uav", str(uav)), codec.Sighting(schema=1, write_id=uuid.uuid4().hex, uav_id=uav,
                                                               tick=tick, time_s=t, x=x, y=y, confidence=0.9))


def cells(episode: int = 0, tick: int = 1, idx: tuple = (5, 6)) -> Write:
    return Write("cells", ("env", "0"), codec.CoveredCells(schema=1, write_id=uuid.uuid4().hex, tick=tick,
                                                           episode=episode, cells=list(idx)))


def damage(severity: int = 3, x: int = 2, y: int = 2) -> Write:
    return Write("damage", ("env", "0"), codec.DamageAssessment(
        schema=1, write_id=uuid.uuid4().hex, building_id=1, severity=severity, uav_id=0, tick=1, x=x, y=y))


def state(x: int = 1, y: int = 1, z: int = 2, uav: int = 0, episode: int = 0) -> Write:
    return Write("state", ("uav", str(uav)), codec.UavState(schema=1, tick=1, episode=episode, uav_id=uav, x=x, y=y,
                                                            z=z, status=codec.UavState.FLYING))


def rows(ing: Ingestor, table) -> int:
    with ing.sessions() as s:
        return s.execute(select(func.count()).select_from(table)).scalar()


@pytest.mark.parametrize(("write", "tag"), [
    (sighting(x=1e300), "outside_grid"), (sighting(y=-0.5), "outside_grid"), (sighting(x=float("nan")), "outside_grid"),
    (sighting(t=1e300), "bad_time"), (sighting(t=1e6), "far_ahead_of_clock"), (sighting(t=float("inf")), "bad_time"),
    (sighting(uav=10), "unknown_uav"),
    (sighting(tick=2**63 - 1), "bad_tick"), (cells(episode=2**32 - 1), "far_ahead_of_clock"),
    (cells(idx=(24 * 24,)), "outside_grid"), (cells(tick=2**63 - 1), "bad_tick"), (damage(severity=4), "bad_severity"),
    (damage(severity=0), "bad_severity"), (damage(x=24), "outside_grid"), (state(z=6), "outside_grid"),
    (state(uav=99), "unknown_uav"), (state(episode=500), "far_ahead_of_clock")])
def test_nonsense_is_refused_dead_lettered_acked_and_changes_nothing(ing, write, tag):
    ing.apply([cells(), sighting(t=2.0)])  # the mission's clock: tick 1, episode 0, 2 s
    before = (ing.clock.tick, ing.clock.episode, ing.clock.time_s, len(ing.known), ing.map_last.copy())
    good = [sighting(5, 5, 3.0, tick=2), state(uav=3)]
    acks = ing.apply([good[0], write, good[1]])
    if write.write_id:
        assert write.write_id in sum(acks.values(), [])  # acked as dead: its sender stops resending
        with ing.sessions() as s:
            dead = s.execute(select(m.DeadLetter)).scalar_one()
        assert dead.write_id == write.write_id and dead.reason.startswith(f"refused: {tag}")
    assert ing.stats()[f"rejected_{write.kind}_{tag}"] == 1
    assert ing.stats().get("applied_sighting") == 2 and ing.stats().get("applied_state") == 1  # its neighbours
    assert ing.clock.episode == before[1] and ing.clock.time_s == 3.0 and ing.clock.tick == 2
    assert len(ing.known) == 2 and (ing.map_last == before[4]).all()


def test_a_database_started_late_takes_the_mission_clock_from_its_first_write(ing):
    """A fresh database joining a mission at tick 5000 must not refuse the mission: before the clock
    is known only the absolute bounds apply; after it, a leap far ahead is refused."""
    late = sighting(t=10_000.0, tick=5000)
    assert ing.apply([late]) == {("uav", "1"): [late.msg.write_id]} and rows(ing, m.Sighting) == 1
    assert ing.clock.known and ing.clock.tick == 5000 and ing.clock.time_s == 10_000.0
    leap = sighting(t=10_000.0 + 100 * LIMITS.time_slack_s, tick=5001)
    ing.apply([leap])
    assert rows(ing, m.Sighting) == 1 and ing.stats()["rejected_sighting_far_ahead_of_clock"] == 1


def test_a_write_a_little_ahead_after_an_outage_waits_unacked_for_the_clock(ing):
    """The database missed the Ticks of an outage; the outboxes resend what waited, a few episodes
    ahead of its clock. Nothing real is refused: held back (not acked), then taken."""
    ing.apply([cells(tick=1), sighting(t=2.0)])
    later = sighting(t=2.0 + 3 * LIMITS.time_slack_s, tick=1 + 3 * LIMITS.tick_slack)
    assert ing.apply([later]) == {} and ing.stats()["deferred_sighting_ahead_of_clock"] == 1
    assert rows(ing, m.DeadLetter) == 0 and rows(ing, m.Sighting) == 1
    ing.clock.advance(later.msg.tick, 0, later.msg.time_s)  # the env's next Tick
    assert ing.apply([later]) == {("uav", "1"): [later.msg.write_id]} and rows(ing, m.Sighting) == 2


def test_ticks_of_another_mission_or_leaping_ahead_are_refused():
    clock = admit.Clock()
    tick = codec.Tick(schema=1, mission="m1", tick=100, episode=1, world_time_s=200.0)
    assert admit.tick_problem(tick, "m1", LIMITS, clock) is None  # the first tick sets an unknown clock
    assert admit.tag(admit.tick_problem(codec.Tick(schema=1, mission="m1", world_time_s=1e300), "m1", LIMITS,
                                        clock)) == "bad_time"
    clock.advance(100, 1, 200.0)
    other = codec.Tick(schema=1, mission="m2", tick=101, episode=1, world_time_s=1e12)
    assert admit.tag(admit.tick_problem(other, "m1", LIMITS, clock)) == "other_mission"
    leap = codec.Tick(schema=1, mission="m1", tick=101, episode=1, world_time_s=1e12)
    assert admit.tag(admit.tick_problem(leap, "m1", LIMITS, clock)) == "far_ahead_of_clock"
    outage = codec.Tick(schema=1, mission="m1", tick=100 + 5 * LIMITS.tick_slack, episode=9, world_time_s=4000.0)
    assert admit.tick_problem(outage, "m1", LIMITS, clock) is None  # ticks after an outage move the clock on
    on_time = codec.Tick(schema=1, mission="m1", tick=100 + LIMITS.tick_slack, episode=3, world_time_s=600.0)
    assert admit.tick_problem(on_time, "m1", LIMITS, clock) is None  # a restarted env, two episodes on
    assert admit.tag(admit.tick_problem(codec.Tick(schema=1, mission="m1", tick=2**60), "m1", LIMITS,
                                        admit.Clock())) == "bad_tick"
