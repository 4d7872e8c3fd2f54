"""Smoke test of the database benchmark: a quick run (real router, db and feed processes) writes a complete JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_db_bench_quick(tmp_path: Path) -> None:
    out = tmp_path / "db.json"
    run = subprocess.run([sys.executable, "-m", "bench.db_bench", "--quick", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads(out.read_text())
    assert {"date", "machine", "config", "ingest", "identification", "rest", "targets", "series"} <= report.keys()
    sus, peak = report["ingest"]["sustained"], report["ingest"]["peak"]
    assert sus["sent"] == sus["acked"] == sus["applied"] == 3000 and sus["pending"] == 0
    assert peak["applied"] == 1000 and (peak["applied_per_s"] is None or peak["applied_per_s"] > 0)  # None: 1 commit
    ident = report["identification"]
    assert ident["sightings"] == 4000 and ident["people_seen"] == 200 and ident["purity"] > 0.9
    for run_ in report["rest"].values():
        assert "skipped" in run_ or (run_["requests"] > 0 and run_["p99_ms"] >= run_["p50_ms"] > 0
                                     and run_["non2xx"] == 0)
    assert all(ok is None for ok in report["targets"].values())  # --quick: not judged
    assert (tmp_path / "db.png").stat().st_size > 10_000
