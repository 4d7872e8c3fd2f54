"""Smoke test of the perception benchmark: a quick run (real camera frames, both backends) writes a complete JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `python -m pytest` puts the checkout on sys.path, the `pytest` script does not
    sys.path.insert(0, str(ROOT))

from bench.perception_bench import match  # noqa: E402

STAGES = {"detect", "faces", "emotion", "encoding"}


def test_match_is_greedy_one_to_one() -> None:
    truth = np.array([[0, 0, 10, 10], [20, 0, 30, 10]], float)
    det = np.array([[1, 0, 11, 10], [0, 0, 10, 10], [100, 100, 110, 110], [21, 0, 31, 10]], float)
    assert sorted(match(det, truth)) == [(1, 0), (3, 1)]  # the exact box wins truth 0; det 0 is left unmatched
    assert match(np.zeros((0, 4)), truth) == [] and match(det, np.zeros((0, 4))) == []
    assert match(np.array([[0, 0, 10, 10]], float), np.array([[5, 0, 15, 10]], float)) == [(0, 0)]  # IoU 1/3
    assert match(np.array([[0, 0, 10, 10]], float), np.array([[6, 0, 16, 10]], float)) == []  # IoU 0.25


def _share(v: object) -> bool:
    return v is None or (isinstance(v, float | int) and 0.0 <= v <= 1.0)


def test_perception_bench_quick(tmp_path: Path) -> None:
    out = tmp_path / "perception.json"
    run = subprocess.run([sys.executable, "-m", "bench.perception_bench", "--quick", "--out", str(out)],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    r = json.loads(out.read_text())
    assert {"date", "machine", "config", "streams", "speed", "accuracy", "faster_backend", "default_backend",
            "targets"} <= r.keys()
    assert set(r["speed"]) == {"torch", "onnx"} and r["faster_backend"] in r["speed"]
    assert r["default_backend"] in r["speed"] and r["accuracy"]["backend"] == r["default_backend"]
    streams = r["streams"]
    assert streams["faces"]["truth_faces_per_frame"] >= 1 and streams["no_faces"]["truth_faces_per_frame"] == 0
    for be, alone in r["detector_only"].items():
        assert be in r["speed"] and alone["frames"] == 6 and alone["detect_ms"]["p99"] >= alone["detect_ms"]["p50"] > 0
    for runs in r["speed"].values():
        assert set(runs) == {"faces", "faces_no_cache", "no_faces", "photo_bus"}
        for s in runs.values():
            assert s["frames"] == 3 and s["fps"] > 0 and s["cpu_cores_used"] > 0 and s["other_cores_busy"] >= 0
            assert set(s["stages_ms"]) == STAGES
            assert all(0 <= v["p50"] <= v["p99"] for v in s["stages_ms"].values())
            assert s["chain_ms"]["p99"] >= s["chain_ms"]["p50"] > 0
        assert runs["photo_bus"]["faces_found_per_frame"] == 2
        assert runs["photo_bus"]["faces_encoded"] == 4 and runs["photo_bus"]["faces_from_cache"] == 2  # 3 frames
        assert runs["faces_no_cache"]["faces_from_cache"] == 0
    for part in ("episode", "sweep"):
        acc = r["accuracy"][part]
        for bucket in (acc["overall"], *acc["by_altitude"].values()):
            assert bucket["frames"] > 0 and bucket["true_positives"] <= min(bucket["detections"],
                                                                            bucket["truth_any_visibility"])
            assert bucket["truth_found"] <= bucket["truth"] and bucket["faces_found"] <= bucket["truth_faces"]
            assert all(_share(bucket[k]) for k in ("precision", "recall", "face_recall", "face_precision"))
            assert sum(bucket["emotions_top"].values()) <= bucket["detected_faces"]
    assert set(r["accuracy"]["sweep"]["by_altitude"]) == {"1", "2", "3", "4", "5"}
    assert r["accuracy"]["episode"]["overall"]["frames"] == 10  # 10 UAVs, 1 step
    assert all(ok is None for ok in r["targets"].values())  # --quick: not judged
    assert (tmp_path / "perception.png").stat().st_size > 10_000
