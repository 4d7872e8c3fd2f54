"""Shared helpers for the database REST tests: a real uvicorn server, seeded data, tokens for each role.

``tests/`` has no ``__init__.py``, so pytest puts it on ``sys.path`` and tests import this module as
``from db_fixtures import ...``.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import uvicorn
from sqlalchemy import func, insert, select
from sqlalchemy.orm import Session, sessionmaker

from services.common.codec import EMOTIONS, FACE_ENCODING_DIM
from services.db.auth import AuthConfig
from services.db.models import (
    ALERT_STATES,
    SEVERITIES,
    SURVIVOR_STATUSES,
    Alert,
    Building,
    Cell,
    Mission,
    Sighting,
    Survivor,
    SurvivorEncoding,
    Uav,
)

READER_TOKEN = "reader-token-7f3a9c2e41b8d605"
RESPONDER_TOKEN = "responder-token-c41e0b9d72a35f18"
ADMIN_TOKEN = "admin-token-9d2b6e8f03c147a5"
AUTH = AuthConfig.from_entries([
    {"name": "team-a", "role": "reader", "token": READER_TOKEN},
    {"name": "medic-1", "role": "responder", "token": RESPONDER_TOKEN},
    {"name": "ground", "role": "admin", "token": ADMIN_TOKEN},
])
SIZE_X, SIZE_Y = 20, 15


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@contextlib.contextmanager
def serve(app, timeout_s: float = 10.0) -> Iterator[str]:
    """Run ``app`` under a real uvicorn on 127.0.0.1 (an OS-chosen port) in a thread; yield its base URL."""
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning"))
    thread = threading.Thread(target=server.run, name="uvicorn-test", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout_s)


@dataclass
class Populated:
    """The rows :func:`populate` inserted, as dicts keyed by column name, to check responses against."""

    mission: dict
    survivors: list[dict] = field(default_factory=list)
    sightings: list[dict] = field(default_factory=list)
    alerts: list[dict] = field(default_factory=list)
    buildings: list[dict] = field(default_factory=list)
    cells: list[dict] = field(default_factory=list)
    uavs: list[dict] = field(default_factory=list)
    encodings: dict[int, bytes] = field(default_factory=dict)  # survivor id -> float32 blob

    def survivor(self, survivor_id: int) -> dict:
        return next(s for s in self.survivors if s["id"] == survivor_id)


def populate(sessions: sessionmaker[Session], mission: str, n_survivors: int, n_sightings: int,
             seed: int) -> Populated:
    """Insert a seeded mission with survivors, sightings, alerts, buildings, cells and UAVs (bulk inserts).

    Priorities are rounded to 2 decimals so that ties exist (to test stable pages); about 70 % of the
    survivors carry a random float32 face encoding; survivors above priority 0.7 have one alert each.
    """
    rng = np.random.default_rng(seed)
    with sessions() as s:
        first_id = (s.scalar(select(func.max(Survivor.id))) or 0) + 1
        first_alert = (s.scalar(select(func.max(Alert.id))) or 0) + 1
    mrow = {"id": mission, "scenario": "test", "size_x": SIZE_X, "size_y": SIZE_Y, "cell_m": 10.0,
            "initial_cell_reward": 10.0, "last_tick": 500, "last_episode": 1, "last_time_s": 500.0}
    out = Populated(mission=mrow)
    emotions = (*EMOTIONS, "unknown")
    for i in range(n_survivors):
        first = float(rng.uniform(0, 400))
        scores = rng.dirichlet(np.ones(len(EMOTIONS))).round(4).tolist() if rng.random() < 0.8 else None
        enc = rng.standard_normal(FACE_ENCODING_DIM).astype("<f4").tobytes() if rng.random() < 0.7 else None
        x, y = float(rng.uniform(0, SIZE_X - 1)), float(rng.uniform(0, SIZE_Y - 1))
        out.survivors.append({
            "id": first_id + i, "mission": mission, "first_seen_s": round(first, 3),
            "last_seen_s": round(first + float(rng.uniform(0, 100)), 3), "last_reacq_s": round(first, 3),
            "x": x, "y": y, "first_x": x, "first_y": y, "max_disp": 0.0, "sightings": 1, "reacquaintances": 0,
            "emotion": emotions[int(rng.integers(len(emotions)))], "emotion_scores": scores,
            "priority": round(float(rng.uniform(0, 1)), 2),
            "status": SURVIVOR_STATUSES[int(rng.integers(len(SURVIVOR_STATUSES)))], "has_encoding": enc is not None})
        if enc is not None:
            out.encodings[first_id + i] = enc
    owners = rng.integers(0, max(n_survivors, 1), size=n_sightings)
    for i in range(n_sightings if n_survivors else 0):
        sv = out.survivors[int(owners[i])]
        out.sightings.append({
            "write_id": f"{mission}-w{i}", "mission": mission, "survivor_id": sv["id"],
            "uav_id": int(rng.integers(4)), "tick": int(rng.integers(500)),
            "time_s": round(float(rng.uniform(0, 500)), 3), "x": sv["x"], "y": sv["y"],
            "confidence": round(float(rng.uniform(0.3, 1.0)), 3), "emotion_scores": None, "track_id": 0,
            "matched_by": "face", "face_distance": None, "reacquainted": False})
    for sv in out.survivors:
        if sv["priority"] >= 0.7:
            out.alerts.append({"id": first_alert + len(out.alerts), "mission": mission, "survivor_id": sv["id"],
                               "priority": sv["priority"], "state": ALERT_STATES[len(out.alerts) % 3], "note": ""})
    out.buildings = [{"mission": mission, "building_id": b, "x": int(rng.integers(SIZE_X)),
                      "y": int(rng.integers(SIZE_Y)), "severity": SEVERITIES[int(rng.integers(3))],
                      "assessed_tick": int(rng.integers(500))} for b in range(30)]
    for episode, (t0, t1) in enumerate(((0, 200), (300, 500))):
        for c in rng.choice(SIZE_X * SIZE_Y, size=SIZE_X * SIZE_Y // 3, replace=False):
            a, b = sorted(int(v) for v in rng.integers(t0, t1 + 1, size=2))
            out.cells.append({"mission": mission, "episode": episode, "cell": int(c), "first_tick": a,
                              "last_tick": b, "visits": 1})
    out.uavs = [{"mission": mission, "uav_id": u, "tick": 500, "episode": 1, "x": u, "y": u, "z": 1,
                 "status": "flying", "collisions": 0, "reward": 0.5} for u in (3, 0, 2, 1)]
    with sessions() as s:
        s.execute(insert(Mission), [mrow])
        encodings = [{"survivor_id": k, "encoding": v} for k, v in out.encodings.items()]
        for table, rows in ((Survivor, out.survivors), (SurvivorEncoding, encodings), (Sighting, out.sightings),
                            (Alert, out.alerts),
                            (Building, out.buildings), (Cell, out.cells), (Uav, out.uavs)):
            if rows:
                s.execute(insert(table), rows)
        s.commit()
    return out
