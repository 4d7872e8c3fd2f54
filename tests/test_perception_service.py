"""The perception chain as real processes on the bus: manager + stage workers -> sightings in the database.

Real parts: a `dreus router`, `dreus db serve` on a SQLite file, `dreus perception manager` with its
outbox, one worker process per stage (two detector replicas), real weights, real photos from installed
packages as camera frames, and a real SIGKILL of a detector replica in the middle of the stream.
"""

from __future__ import annotations

import importlib.util
import json
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import wait_for
from test_db_service import start_db, stop

from services.common import codec
from services.common.bus import Bus, BusConfig

PY = [sys.executable, "-m", "services.cli"]
ASSETS = Path(importlib.util.find_spec("ultralytics").submodule_search_locations[0]) / "assets"


def start(router: str, log: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([*PY, "perception", *args, "--router", router, "--mission", "p1"],
                            stdout=subprocess.PIPE, stderr=open(log, "ab"), text=True)  # noqa: SIM115


def jpeg_frame(path: Path, uav: int, tick: int) -> codec.CameraFrame:
    image = cv2.imread(str(path))
    h, w = image.shape[:2]
    return codec.CameraFrame(tick=tick, uav_id=uav, jpeg=cv2.imencode(".jpg", image)[1].tobytes(), x=4, y=4, z=1,
                             width=w, height=h, cell_m=10.0, time_s=10.0 * tick, view_cells=1.0)


def rows(db: Path, sql: str) -> list[tuple]:
    with sqlite3.connect(db) as conn:
        return conn.execute(sql).fetchall()


class Lines:
    """The manager's stdout stats lines, read on a thread."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.items: list[dict] = []
        threading.Thread(target=lambda: self.items.extend(json.loads(x) for x in proc.stdout), daemon=True).start()

    def last(self) -> dict:
        return self.items[-1] if self.items else {}

    def stage(self, name: str) -> dict:
        return next((s for s in self.last().get("perception", {}).get("stages", []) if s["stage"] == name), {})


@pytest.mark.timeout(300)
def test_frames_through_the_stage_workers_become_sightings_in_the_database(router, tmp_path) -> None:
    dbfile, log = tmp_path / "db.sqlite", tmp_path / "perception.log"
    db, _ = start_db(router, "p1", dbfile, tmp_path / "db.log")
    manager = start(router, log, "manager", "--outbox", str(tmp_path / "outbox.sqlite"), "--stats-s", "0.5")
    workers = {name: start(router, log, "worker", "--stage", stage, "--replica", rep, "--threads", "1")
               for name, stage, rep in (("detect0", "detect", "0"), ("detect1", "detect", "1"),
                                        ("face", "face", "0"), ("describe", "describe", "0"))}
    stats = Lines(manager)
    frames = {0: ASSETS / "bus.jpg", 1: ASSETS / "bus.jpg", 2: ASSETS / "zidane.jpg"}
    try:
        with Bus(BusConfig(mission="p1", connect=(router,)), "test", 0) as bus:
            assert wait_for(lambda: all(stats.stage(s).get("replicas", 0) >= (2 if s == "detect" else 1)
                                        for s in codec.PERCEPTION_STAGES), 120), stats.last()

            def send(tick: int) -> None:
                for uav, path in frames.items():
                    bus.publish(bus.keys.uav(uav, "camera"), jpeg_frame(path, uav, tick))

            for tick in range(1, 5):
                send(tick)
                time.sleep(1.0)
            # bad input: not a JPEG at all (the bus drops it), and a JPEG header over garbage (the worker refuses it)
            bus.session.put(bus.keys.uav(0, "camera"), b"garbage", encoding=codec.encoding_of(codec.CameraFrame))
            bad = jpeg_frame(frames[0], 0, 5)
            bad.jpeg = b"\xff\xd8\xff\xe0" + bytes(400)
            bus.publish(bus.keys.uav(0, "camera"), bad)
            # both counted before a replica is killed (the refusal of the one it holds would die with it)
            assert wait_for(lambda: stats.last().get("perception", {}).get("bad_frames", 0) >= 2, 60), stats.last()
            workers["detect0"].send_signal(signal.SIGKILL)  # a replica dies mid-stream
            for tick in range(6, 10):
                send(tick)
                time.sleep(1.0)
            assert wait_for(lambda: stats.stage("detect").get("replicas") == 1, 15), stats.last()
            assert wait_for(lambda: stats.last().get("outbox_pending") == 0 and stats.stage("describe").get(
                "depth") == 0 and stats.stage("detect").get("in_flight") == 0, 60), stats.last()
    finally:
        for p in [*workers.values(), manager]:
            stop(p)
        stop(db)
    final = stats.last()["perception"]
    assert final["bad_frames"] >= 2, final
    assert final["frames_in"] >= 24
    detect = stats.stage("detect")
    assert detect["done"] >= 12 and detect["busy_p50_ms"] > 0
    # in the database: each bus.jpg stream's 4 people under their tracks, and Ancelotti's face from zidane.jpg
    got = rows(dbfile, "SELECT uav_id, track_id, emotion_scores IS NOT NULL FROM sightings")
    tracks = {u: {t for uu, t, _ in got if uu == u and t} for u in frames}
    assert len(tracks[0]) >= 4 and len(tracks[1]) >= 4 and len(tracks[2]) >= 1, tracks
    assert any(u == 2 and faced for u, _, faced in got)
    assert rows(dbfile, "SELECT count(*) FROM survivor_encodings")[0][0] >= 1
    # and each faced survivor's latest face thumbnail, as describe cut it: a whole JPEG of at most 64 px
    faces = rows(dbfile, "SELECT jpeg, width, height FROM survivor_faces")
    assert faces and all(codec.face_jpeg_problem(j) is None and codec.jpeg_size(j) == (w, h) and max(w, h) <= 64
                         for j, w, h in faces), [(len(j), w, h) for j, w, h in faces]
    assert manager.returncode == 0


def test_the_env_publishes_every_uav_s_camera_with_its_pose_and_the_truth_apart(router, tmp_path) -> None:
    from services.env.config import load_scenario
    from services.perception.pipeline import view_of

    frames: list[codec.CameraFrame] = []
    truths: dict[tuple[int, int], codec.CameraTruth] = {}
    with Bus(BusConfig(mission="p2", connect=(router,)), "test", 0) as bus:
        bus.subscribe(bus.keys.uav("*", "camera"), codec.CameraFrame, lambda k, m: frames.append(m))
        bus.subscribe(bus.keys.uav("*", "truth"), codec.CameraTruth,
                      lambda k, m: truths.__setitem__((m.uav_id, m.tick), m))
        env = subprocess.run([*PY, "env", "--scenario", "tiny", "--episodes", "1", "--router", router, "--mission",
                              "p2", "--wait-uavs", "0", "--deadline-ms", "1", "--camera", "--camera-every", "2",
                              "--camera-px", "320"], capture_output=True, text=True, timeout=120)
        assert env.returncode == 0, env.stderr[-2000:]
        assert wait_for(lambda: len(frames) >= 3 * 20 * 0.9, 10)
    world = load_scenario("tiny")
    assert {f.uav_id for f in frames} == {0, 1, 2} and all(f.tick % 2 == 0 for f in frames)
    for f in frames:
        image = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (320, 320, 3) == (f.height, f.width, 3)
        assert f.time_s == f.tick * world.step_s and f.view_cells >= 1 and f.cell_m == world.cell_m
        # the view is centred on the UAV's cell: the frame's centre pixel is there on the ground
        centre = view_of(f).to_ground(np.array([[160.0, 160.0]]))[0]
        np.testing.assert_allclose(centre, [f.x + 0.5, f.y + 0.5], atol=1e-6)
    # ground truth goes on its own key: never inside the frame the chain gets
    assert len(truths) >= len(frames) * 0.9
    assert any(len(t.survivor_ids) for t in truths.values())
    for t in truths.values():
        assert len(t.boxes) == 4 * len(t.survivor_ids) and all(0 <= i < world.survivors for i in t.survivor_ids)


def test_a_malformed_face_crop_on_the_bus_is_dropped_counted_and_logged(router) -> None:
    """A describe job (or a face result) whose crop is not a well-formed PNG never reaches the worker's handler:
    the bus drops it, counts it under its key and logs why, as any malformed payload; the next good job goes on."""
    import logging

    from conftest import subscribed

    good_crop = cv2.imencode(".png", np.zeros((40, 40, 3), np.uint8))[1].tobytes()

    def describe_job(job_id: int, image: bytes) -> codec.PerceptionJob:
        return codec.PerceptionJob(schema=1, job_id=job_id, stage="describe", faces=codec.FaceCrops(
            schema=1, tick=1, uav_id=0, faces=[codec.FaceCrops.Face(track_id=1, image=image,
                                                                   format=codec.FaceCrops.Face.PNG, x0=10, y0=10,
                                                                   x1=30, y1=30, pad_grey=80.0)]))

    class Records(logging.Handler):
        def __init__(self) -> None:
            super().__init__()
            self.items: list[logging.LogRecord] = []

        def emit(self, record: logging.LogRecord) -> None:
            self.items.append(record)

    log, records, got = logging.getLogger("test.crops"), Records(), []
    log.addHandler(records)
    flipped = bytearray(good_crop)
    flipped[len(flipped) // 2] ^= 0x10
    with Bus(BusConfig(mission="p3", connect=(router,)), "worker", 0, log=log) as worker, \
            Bus(BusConfig(mission="p3", connect=(router,)), "manager", 0) as manager:
        key = worker.keys.perception("work", "describe", 0)
        worker.subscribe(key, codec.PerceptionJob, lambda k, m: got.append(m.job_id))
        assert subscribed(manager.session, key)
        for job_id, image in ((1, bytes(flipped)), (2, good_crop[:-8]), (3, b"\xff\xd8\xff\xe0 a jpeg")):
            manager.session.put(key, describe_job(job_id, image).SerializeToString(),
                                encoding=codec.encoding_of(codec.PerceptionJob))  # past the publisher's own check
        manager.publish(key, describe_job(4, good_crop))
        assert wait_for(lambda: got == [4] and worker.counts[f"dropped:{key}"] == 3, 10), (got, worker.counts)
    warnings = [r for r in records.items if r.getMessage() == "dropped a malformed message"]
    assert warnings and "fails its checksum" in warnings[0].fields["reason"]  # one line a second per key
