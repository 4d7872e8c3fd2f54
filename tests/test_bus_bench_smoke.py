"""Smoke test of the bus benchmark: a quick run (small preset, real router and processes) writes a complete JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bus_bench_quick(tmp_path: Path) -> None:
    out = tmp_path / "bus.json"
    run = subprocess.run([sys.executable, "-m", "bench.bus_bench", "--quick", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads(out.read_text())
    assert {"date", "machine", "config", "message_bytes", "variants", "targets", "bench_seconds"} <= report.keys()
    assert report["machine"]["loadavg_1m"] >= 0
    assert report["config"]["uavs"] == 10 and report["config"]["processes"] == 2
    assert report["message_bytes"]["obs"] > 4 * report["message_bytes"]["obs_dim"]
    assert set(report["variants"]) == {"no_learn", "learn"}
    for v in report["variants"].values():
        s = v["service"]
        assert s["ticks_per_s"] > 0 and s["interval_ms"]["p99"] >= s["interval_ms"]["p50"] > 0
        assert s["obs_received"]["bytes"] > 0 and s["episodes"][0]["uavs_alive"] == 10
        assert v["in_process"]["ticks_per_s"] > 0 and v["slowdown"] > 0
        assert v["bytes"]["bytes_per_uav_per_s"] > 0
    assert all(ok is None for ok in report["targets"].values())  # --quick: the target is for 150 UAVs
