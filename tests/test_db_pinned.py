"""The numbers the README promises for identification, pinned by literal values (not read back from
the config, so a changed default fails here): face distance 0.6, walk 1.5 m/s with 1.5 cells of
slack on 10 m cells, faceless matches within 2 cells, reacquaintance every 10 s, priority weights."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from services.common import codec
from services.db.engine import open_db
from services.db.ingest import Ingestor, MissionInfo, Write
from services.db.priority import PriorityConfig


@pytest.fixture
def ing(tmp_path):
    engine, sessions = open_db(f"sqlite:///{tmp_path / 'db.sqlite'}")
    yield Ingestor(sessions, MissionInfo("m1", 64, 64))
    engine.dispose()


def face(seed: int = 0) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=128)
    return v / np.linalg.norm(v) * 0.5


def at_distance(base: np.ndarray, d: float, seed: int = 1) -> np.ndarray:
    step = np.random.default_rng(seed).normal(size=128)
    step -= step @ base / (base @ base) * base
    return base + step / np.linalg.norm(step) * d


def seen(x: float, y: float, t: float, enc: np.ndarray | None = None, uav: int = 1) -> Write:
    return Write("sighting", ("uav", str(uav)), codec.Sighting(
        schema=1, write_id=uuid.uuid4().hex, uav_id=uav, tick=int(t), time_s=t, x=x, y=y, confidence=0.9,
        encoding=[] if enc is None else enc.astype(np.float32).tolist()))


@pytest.mark.parametrize(("distance", "people"), [(0.58, 1), (0.62, 2)])
def test_faces_nearer_than_0_6_are_one_person(ing, distance, people):
    a = face()
    ing.apply([seen(10, 10, 1.0, a)])
    ing.apply([seen(10, 10, 2.0, at_distance(a, distance), uav=2)])
    assert len(ing.known) == people


@pytest.mark.parametrize(("cells", "people"), [(16.0, 1), (17.5, 2)])
def test_a_face_match_must_be_walkable_at_1_5_m_per_s(ing, cells, people):
    """100 s apart at 1.5 m/s is 150 m, plus 1.5 cells of slack: 16.5 cells of 10 m."""
    a = face(3)
    ing.apply([seen(5, 5, 0.0, a)])
    ing.apply([seen(5 + cells, 5, 100.0, a, uav=2)])
    assert len(ing.known) == people


@pytest.mark.parametrize(("cells", "people"), [(1.9, 1), (2.2, 2)])
def test_a_faceless_sighting_joins_only_within_2_cells(ing, cells, people):
    ing.apply([seen(20, 20, 1.0)])
    ing.apply([seen(20 + cells, 20, 21.0, uav=2)])  # 20 s: walkable up to 4.5 cells, so 2 cells decide
    assert len(ing.known) == people


@pytest.mark.parametrize(("dt", "moved"), [(9.5, False), (10.5, True)])
def test_a_position_moves_at_most_once_per_10_s(ing, dt, moved):
    a = face(5)
    ing.apply([seen(30, 30, 0.0, a)])
    ing.apply([seen(31, 30, dt, a, uav=2)])
    assert len(ing.known) == 1
    assert (ing.known.pos[0, 0] == 31) == moved


def test_priority_weights_and_alert_threshold():
    p = PriorityConfig()
    assert (p.w_emotion, p.w_stale, p.w_immobile, p.w_damage, p.alert_threshold) == (0.45, 0.2, 0.2, 0.15, 0.5)
