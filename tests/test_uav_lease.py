"""`dreus uav --ids auto`: replicas of one command lease disjoint blocks of UAV ids over the bus.

Real router, real UAV and env processes on loopback: every UAV is flown once, a process that finds no
free block stands by as a spare, a killed holder's block is taken by the spare, and a mission flown by
auto-leasing processes completes.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import wait_for

from services.common.bus import Bus, BusConfig
from services.common.config import ConfigError
from services.uav.lease import ROLE, blocks_of, parse_claim
from services.uav.service import parse_ids

PY = [sys.executable, "-m", "services.cli"]


def test_blocks_cut_the_swarm_once():
    assert blocks_of(10, 5) == [(0, 1, 2, 3, 4), (5, 6, 7, 8, 9)]
    assert blocks_of(10, 3) == [(0, 1, 2), (3, 4, 5), (6, 7, 8), (9,)]
    assert blocks_of(3, 8) == [(0, 1, 2)]
    for uavs, block in ((0, 1), (3, 0)):
        with pytest.raises(ConfigError):
            blocks_of(uavs, block)


def test_claims_parse():
    assert parse_claim("b5-1700000000000000000-ab12") == (5, 1700000000000000000, "ab12")
    for bad in ("5-1-ab", "b5-x-ab", "b5-1", "bx-1-ab", "spare"):
        assert parse_claim(bad) is None


def test_bad_lease_arguments_exit_2():
    for argv, message in ((["--ids", "auto", "--block", "-1"], "block"),
                          (["--ids", "0-2", "--block", "2"], "only with --ids auto")):
        result = subprocess.run([*PY, "uav", *argv, "--scenario", "tiny"], capture_output=True, text=True,
                                timeout=120)
        assert result.returncode == 2 and message in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr


def auto_uav(router: str, mission: str, ready: Path, block: int = 1) -> subprocess.Popen:
    return subprocess.Popen([*PY, "uav", "--ids", "auto", "--block", str(block), "--scenario", "tiny",
                             "--router", router, "--mission", mission, "--ready-file", str(ready), "--k", "0",
                             "--buffer-size", "200", "--srmb-size", "100"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def read_ready(files: list[Path]) -> list[str]:
    return [f.read_text().strip() if f.exists() else "" for f in files]


def stop_all(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def test_replicas_lease_disjoint_blocks_a_spare_takes_over_and_the_mission_completes(router, tmp_path):
    """Four replicas of one command on `tiny` (3 UAVs, blocks of 1): three fly UAVs 0, 1 and 2, one stands
    by; the holder of a block is killed (SIGKILL: no clean goodbye) and the spare takes its block; then an
    env flies one episode with every UAV acting."""
    mission = "lease1"
    ready = [tmp_path / f"uav{i}.ready" for i in range(4)]
    procs = [auto_uav(router, mission, f) for f in ready]
    try:
        assert wait_for(lambda: all(read_ready(ready)), timeout=120), read_ready(ready)
        states = read_ready(ready)
        flown = sorted(i for s in states if s != "spare" for i in parse_ids(s))
        assert flown == [0, 1, 2] and states.count("spare") == 1, states  # every UAV once, one spare
        with Bus(BusConfig(connect=(router,), mission=mission), "probe", "lease") as bus:
            assert wait_for(lambda: bus.alive("uav") == {"0", "1", "2"}, timeout=10)
            assert len(bus.alive(ROLE)) == 3  # one live claim a block: the losers withdrew theirs
            victim = next(i for i, s in enumerate(states) if s != "spare")
            spare = states.index("spare")
            procs[victim].send_signal(signal.SIGKILL)
            procs[victim].wait(timeout=30)
            # the spare takes the freed block once the router has dropped the dead session's tokens
            assert wait_for(lambda: read_ready([ready[spare]]) == [states[victim]], timeout=60), read_ready(ready)
            assert wait_for(lambda: bus.alive("uav") == {"0", "1", "2"}, timeout=10)
            assert len(bus.alive(ROLE)) == 3
        world = subprocess.run([*PY, "env", "--scenario", "tiny", "--episodes", "1", "--router", router,
                                "--mission", mission, "--wait-uavs", "30", "--deadline-ms", "1000"],
                               capture_output=True, text=True, timeout=180)
        assert world.returncode == 0, world.stderr[-2000:]
        (row,) = [json.loads(line) for line in world.stdout.splitlines()]
        assert row["uavs_alive"] == 3
        for i, p in enumerate(procs):  # the mission's end lets the flying processes exit by themselves
            if i != victim and i != spare:
                p.wait(timeout=30)
                assert p.returncode == 0, p.stderr.read()[-2000:]
    finally:
        stop_all(procs)


def test_a_holder_that_sees_an_older_claim_gives_its_block_up_and_exits_1(router, tmp_path):
    """After a partition heals two holders can see each other: the younger one gives the block up and exits 1
    (its restart policy, or supervisor, restarts it to claim afresh). The older claim is made by hand here."""
    mission = "lease2"
    ready = tmp_path / "uav.ready"
    proc = auto_uav(router, mission, ready, block=3)  # tiny: one block, 0-2
    try:
        assert wait_for(lambda: read_ready([ready]) == ["0-2"], timeout=120), read_ready([ready])
        with Bus(BusConfig(connect=(router,), mission=mission), "probe", "heal") as bus:
            token = bus.session.liveliness().declare_token(bus.keys.alive(ROLE, "b0-1-0ld"))  # stamp 1 ns: older
            try:
                assert proc.wait(timeout=60) == 1
            finally:
                token.undeclare()
        assert "UAV ids lost to an older claim" in proc.stderr.read()
    finally:
        stop_all([proc])
