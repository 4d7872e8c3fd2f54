"""Smoke test of the database benchmark: a quick run (real router, db and feed processes) writes a complete JSON."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import skip_unless_required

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
    alone, crowded, after = (report["ingest"][k] for k in ("peak_0_consoles", "peak_50_consoles",
                                                           "peak_0_consoles_after"))
    assert alone["applied"] == crowded["applied"] == after["applied"] == 1000 and alone["console_events"] == {}
    seen = crowded["console_events"]  # 50 consoles were connected, were told, and read without an error
    assert seen["hello"] == 50 and seen["survivors"] >= 50 and seen["full_reads"] >= 50
    assert seen["refetch_ok"] >= 100 and "refetch_bad" not in seen and "stream_lost" not in seen
    assert seen["pushed_bytes"] > 0
    ident = report["identification"]
    assert ident["sightings"] == 4000 and ident["people_seen"] == 200 and ident["purity"] > 0.9
    assert all(ok is None for ok in report["targets"].values())  # --quick: not judged
    assert (tmp_path / "db.png").stat().st_size > 10_000
    if shutil.which("wrk") is None:  # .ci/run installs it; by hand: apt-get install wrk
        assert all("skipped" in run_ for run_ in report["rest"].values())
        skip_unless_required("wrk", "the REST half needs wrk (apt-get install wrk); the ingest half was checked")
    assert report["rest"]
    for run_ in report["rest"].values():
        assert run_["requests"] > 0 and run_["p99_ms"] >= run_["p50_ms"] > 0 and run_["non2xx"] == 0, run_
