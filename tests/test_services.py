"""The swarm as separate processes: real router, env and UAV processes, random loopback ports."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import wait_for

PY = [sys.executable, "-m", "services.cli"]
SMALL_REPLAY = ["--buffer-size", "200", "--srmb-size", "100"]


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, wait_s: float = 60.0) -> bool:
    """Signal a process we started; whether it exited by itself (else it is killed after ``wait_s``)."""
    if proc.poll() is not None:
        return True
    proc.send_signal(sig)
    try:
        proc.wait(timeout=wait_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return False
    return True


def uav(router: str, ids: str, mission: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*PY, "uav", "--ids", ids, "--scenario", "tiny", "--router", router, "--mission", mission,
                             *SMALL_REPLAY, *extra], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def env(router: str, mission: str, episodes: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*PY, "env", "--scenario", "tiny", "--episodes", str(episodes), "--router", router,
                             "--mission", mission, "--wait-uavs", "30", *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_a_tiny_mission_runs_across_processes(router):
    uavs = [uav(router, "0-1", "m1", "--k", "1"), uav(router, "2", "m1", "--k", "1")]
    world = env(router, "m1", 2, "--deadline-ms", "1000")
    try:
        out, err = world.communicate(timeout=120)
        assert world.returncode == 0, err
        rows = [json.loads(line) for line in out.splitlines()]
        assert [r["episode"] for r in rows] == [0, 1]
        assert all(r["uavs_alive"] == 3 for r in rows)
        assert sum(r["late_actions"] for r in rows) <= 4  # every UAV acted on (nearly) every tick
        for p in uavs:  # the mission's end lets the UAV processes exit by themselves
            p.wait(timeout=15)
            assert p.returncode == 0
            assert "local models submitted" in p.stderr.read()
    finally:
        for p in [*uavs, world]:
            stop(p)


def test_a_killed_uav_process_hovers_then_rejoins(router):
    first, second = uav(router, "0-1", "m2", "--k", "0"), uav(router, "2", "m2", "--k", "0")
    world = env(router, "m2", 500, "--deadline-ms", "300")
    procs = [first, second, world]
    try:
        rows = [json.loads(world.stdout.readline())]
        os.kill(second.pid, signal.SIGKILL)  # mid-mission
        second.wait(5)
        rows.append(json.loads(world.stdout.readline()))
        rows.append(json.loads(world.stdout.readline()))
        # UAV 2 hovers and the env stops waiting for it: (nearly) no late actions from the others
        assert rows[-1]["uavs_alive"] == 2 and rows[-1]["late_actions"] <= 8
        second = uav(router, "2", "m2", "--k", "0")
        procs.append(second)
        deadline = time.monotonic() + 90
        while rows[-1]["uavs_alive"] < 3 and time.monotonic() < deadline:  # the env kept ticking all along
            rows.append(json.loads(world.stdout.readline()))
        assert rows[-1]["uavs_alive"] == 3  # and UAV 2 is back
        assert [r["episode"] for r in rows] == list(range(len(rows)))
    finally:
        for p in procs:
            stop(p)


def test_sigterm_stops_every_service_cleanly(router):
    from services.common.bus import Bus, BusConfig

    procs = [uav(router, "0-2", "m3"), env(router, "m3", 1000, "--deadline-ms", "100")]
    with Bus(BusConfig(mission="m3", connect=(router,)), "test", 0) as bus:  # ready: both announced themselves
        assert wait_for(lambda: len(bus.alive("uav")) == 3 and len(bus.alive("env")) == 1, 120)
    for p in procs:
        assert p.poll() is None
        assert stop(p), "did not exit on SIGTERM"
        assert p.returncode == 0


def _catches_sigterm(pid: int) -> bool:
    status = Path(f"/proc/{pid}/status").read_text()
    caught = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:")), 16)
    return bool(caught & (1 << (signal.SIGTERM - 1)))


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads signal masks from Linux's /proc")
@pytest.mark.parametrize("service", ["uav", "env"])
def test_sigterm_while_a_service_is_still_importing_exits_0(router, service):
    proc = uav(router, "0", "m4") if service == "uav" else env(router, "m4", 1)
    try:
        assert wait_for(lambda: proc.poll() is not None or _catches_sigterm(proc.pid), 60)
        maps = Path(f"/proc/{proc.pid}/maps").read_text()
        assert "libtorch" not in maps  # the handler came before the heavy imports
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 0, proc.stderr.read()
    finally:
        stop(proc)


@pytest.mark.parametrize("args, needle", [
    (["uav", "--ids", "0-x"], "ids: '0-x' is not an id"),
    (["uav", "--ids", "7", "--scenario", "tiny"], "ids: 7 is not a UAV of scenario tiny"),
    (["env", "--mission", "a/b"], "mission: 'a/b' must be"),
    (["env", "--router", "nowhere"], "endpoint: 'nowhere'"),
    (["router", "--listen", "tcp/127.0.0.1:99999"], "endpoint: 'tcp/127.0.0.1:99999'"),
])
def test_bad_service_arguments_exit_2_with_one_line(args, needle):
    result = subprocess.run([*PY, *args], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], result.stderr


def test_dreus_up_runs_the_whole_swarm_with_a_federated_round(tmp_path):
    out = tmp_path / "up"
    result = subprocess.run([*PY, "up", "--scenario", "tiny", "--episodes", "2", "--per-process", "2", "--k", "1",
                             "--deadline-ms", "1000", "--perception", "sim", "--out", str(out)], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "mission m1 complete: 2 episodes" in result.stdout
    lines = result.stdout.splitlines()  # no tty: one plain line per episode, never cut, then the summary
    assert any(line.startswith("mission m1: 3 UAVs on tiny: episode 1/2  tick ") for line in lines), result.stdout
    assert "survivors " in next(line for line in lines if "complete" in line)
    # the rounds come from the global models on the bus: with K 1, round 1 closes after episode 1
    shown = [int(re.search(r"  round (\d+)", line)[1]) for line in lines if "episode 2/2" in line]
    assert shown and shown[-1] >= 1, result.stdout
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows] == [0, 1] and rows[-1]["uavs_alive"] == 3
    assert '"round aggregated"' in (out / "aggregator.log").read_text()
    assert "global model adopted" in (out / "uav-0-1.log").read_text()
    import sqlite3

    with sqlite3.connect(out / "dreus.sqlite") as conn:  # the env reported its cells to the swarm database
        assert conn.execute("SELECT COUNT(*) FROM cells").fetchone()[0] > 0
        assert conn.execute("SELECT COUNT(*) FROM survivors").fetchone()[0] > 0  # from simulated sightings
    with sqlite3.connect(out / "env-outbox.sqlite") as conn:
        assert conn.execute("SELECT COUNT(*) FROM outbox").fetchone()[0] == 0  # and the database acked them
    assert (out / "tokens.yaml").stat().st_mode & 0o077 == 0
    from services.db.auth import AuthConfig

    auth = AuthConfig.from_file(out / "tokens.yaml")  # the format db serve --tokens reads
    import yaml

    entries = yaml.safe_load((out / "tokens.yaml").read_text())["tokens"]
    reader = next(t["token"] for t in entries if t["role"] == "reader")
    assert auth.authenticate(reader).role == "reader"


def test_dreus_up_with_real_perception_fills_the_database_from_camera_frames(tmp_path):
    """The whole chain in `dreus up`: rendered cameras -> manager -> stage workers -> sightings in the database."""
    out = tmp_path / "up"
    # 6 short episodes: on 2 busy cores the detector keeps up with a few per cent of the frames, and 2 episodes
    # left it none at all (also at the session's starting commit)
    result = subprocess.run([*PY, "up", "--scenario", "tiny", "--episodes", "6", "--per-process", "3", "--k", "0",
                             "--aggregator", "none", "--deadline-ms", "300", "--perception", "real", "--out", str(out)],
                            capture_output=True, text=True, timeout=400)
    assert result.returncode == 0, result.stdout + result.stderr
    import sqlite3

    with sqlite3.connect(out / "dreus.sqlite") as conn:
        found = conn.execute("SELECT COUNT(*), COUNT(DISTINCT survivor_id) FROM sightings").fetchone()
    assert found[0] > 0 and found[1] > 0, found  # survivors seen through the real models
    with sqlite3.connect(out / "perception-outbox.sqlite") as conn:
        assert conn.execute("SELECT COUNT(*) FROM outbox").fetchone()[0] == 0  # every sighting acked
    assert '"worker done"' in (out / "perception-detect-0.log").read_text()  # stopped cleanly by SIGTERM


def test_dreus_up_refuses_bad_arguments():
    result = subprocess.run([*PY, "up", "--episodes", "0"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "episodes: 0 is out of range [1, " in result.stderr


def test_malformed_payloads_on_every_subscribed_key_are_survived(router):
    """Garbage on every key the env, UAV and aggregator processes subscribe to: the mission still completes."""
    import zenoh

    from services.common.bus import BusConfig, zenoh_config

    mission = "m5"
    agg = subprocess.Popen([*PY, "aggregator", "--router", router, "--mission", mission, "--deadline", "2"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    uavs = [uav(router, "0-2", mission, "--k", "1")]
    world = env(router, mission, 3, "--deadline-ms", "1000")
    keys = [f"dreus/{mission}/uav/{i}/{ch}" for i in range(3) for ch in ("obs", "action", "state")]
    keys += [f"dreus/{mission}/world/tick", f"dreus/{mission}/fl/global", f"dreus/{mission}/fl/local/0"]
    try:
        with zenoh.open(zenoh_config(BusConfig(mission=mission, connect=(router,)))) as raw:
            end = time.monotonic() + 60
            while world.poll() is None and time.monotonic() < end:
                for k in keys:
                    raw.put(k, b"\x08\x01garbage\xff", encoding="application/protobuf;dreus.v1.Action")
                    raw.put(k, b"not protobuf at all")
                time.sleep(0.05)
        out, err = world.communicate(timeout=60)
        assert world.returncode == 0, err
        assert [json.loads(line)["episode"] for line in out.splitlines()] == [0, 1, 2]
        assert "dropped a malformed message" in err
        uavs[0].wait(timeout=15)
        assert uavs[0].returncode == 0 and "dropped a malformed message" in uavs[0].stderr.read()
        assert agg.poll() is None  # still serving
    finally:
        for p in [*uavs, world, agg]:
            stop(p)
    assert "dropped a malformed message" in agg.stderr.read()


def test_a_global_model_that_does_not_fit_the_swarm_is_dropped_and_the_real_rounds_adopted(router):
    """A well-formed GlobalModel of another scenario's networks (an aggregator state left from another
    mission once sent one) with a far-ahead round: the UAV process drops and counts it, flies on, and
    adopts the aggregator's real rounds (before, it died in ``load_params``)."""
    import torch

    from services.common import codec
    from services.common.bus import Bus, BusConfig

    mission = "m7"
    agg = subprocess.Popen([*PY, "aggregator", "--router", router, "--mission", mission, "--deadline", "2"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True)
    uavs = [uav(router, "0-2", mission, "--k", "1")]
    world = env(router, mission, 3, "--deadline-ms", "1000")
    alien = {"w0": torch.zeros(221, 64), "b0": torch.zeros(64), "w1": torch.zeros(64, 11), "b1": torch.zeros(11)}
    try:
        with Bus(BusConfig(mission=mission, connect=(router,)), "test", 0) as bus:
            end = time.monotonic() + 60
            while world.poll() is None and time.monotonic() < end:
                bus.publish(bus.keys.fl_global, codec.GlobalModel(round=1000, aggregator="fedavg",
                                                                  tensors=codec.tensors_to_msgs(alien)))
                time.sleep(0.2)
        out, err = world.communicate(timeout=60)
        assert world.returncode == 0, err
        uavs[0].wait(timeout=30)
        log = uavs[0].stderr.read()
        assert uavs[0].returncode == 0, log[-2000:]
        assert "dropped a malformed message" in log and "do not fit" in log
        adopted = [json.loads(line)["round"] for line in log.splitlines() if '"global model adopted"' in line]
        assert adopted and max(adopted) < 1000, adopted
    finally:
        for p in [*uavs, world, agg]:
            stop(p)


def test_covered_cells_reach_an_idempotent_receiver_exactly_once_through_the_outbox(router, tmp_path):
    """The env's outbox resends what a (fake) database did not ack; each write is applied once."""
    from services.common import codec
    from services.common.bus import Bus, BusConfig
    from services.common.outbox import IdempotentReceiver, Outbox

    mission, applied, seen, damage = "m6", [], [], []
    receiver = IdempotentReceiver(tmp_path / "db.sqlite")
    with Bus(BusConfig(mission=mission, connect=(router,)), "db", 0) as db:
        def on_cells(key, msg):
            seen.append(msg.write_id)
            if seen.count(msg.write_id) == 1 and len(set(seen)) <= 10:
                return  # the first ten writes are "lost": neither applied nor acked
            receiver.apply(msg.write_id, lambda: applied.append(msg.write_id))
            db.publish(db.keys.acks("env", 0), codec.Ack(write_ids=[msg.write_id]))

        def on_damage(key, msg):
            damage.append(msg.write_id)
            db.publish(db.keys.acks("env", 0), codec.Ack(write_ids=[msg.write_id]))

        db.subscribe(db.keys.cells(), codec.CoveredCells, on_cells)
        db.subscribe(db.keys.damage(), codec.DamageAssessment, on_damage)
        uavs = [uav(router, "0-2", mission, "--k", "0")]
        world = env(router, mission, 3, "--deadline-ms", "500", "--outbox", str(tmp_path / "env-outbox.sqlite"))
        try:
            out, err = world.communicate(timeout=120)
            assert world.returncode == 0, err
        finally:
            for p in [*uavs, world]:
                stop(p)
    ticks = sum(1 for _ in out.splitlines()) * 40  # 40 steps per tiny episode, one CoveredCells each
    assert len(applied) == len(set(applied)) == ticks == receiver.count()
    assert len(seen) > ticks  # the lost ones came again
    assert damage  # first assessments of buildings went through the same outbox
    with Outbox(tmp_path / "env-outbox.sqlite", lambda *a: None) as left:
        assert left.pending() == 0


def test_dreus_up_restarts_a_killed_database_on_its_port_and_loses_nothing(tmp_path):
    out = tmp_path / "up"
    up = subprocess.Popen([*PY, "up", "--scenario", "tiny", "--episodes", "4", "--per-process", "3", "--k", "0",
                           "--aggregator", "none", "--deadline-ms", "1000", "--perception", "sim", "--out", str(out)],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        db_file = out / "dreus.sqlite"

        def db_pid() -> int | None:
            found = subprocess.run(["pgrep", "-f", f"db serve .*{db_file}"], capture_output=True, text=True)
            return int(found.stdout.split()[0]) if found.stdout.strip() else None

        assert wait_for(lambda: (out / "env.log").exists() and db_pid() is not None, timeout=60)
        def applied() -> int:  # the mission is under way once the database holds some of its writes
            import sqlite3

            try:
                with sqlite3.connect(db_file, timeout=1) as conn:
                    return conn.execute("SELECT count(*) FROM applied_writes").fetchone()[0]
            except sqlite3.Error:
                return 0

        assert wait_for(lambda: applied() > 0, timeout=120)
        first = db_pid()
        os.kill(first, signal.SIGKILL)
        output, _ = up.communicate(timeout=240)
        assert up.returncode == 0, output
    finally:
        stop(up)
    log = (out / "db.log").read_text()
    assert log.count('"on the bus"') == 2  # started, killed, started again
    import sqlite3

    with sqlite3.connect(out / "env-outbox.sqlite") as conn:
        assert conn.execute("SELECT COUNT(*) FROM outbox").fetchone()[0] == 0  # the new process acked the rest
