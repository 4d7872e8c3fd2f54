"""The database service as a real process on the bus: ingestion, acks, queryables, faults, access control.

Real parts: a `dreus router`, `dreus db serve` (uvicorn + SQLite in WAL), `dreus db feed` (sightings
through a durable outbox), the env and UAV processes, and a real SIGKILL.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
from conftest import subscribed, wait_for

from services.common import codec
from services.common.bus import Bus, BusConfig

PY = [sys.executable, "-m", "services.cli"]
ADMIN, READER = "admin-token-0123456789", "reader-token-0123456789"
TOKENS = {"DREUS_DB_TOKENS": f"ops:admin:{ADMIN},team:reader:{READER}"}


def start_db(router: str, mission: str, db: Path, log: Path, *extra: str, env: dict | None = None
             ) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([*PY, "db", "serve", "--db", f"sqlite:///{db}", "--router", router, "--mission", mission,
                             "--port", "0", "--scenario", "tiny", "--batch-wait-ms", "5", *extra],
                            stdout=subprocess.PIPE, stderr=open(log, "ab"), text=True,  # noqa: SIM115
                            env={**os.environ, **TOKENS, **(env or {})})
    line = proc.stdout.readline()
    assert line, f"db serve did not start: {log.read_text()[-2000:]}"
    return proc, json.loads(line)["http"]


def feed(router: str, mission: str, tmp: Path, count: int, rate: float, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*PY, "db", "feed", "--router", router, "--mission", mission, "--count", str(count),
                             "--rate", str(rate), "--survivors", "40", "--scenario", "tiny", "--outbox",
                             str(tmp / "feed-outbox.sqlite"), "--truth", str(tmp / "truth.csv"), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def committed(db: Path) -> list[str]:
    """Write ids of the sightings committed in the database file (a separate reader, as after a crash)."""
    with sqlite3.connect(db) as conn:
        return [r[0] for r in conn.execute("SELECT write_id FROM sightings")]


def truth_ids(tmp: Path) -> list[str]:
    with open(tmp / "truth.csv") as f:
        return [row[0] for row in csv.reader(f)]


def metrics(url: str) -> dict[str, float]:
    out = {}
    for line in httpx.get(f"{url}/metrics").text.splitlines():
        if line and not line.startswith("#") and "{" not in line:
            name, value = line.rsplit(" ", 1)
            out[name] = float(value)
    return out


@contextmanager
def client(router: str, mission: str, **cfg):
    with Bus(BusConfig(mission=mission, connect=(router,), **cfg), "test", 0) as bus:
        yield bus


def test_sightings_from_an_outbox_land_once_and_are_served_over_rest_and_the_bus(router, tmp_path):
    db, url = start_db(router, "m1", tmp_path / "db.sqlite", tmp_path / "db.log")
    try:
        sender = feed(router, "m1", tmp_path, 3000, 3000)
        out, _ = sender.communicate(timeout=60)
        result = json.loads(out.strip().splitlines()[-1])
        assert sender.returncode == 0 and result["pending"] == 0 and result["acked"] == 3000
        ids = committed(tmp_path / "db.sqlite")
        truth = truth_ids(tmp_path)
        assert sorted(ids) == sorted(truth) and len(truth) == 3000  # each sent sighting committed exactly once
        page = httpx.get(f"{url}/survivors", params={"limit": 500},
                         headers={"Authorization": f"Bearer {READER}"}).json()
        assert 40 <= page.get("total", -1) <= 60, page  # 40 people; faceless first sightings may add a few
        with client(router, "m1") as bus:
            known = bus.query(bus.keys.db_survivors, codec.KnownSurvivors)
            rmap = bus.query(bus.keys.db_map, codec.RewardMap)
        assert len(known) == 1 and len(known[0].survivors) == page["total"]
        priorities = [s.priority for s in known[0].survivors]
        assert priorities == sorted(priorities, reverse=True)
        assert len(rmap) == 1 and (rmap[0].size_x, rmap[0].size_y) == (12, 12)
    finally:
        stop(db)
    assert db.returncode == 0


def test_sigkill_during_ingestion_loses_no_acknowledged_sighting(router, tmp_path):
    path, log = tmp_path / "db.sqlite", tmp_path / "db.log"
    db, _ = start_db(router, "m2", path, log)
    sender = feed(router, "m2", tmp_path, 12_000, 2000, "--retry", "0.5", "--wait-acks", "60")
    try:
        assert wait_for(lambda: path.exists() and len(committed(path)) > 3000, timeout=30)
        db.send_signal(signal.SIGKILL)  # mid-ingestion: batches are being applied
        db.wait()
        put = truth_ids(tmp_path)  # read before the outbox
        with sqlite3.connect(tmp_path / "feed-outbox.sqlite") as conn:
            pending = {r[0] for r in conn.execute("SELECT write_id FROM outbox")}
        acked = set(put) - pending  # acked before the kill: the database is gone
        assert len(acked) > 1000
        at_kill = set(committed(path))
        assert acked <= at_kill, "an acknowledged sighting was lost"
        unacked_but_committed = pending & at_kill  # the sender will resend these: each must be a duplicate
        def outbox_rows() -> int:
            with sqlite3.connect(tmp_path / "feed-outbox.sqlite", timeout=5) as conn:
                return conn.execute("SELECT count(*) FROM outbox").fetchone()[0]

        assert wait_for(lambda: outbox_rows() > len(pending), timeout=60)  # it keeps putting into the void
        db, url = start_db(router, "m2", path, log)
        out, _ = sender.communicate(timeout=120)
        assert sender.returncode == 0, out
        ids = committed(path)
        made = truth_ids(tmp_path)  # every sighting the sender made, the ones after the kill too
        assert sorted(ids) == sorted(made) and len(made) == 12_000  # everything, once
        # what was committed but not acked at the kill came back and was recognised, not applied again
        assert metrics(url)["dreus_db_duplicates"] >= len(unacked_but_committed)
    finally:
        stop(sender)
        stop(db)


def test_malformed_bus_payloads_are_dropped_counted_and_survived(router, tmp_path):
    db, url = start_db(router, "m3", tmp_path / "db.sqlite", tmp_path / "db.log")
    try:
        with client(router, "m3") as bus:
            key = bus.keys.sightings("uav", 1)
            acks = []
            # before the first put: the router then knows this subscriber before the database's ack
            bus.subscribe(bus.keys.acks("uav", 1), codec.Ack, lambda k, m: acks.extend(m.write_ids))
            assert subscribed(bus.session, key) and subscribed(bus.session, bus.keys.cells("env", 0))
            bus.session.put(key, b"\xff\x00 not protobuf", encoding=codec.encoding_of(codec.Sighting))
            bus.publish(key, codec.Sighting(write_id="ok-1", x=1, y=1, confidence=0.5, time_s=1.0))
            bus.session.put(key, codec.encode(codec.Sighting(write_id="", confidence=0.5), check=False),
                            encoding=codec.encoding_of(codec.Sighting))  # parses, but has no write id
            bus.session.put(bus.keys.cells("env", 0), codec.encode(codec.Tick(mission="m3")),
                            encoding=codec.encoding_of(codec.Tick))  # the wrong type on a key
            assert wait_for(lambda: "ok-1" in acks, timeout=10)
        assert wait_for(lambda: metrics(url).get("dreus_db_bus_dropped", 0) >= 3, timeout=5)
        assert httpx.get(f"{url}/healthz").status_code == 200 and db.poll() is None
        assert committed(tmp_path / "db.sqlite") == ["ok-1"]
    finally:
        stop(db)


def test_only_authenticated_swarm_users_write_into_the_database(tmp_path):
    creds = tmp_path / "credentials.txt"
    creds.write_text("swarm:swarm-secret-1\nwatcher:watcher-secret-1\n")
    proc = subprocess.Popen([*PY, "router", "--listen", "tcp/127.0.0.1:0", "--credentials", str(creds),
                             "--swarm-users", "swarm"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        router = json.loads(proc.stdout.readline())["endpoints"][0]
        swarm = {"DREUS_USER": "swarm", "DREUS_PASSWORD": "swarm-secret-1"}
        db, url = start_db(router, "m4", tmp_path / "db.sqlite", tmp_path / "db.log", env=swarm)
        try:
            with client(router, "m4", user="watcher", password="watcher-secret-1") as watcher, \
                    client(router, "m4", user="swarm", password="swarm-secret-1") as uav:
                seen: dict[str, list] = {"sighting": [], "state": []}
                watcher.subscribe(watcher.keys.sightings("*", "*"), codec.Sighting,
                                  lambda k, m: seen["sighting"].append(m))
                watcher.subscribe(watcher.keys.uav("*", "state"), codec.UavState, lambda k, m: seen["state"].append(m))
                assert subscribed(uav.session, uav.keys.sightings("uav", 1))  # the database's subscription
                watcher.publish(watcher.keys.sightings("uav", 1), codec.Sighting(write_id="forged", confidence=1))
                # a round trip through the router after the forged put: the router has handled it (refused
                # it, or sent it on to the database ahead of anything the swarm sends from now on)
                assert watcher.query(watcher.keys.db_map, codec.RewardMap)  # observers may still read
                uav.publish(uav.keys.sightings("uav", 1), codec.Sighting(write_id="real", confidence=1,
                                                                          encoding=[0.1] * 128))
                uav.publish(uav.keys.uav(1, "state"), codec.UavState(uav_id=1, tick=1, status=codec.UavState.FLYING))
                assert wait_for(lambda: "real" in committed(tmp_path / "db.sqlite"), timeout=10)
                assert wait_for(lambda: seen["state"], timeout=10)  # an observer receives the mission's state
                # and never the swarm's sighting, which carries a face encoding (its own forged one it sees locally)
                assert [m.write_id for m in seen["sighting"]] in ([], ["forged"])
                assert committed(tmp_path / "db.sqlite") == ["real"]  # the forged one would have come first
            with pytest.raises(Exception, match="unreachable"):  # noqa: B017
                Bus(BusConfig(mission="m4", connect=(router,), wait_s=0.5, user="swarm", password="wrong-1"),
                    "test", 1).open()
        finally:
            stop(db)
    finally:
        stop(proc)


def test_the_env_reports_cells_and_damage_to_the_real_database(router, tmp_path):
    db, url = start_db(router, "m5", tmp_path / "db.sqlite", tmp_path / "db.log")
    uavs = subprocess.Popen([*PY, "uav", "--ids", "0-2", "--scenario", "tiny", "--router", router, "--mission", "m5",
                             "--buffer-size", "200", "--srmb-size", "100"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        world = subprocess.run([*PY, "env", "--scenario", "tiny", "--episodes", "1", "--router", router, "--mission",
                                "m5", "--outbox", str(tmp_path / "env-outbox.sqlite"), "--sightings",
                                "--deadline-ms", "500"],
                               capture_output=True, text=True, timeout=120)
        assert world.returncode == 0, world.stderr[-2000:]
        with sqlite3.connect(tmp_path / "env-outbox.sqlite") as conn:
            assert conn.execute("SELECT COUNT(*) FROM outbox").fetchone()[0] == 0  # the database acked it all
        auth = {"Authorization": f"Bearer {READER}"}
        cov = httpx.get(f"{url}/coverage", headers=auth).json()
        assert cov["covered"] > 0 and cov["size_x"] == 12
        assert wait_for(lambda: httpx.get(f"{url}/uavs", headers=auth).json()["total"] == 3, timeout=5)
        with sqlite3.connect(tmp_path / "db.sqlite") as conn:
            assessed = conn.execute("SELECT COUNT(*) FROM damage_assessments").fetchone()[0]
            buildings = conn.execute("SELECT COUNT(*) FROM buildings").fetchone()[0]
            sightings = conn.execute("SELECT COUNT(*) FROM sightings").fetchone()[0]
            survivors = conn.execute("SELECT COUNT(*) FROM survivors").fetchone()[0]
        assert assessed == buildings  # each building assessed once (first assessments only)
        assert 0 < survivors <= sightings  # simulated perception's sightings, identified into survivors
        assert survivors <= 10 * 1.5  # tiny: 10 people; faceless first sightings may add a few
    finally:
        stop(uavs)
        stop(db)


@pytest.mark.parametrize("args, needle", [
    (["db", "serve", "--db", "nosuch://x", "--no-bus"], "not supported"),
    (["db", "serve", "--db", "sqlite:///x.sqlite", "--no-bus", "--port", "70000"], "port"),
    (["db", "serve", "--db", "sqlite:///x.sqlite", "--no-bus", "--face-retention-s", "-1"], "face_retention_s"),
    (["router", "--listen", "tcp/127.0.0.1:0", "--swarm-users", "a"], "needs --credentials"),
    (["db", "feed", "--count", "0", "--outbox", "o.sqlite"], "count"),
    (["db", "feed", "--scenario", "tiny", "--size", "13", "--outbox", "o.sqlite"], "size: 13 does not fit"),
    (["db", "feed", "--scenario", "tiny", "--uavs", "4", "--outbox", "o.sqlite"], "uavs: 4 is more than"),
])
def test_bad_database_arguments_exit_2_with_one_line(args, needle, tmp_path):
    out = subprocess.run([*PY, *args], capture_output=True, text=True, timeout=60, cwd=tmp_path,
                         env={**os.environ, **TOKENS})
    assert out.returncode == 2 and needle in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_the_database_refuses_to_start_without_api_tokens(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "DREUS_DB_TOKENS"}
    out = subprocess.run([*PY, "db", "serve", "--db", f"sqlite:///{tmp_path / 'x.sqlite'}", "--no-bus"],
                         capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 2 and "token" in out.stderr


def _closed_by_server(sock: socket.socket) -> bool:
    try:
        return sock.recv(1, socket.MSG_DONTWAIT) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


def test_slow_clients_are_shed_and_healthz_keeps_answering(router, tmp_path):
    """300 connections from one address that never finish their headers: the server keeps only
    --max-per-client of them, closes those at the header deadline, and answers everyone else."""
    db, url = start_db(router, "m5", tmp_path / "db.sqlite", tmp_path / "db.log", "--header-timeout", "3",
                       "--max-per-client", "20")
    port = int(url.rsplit(":", 1)[1])
    slow = []
    try:
        for _ in range(300):
            s = socket.create_connection(("127.0.0.1", port), timeout=5, source_address=("127.0.0.2", 0))
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: db\r\nX-Slow: ")  # never ends its headers
            slow.append(s)
        assert httpx.get(f"{url}/healthz", timeout=5).status_code == 200  # another client is served
        assert wait_for(lambda: sum(not _closed_by_server(s) for s in slow) <= 20, timeout=30)
        assert wait_for(lambda: all(_closed_by_server(s) for s in slow), timeout=30)  # the header deadline
        assert httpx.get(f"{url}/healthz", timeout=5).status_code == 200
        shed = metrics(url)
        assert shed["dreus_db_http_refused_max_per_client"] >= 280 and shed["dreus_db_http_refused_header_timeout"] >= 1
    finally:
        for s in slow:
            s.close()
        stop(db)
    assert db.returncode == 0


def test_the_perception_managers_queue_depths_reach_the_databases_metrics(router, tmp_path):
    """What the console's health shows: the perception queue and drops, as the manager reports them on the bus."""
    db, url = start_db(router, "m7", tmp_path / "db.sqlite", tmp_path / "db.log")
    try:
        assert "dreus_db_perception_queue_depth" not in metrics(url)  # no report yet: nothing made up
        stats = codec.PerceptionStats(schema=1, frames_in=120, sightings=30, bad_frames=2, stages=[
            codec.PerceptionStats.Stage(stage="detect", depth=7, replicas=2, dropped=3),
            codec.PerceptionStats.Stage(stage="face", depth=1, replicas=1, dropped=0)])
        with client(router, "m7") as bus:
            assert subscribed(bus.session, bus.keys.perception_stats)
            bus.publish(bus.keys.perception_stats, stats)
            assert wait_for(lambda: "dreus_db_perception_queue_depth" in metrics(url), 10)
        m = metrics(url)
        assert (m["dreus_db_perception_queue_depth"], m["dreus_db_perception_dropped"]) == (8, 3)
        assert (m["dreus_db_perception_detect_depth"], m["dreus_db_perception_face_replicas"]) == (7, 1)
        assert m["dreus_db_perception_frames_in"] == 120 and m["dreus_db_perception_age_s"] < 10
    finally:
        stop(db)
    assert db.returncode == 0
