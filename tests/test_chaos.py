"""The fault harness end to end: every shipped profile on a short schedule, its invariants asserted.

Real parts: `dreus chaos` starts `dreus up` (a real router, the database on SQLite, the aggregator,
UAV processes, the env with simulated sightings), injects the faults for real (the bus's link
shaper driven over Zenoh, a TCP proxy cutting the ground station off, SIGKILLs) and checks its
invariants from the files the run left. Marked `chaos`: `make test` runs them after the rest, one at a
time, because restart times are part of what they measure.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import skip_unless_required

from services.chaos.profile import Fault, load_profile
from services.common.config import ConfigError

PY = [sys.executable, "-m", "services.cli"]
# Restart times are a measured figure (the README reports them against the 5 s target from full runs); here
# a restart only has to happen, so the bound is loose enough for a loaded CI machine.
SHORT = ["--scenario", "tiny", "--episodes", "6", "--per-process", "1", "--time-scale", "0.1", "--recovery-s", "30"]


def chaos(tmp_path: Path, profile: str, *extra: str) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path / profile
    result = subprocess.run([*PY, "chaos", "--profile", profile, *SHORT, "--out", str(out), *extra],
                            capture_output=True, text=True, timeout=600)
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else {}
    return result, report


def invariants(run: dict) -> dict[str, dict]:
    return {i["name"]: i for i in run["invariants"]}


def assert_all_hold(result: subprocess.CompletedProcess, run: dict) -> None:
    failed = [f"{i['name']}: {i['detail']}" for i in run["invariants"] if not i["ok"]]
    assert not failed and result.returncode == 0, "\n".join(failed) + result.stdout[-3000:] + result.stderr[-2000:]
    names = set(invariants(run))
    assert {"mission completed", "no cells write lost", "outboxes empty at the end",
            "every UAV back in the swarm at the end"} <= names


@pytest.mark.chaos
def test_lossy_radio_loses_nothing_and_the_swarm_keeps_flying(tmp_path) -> None:
    result, report = chaos(tmp_path, "lossy-radio", "--episodes", "12")
    run, base = report["run"], report["baseline"]
    assert_all_hold(result, run)
    assert any(n.startswith("swarm kept flying") for n in invariants(run))
    assert run["writes"]["cells"]["produced"] > 0 and run["writes"]["cells"]["lost"] == 0
    # the fault-free run of the same seed is beside it, and the report compares them
    assert base["profile"] == "none" and base["faults"] == [] and all(i["ok"] for i in base["invariants"])
    assert report["comparison"]["metrics"]["coverage_pct"]["baseline"] is not None
    assert (tmp_path / "lossy-radio" / "report.png").stat().st_size > 10_000
    assert "lossy-radio" in (tmp_path / "lossy-radio" / "report.md").read_text()


@pytest.mark.chaos
def test_a_ground_station_outage_keeps_every_write_and_rounds_resume(tmp_path) -> None:
    result, report = chaos(tmp_path, "ground-station-outage", "--no-baseline", "--episodes", "14")
    run = report["run"]
    assert_all_hold(result, run)
    assert "federated rounds resume after the ground station is back" in invariants(run)
    assert run["proxy"]["reset"] + run["proxy"]["refused"] > 0  # the proxy really cut the ground station off


@pytest.mark.chaos
@pytest.mark.parametrize("profile, service", [("router-crash", "router"), ("uav-attrition", "uav ")])
def test_killed_services_come_back(tmp_path, profile: str, service: str) -> None:
    # a mission long enough to outlast a restart (a router, or a UAV process started cold, imports again)
    result, report = chaos(tmp_path, profile, "--no-baseline", "--episodes", "16")
    run = report["run"]
    assert_all_hold(result, run)
    restarts = run["restarts"]
    assert restarts and all(r["service"].startswith(service) and r["back_s"] is not None for r in restarts), restarts
    if service == "uav ":  # dreus up waits for its spares before the mission: every UAV restart is warm
        assert all(r["start"] == "warm spare" for r in restarts), restarts
    assert any(i["name"].endswith("back after its SIGKILL") and "figure" in i["detail"] for i in run["invariants"])


@pytest.mark.chaos
def test_collapsed_infrastructure_all_faults_at_once(tmp_path) -> None:
    result, report = chaos(tmp_path, "collapsed", "--no-baseline", "--episodes", "16")
    run = report["run"]
    assert_all_hold(result, run)
    assert {f["kind"] for f in run["faults"]} == {"link", "partition", "router_restart", "kill"}


@pytest.mark.chaos
def test_real_packet_loss_in_a_network_namespace(tmp_path) -> None:
    from services.chaos.netloss import netns_support

    ok, why = netns_support()
    if not ok:
        skip_unless_required("iptables", f"network namespaces + iptables unavailable here: {why}")
    result, report = chaos(tmp_path, "packet-loss", "--no-baseline", "--episodes", "12")
    run = report["run"]
    assert_all_hold(result, run)
    assert run["netns"]["used"] and run["netns"]["packets_dropped"] > 0 and run["skipped"] == []


def test_bad_profiles_are_refused_with_one_line(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nfaults:\n  - kind: link\n    start_s: 1\n")
    result = subprocess.run([*PY, "chaos", "--profile", str(bad)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "duration_s" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    result = subprocess.run([*PY, "chaos", "--profile", "no-such"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "known: collapsed" in result.stderr


def test_every_shipped_profile_loads_and_scales() -> None:
    for name in ("lossy-radio", "ground-station-outage", "router-crash", "uav-attrition", "collapsed", "packet-loss"):
        p = load_profile(name)
        assert p.faults and p.name == name
        q = p.scaled(0.5)
        assert [f.start_s for f in q.faults] == [f.start_s / 2 for f in p.faults]
    with pytest.raises(ConfigError, match="targets"):
        Fault(kind="kill")
    with pytest.raises(ConfigError, match="drop"):
        Fault(kind="link", duration_s=1, drop=1.5)
    with pytest.raises(ConfigError, match="empty chunk"):
        Fault(kind="link", duration_s=1, pattern="a//b")
