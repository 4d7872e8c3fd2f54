"""Smoke test of the environment benchmark: a quick run without the peer writes a complete JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_env_bench_quick(tmp_path: Path) -> None:
    out = tmp_path / "env.json"
    run = subprocess.run([sys.executable, "-m", "bench.env_bench", "--quick", "--no-peer", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report["headline"]["agent_steps_per_s"] > 0
    assert [r["uavs"] for r in report["scaling"]["uavs"]["runs"]] == [50, 100, 150, 500]
    assert [r["grid"][0] for r in report["scaling"]["grid"]["runs"]] == [64, 128, 256]
    assert all(r["agent_steps_per_s"] > 0 for r in report["scaling"]["grid"]["runs"])
    assert report["memory"]["tracemalloc_current_mb"] > 0
    assert report["memory"]["rss_delta_mb"] >= 0
    assert report["peer"] == {"skipped": "--no-peer"}
    assert "memory_mb < 200" in report["targets"]
    assert (tmp_path / "env_scaling.png").stat().st_size > 0
