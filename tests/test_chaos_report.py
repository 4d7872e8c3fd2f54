"""Tests of services/chaos/report.py on small hand-written run records (no services started)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
from PIL import Image
from rich.console import Console

from services.chaos import report as rp


def record(profile: str = "lossy-radio", faulted: bool = True) -> dict:
    """A three-episode run; the faulted one loses 6 of 120 sightings and one UAV group restarts."""
    cov = [71.2, 80.0, 85.5] if faulted else [75.0, 84.0, 90.0]
    found = [40.0, 60.0, 66.7] if faulted else [40.0, 80.0, 100.0]
    return {
        "profile": profile if faulted else "none", "scenario": "small", "seed": 0, "uavs": 10, "time_scale": 1.0,
        "wall_s": 63.2 if faulted else 60.0, "returncode": 0,
        "faults": [{"kind": "link", "label": "UAV links: 30% loss, 200 +- 100 ms", "start_s": 5.0, "end_s": 35.0},
                   {"kind": "kill", "label": "kill uav 0-4", "start_s": 45.0, "end_s": 46.0}] if faulted else [],
        "samples": [{"t": float(t), "survivors": min(t // 10, 3 if faulted else 4), "sightings": 2 * t,
                     "cells": 5 * t} for t in range(0, 61, 5)],
        "episodes": [{"episode": i, "t": 20.0 * (i + 1), "tick": 100 * (i + 1), "coverage_pct": cov[i],
                      "survivors_found_pct": found[i], "collisions": [3, 1, 0][i] if faulted else 1,
                      "reward": 12.5, "late_actions": [4, 2, 0][i] if faulted else 0, "uavs_alive": 10}
                     for i in range(3)],
        "restarts": [{"service": "uav 0-4", "kind": "kill", "at_s": 45.0, "back_s": 1.2},
                     {"service": "db", "kind": "kill", "at_s": 50.0, "back_s": 2.8}] if faulted else [],
        "writes": {"sightings": {"produced": 120, "committed": 114 if faulted else 120, "lost": 6 if faulted else 0,
                                 "duplicates": 0},
                   "cells": {"produced": 300, "committed": 300, "lost": 0, "duplicates": 2 if faulted else 0}},
        "rounds": {"at_fault_start": 3, "at_fault_end": 3, "at_end": 6} if faulted else {"at_end": 8},
        "invariants": [{"name": "no sighting lost", "ok": True, "value": 0, "detail": "120 produced, 120 committed"},
                       {"name": "every service came back", "ok": True, "value": 2, "detail": "2 of 2 restarts"}],
    }


def test_write_report_files_are_well_formed(tmp_path: Path) -> None:
    run, base = record(), record(faulted=False)
    paths = rp.write_report(tmp_path / "out", run, base)
    assert set(paths) == {"json", "md", "png"} and all(p.is_file() for p in paths.values())
    doc = json.loads(paths["json"].read_text())
    assert doc["run"] == run and doc["baseline"] == base
    assert doc["comparison"] == json.loads(json.dumps(rp.comparison(run, base)))
    md = paths["md"].read_text()
    assert "all invariants hold" in md and "lossy-radio" in md and "![" in md and "(report.png)" in md
    for inv in run["invariants"]:
        assert inv["name"] in md
    for f in run["faults"]:
        assert f["label"] in md
    assert "uav 0-4" in md and "faulted vs fault-free" in md.lower()
    with Image.open(paths["png"]) as im:
        assert im.format == "PNG"
        assert 1000 <= im.width <= 1600 and 600 <= im.height <= 1000


def test_failed_invariant_shows_in_verdict(tmp_path: Path) -> None:
    run = record()
    run["invariants"][0].update(ok=False, value=6, detail="120 produced, 114 committed")
    cmp = rp.comparison(run, record(faulted=False))
    assert cmp["invariants_ok"] is False and cmp["invariants_failed"] == ["no sighting lost"]
    md = rp.write_report(tmp_path, run, None)["md"].read_text()
    verdict = next(line for line in md.splitlines() if line.startswith("**Verdict"))
    assert "1 of 2 invariants failed: no sighting lost" in verdict and "all invariants hold" not in md
    assert "FAIL" in md


def test_failed_mission_shows_in_verdict() -> None:
    run = record()
    run["returncode"] = 3
    assert "did not complete (dreus up exited 3)" in rp.verdict(rp.comparison(run, None), 3)


def test_comparison_numbers_by_hand() -> None:
    cmp = rp.comparison(record(), record(faulted=False))
    m = cmp["metrics"]
    assert m["coverage_pct"] == {"run": 85.5, "baseline": 90.0, "diff": pytest.approx(-4.5)}
    assert m["survivors_found_pct"]["diff"] == pytest.approx(66.7 - 100.0)
    assert (m["collisions"]["run"], m["collisions"]["baseline"], m["collisions"]["diff"]) == (4, 3, 1)
    assert (m["late_actions"]["run"], m["late_actions"]["diff"]) == (6, 6)
    assert (m["survivors_in_db"]["run"], m["survivors_in_db"]["baseline"]) == (3, 4)
    assert m["sightings"] == {"run": 114, "baseline": 120, "diff": -6}  # committed, not the last poll
    assert m["federated_rounds"]["diff"] == -2
    assert m["wall_s"]["diff"] == pytest.approx(3.2)
    assert cmp["loss_pct"] == {"sightings": pytest.approx(5.0), "cells": 0.0}
    assert cmp["baseline_loss_pct"] == {"sightings": 0.0, "cells": 0.0}
    assert cmp["recovery"] == {"restarts": 2, "back": 2, "never_back": [], "max_s": 2.8, "mean_s": pytest.approx(2.0)}
    assert cmp["invariants_ok"] is True and cmp["mission_completed"] is True
    # link 5-35 s overlaps episodes 0 (0-20 s) and 1 (20-40 s); kill 45-46 s only episode 2 (40-60 s)
    link, kill = cmp["by_fault_kind"]["link"], cmp["by_fault_kind"]["kill"]
    assert link["episodes"] == [0, 1] and link["seconds"] == 30.0 and link["windows"] == 1
    assert link["coverage_pct_diff"] == pytest.approx(((71.2 - 75.0) + (80.0 - 84.0)) / 2)
    assert kill["episodes"] == [2] and kill["survivors_found_pct_diff"] == pytest.approx(66.7 - 100.0)


def test_never_back_restart() -> None:
    run = record()
    run["restarts"][1]["back_s"] = None
    rec = rp.comparison(run, None)["recovery"]
    assert rec["never_back"] == ["db"] and rec["back"] == 1 and rec["max_s"] == 1.2 and rec["mean_s"] == 1.2
    assert "never came back: db" in rp.markdown(run, None)


def test_no_baseline(tmp_path: Path) -> None:
    run = record()
    cmp = rp.comparison(run, None)
    assert cmp["metrics"]["coverage_pct"] == {"run": 85.5, "baseline": None, "diff": None}
    assert cmp["baseline_loss_pct"] is None and cmp["by_fault_kind"]["link"]["coverage_pct_diff"] is None
    paths = rp.write_report(tmp_path, run, None)
    md = paths["md"].read_text()
    assert "n/a" in md and "no fault-free baseline" in md
    assert json.loads(paths["json"].read_text())["baseline"] is None
    with Image.open(paths["png"]) as im:
        assert im.format == "PNG"
    console = Console(record=True, width=140)
    console.print(rp.console_table(run, None))
    text = console.export_text()
    assert "n/a" in text and "85.5" in text and "sightings lost %" in text


def test_empty_run_still_reports(tmp_path: Path) -> None:
    run = record()
    for key in ("faults", "samples", "episodes", "restarts", "invariants"):
        run[key] = []
    run.update(writes={}, rounds={}, returncode=1)
    paths = rp.write_report(tmp_path, run, record(faulted=False))
    md = paths["md"].read_text()
    assert "no invariants were checked" in md and "did not complete" in md
    assert rp.comparison(run, None)["metrics"]["coverage_pct"]["run"] is None
    with Image.open(paths["png"]) as im:
        assert im.format == "PNG"


def test_console_table_has_the_figures() -> None:
    console = Console(record=True, width=140)
    console.print(rp.console_table(record(), record(faulted=False)))
    text = console.export_text()
    assert "-4.5" in text and "5.00" in text and "PASS" in text and "all invariants hold" in text


def test_check_record_names_the_key() -> None:
    rp.check_record(record())
    run = record()
    del run["writes"]
    with pytest.raises(ValueError, match="'writes'"):
        rp.check_record(run)
    bad = record()
    bad["episodes"][1]["coverage_pct"] = "71%"
    with pytest.raises(ValueError, match=r"episodes\[1\]\.coverage_pct"):
        rp.check_record(bad)
    bad = record()
    bad["writes"]["cells"].pop("lost")
    with pytest.raises(ValueError, match=r"writes\.cells\.lost"):
        rp.check_record(bad)
    bad = record()
    bad["invariants"][0]["ok"] = 1  # an int is not a verdict
    with pytest.raises(ValueError, match=r"invariants\[0\]\.ok"):
        rp.check_record(bad)
    bad = copy.deepcopy(record())
    bad["seed"] = True
    with pytest.raises(ValueError, match="'seed'"):
        rp.check_record(bad)
    with pytest.raises(ValueError, match="'writes'"):
        rp.write_report(Path("/nonexistent-never-written"), run, None)


def test_a_slow_restart_is_a_figure_unless_strict():
    """The README's collapsed-infrastructure run exited 1 for a restart of 5.22 s against a 5 s
    bound: on 2 busy cores that is a figure, not a broken invariant; coming back at all is one."""
    from services.chaos.run import ChaosConfig, invariants

    class Hook:
        def ticks_in(self, start: float, end: float) -> int:
            return 1

    rec = {"episodes": [{"t": 10.0, "uavs_alive": 3}], "writes": {w: {"produced": 0} for w in ("sightings", "cells",
                                                                                                 "damage")},
           "faults": [], "uavs": 3, "outbox_pending": 0, "rounds": {}, "returncode": 0,
           "restarts": [{"service": "uav 2-2", "at_s": 1.0, "back_s": 5.22},
                        {"service": "router", "at_s": 2.0, "back_s": None}]}
    loose = {i["name"]: i for i in invariants(ChaosConfig(episodes=1), rec, Hook())}
    assert loose["uav 2-2 back after its SIGKILL"]["ok"] and "over the 5 s figure" in loose[
        "uav 2-2 back after its SIGKILL"]["detail"]
    assert not loose["router back after its SIGKILL"]["ok"]  # never back: the invariant fails
    strict = {i["name"]: i for i in invariants(ChaosConfig(episodes=1, strict_recovery=True), rec, Hook())}
    assert not strict["uav 2-2 back within 5 s"]["ok"]


def _db(path: Path, tables: dict[str, tuple[str, list[tuple]]]) -> None:
    import sqlite3

    with sqlite3.connect(path) as conn:
        for name, (cols, rows) in tables.items():
            conn.execute(f"CREATE TABLE {name} ({cols})")
            if rows:
                conn.executemany(f"INSERT INTO {name} VALUES ({','.join('?' * len(rows[0]))})", rows)


def test_the_write_invariants_catch_a_lost_a_foreign_a_doubled_and_a_refused_write(tmp_path):
    """The harness must not grade itself: hand-made outbox and database files with one write lost,
    one applied that no producer made, one sighting stored twice and one dead-lettered."""
    from services.chaos.invariants import writes

    key = "dreus/m1/sightings/env/0"
    _db(tmp_path / "env-outbox.sqlite", {"ledger": ("write_id TEXT, key TEXT", [(w, key) for w in "abcd"]),
                                         "outbox": ("write_id TEXT", [("d",)])})
    _db(tmp_path / "dreus.sqlite", {
        "applied_writes": ("write_id TEXT, kind TEXT", [("a", "sighting"), ("b", "sighting"), ("x", "sighting"),
                                                         ("c", "dead")]),
        "dead_letters": ("write_id TEXT", [("c",)]),
        "sightings": ("write_id TEXT", [("a",), ("b",), ("b",), ("x",)])})
    result, pending = writes(tmp_path)
    s = result["sightings"]
    assert (s["produced"], s["committed"], s["dead_letters"], s["lost"]) == (4, 2, 1, 1)  # d lost, c refused
    assert s["duplicates"] == 2 and pending == 1  # x from nowhere, b stored twice; d still in the outbox


def test_each_kind_of_write_is_counted_apart_and_odd_keys_are_ignored(tmp_path):
    """Cells and damage next to sightings: a sighting stored twice is a sighting duplicate only, a
    clean kind has no duplicates, a key with exactly two slashes names its kind, and a key too short
    to name one (in a ledger written by hand or by an older version) is skipped, not a crash."""
    from services.chaos.invariants import writes

    _db(tmp_path / "env-outbox.sqlite", {"ledger": ("write_id TEXT, key TEXT", [
        ("s1", "dreus/m1/sightings/env/0"), ("c1", "dreus/m1/cells"), ("d1", "dreus/m1/damage/env/0"),
        ("odd", "nokind")])})
    _db(tmp_path / "dreus.sqlite", {
        "applied_writes": ("write_id TEXT, kind TEXT", [("s1", "sighting"), ("c1", "cells"), ("d1", "damage")]),
        "sightings": ("write_id TEXT", [("s1",), ("s1",)])})
    result, pending = writes(tmp_path)
    assert result["sightings"] == {"produced": 1, "committed": 1, "dead_letters": 0, "lost": 0, "duplicates": 1}
    assert result["cells"] == {"produced": 1, "committed": 1, "dead_letters": 0, "lost": 0, "duplicates": 0}
    assert result["damage"] == {"produced": 1, "committed": 1, "dead_letters": 0, "lost": 0, "duplicates": 0}
    assert pending == 0  # this outbox file has no queue table: nothing pending


def test_rounds_reads_every_aggregated_round_from_the_aggregators_log(tmp_path):
    from services.chaos.invariants import rounds

    assert rounds(tmp_path / "absent.log") == []
    log = tmp_path / "aggregator.log"
    log.write_text("\n".join([
        json.dumps({"t": 10.5, "msg": "round aggregated", "round": 1}),
        json.dumps({"t": 11.0, "msg": "round opened", "round": 2}),  # not an aggregated round
        "plain text from a library",
        json.dumps({"t": 12.25, "msg": "round aggregated", "round": 2, "inputs": 3}),
        json.dumps({"msg": "round aggregated"}),  # no time or round: counted at 0
    ]) + "\n")
    assert rounds(log) == [(10.5, 1), (12.25, 2), (0.0, 0)]
