"""Smoke test of the training benchmark: a quick run without the peer writes a complete JSON and PNG."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_train_bench_quick(tmp_path: Path) -> None:
    out = tmp_path / "train.json"
    cmd = [sys.executable, "-m", "bench.train_bench", "--quick", "--no-peer", "--out", str(out)]
    # a generous timeout: the cores are often shared
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads(out.read_text())
    h = report["headline"]
    assert h["agent_steps_per_s"] > 0
    assert h["train_gflops"] > 0 and h["overall_gflops"] > 0
    assert sum(r["updates"] for r in h["episodes"] if not r["warmup"]) > 0
    assert h["replay"]["bytes"] > 0
    assert report["peak"]["baddbmm_gflops"] > 0 and report["peak"]["square_gflops"] > 0
    assert report["projection"]["seconds"] > 0
    assert report["peer"] == {"skipped": "--quick"}
    assert "replay < 4 GB" in report["targets"]
    r = report["recipe"]  # the shipped recipe measured beside the paper's method: the look map's inputs too
    assert r["config"]["world"] == {"look_window": 3} and r["config"]["learner"]["traffic"] is True
    assert r["config"]["layer_sizes"][0] == h["config"]["layer_sizes"][0] + 49 and r["agent_steps_per_s"] > 0
    assert sum(e["updates"] for e in r["episodes"] if not e["warmup"]) > 0
    assert (tmp_path / "train.png").stat().st_size > 0
