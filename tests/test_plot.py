"""`dreus plot`: learning curves of real (tiny) training runs side by side."""

from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
from PIL import Image
from test_trainer import config

from services.train.plot import trailing_mean
from services.train.trainer import Trainer

PY = [sys.executable, "-m", "services.cli"]


def test_two_runs_are_drawn_side_by_side_with_a_summary(tmp_path):
    runs = []
    for name, agg in (("fed", "fedavg"), ("solo", "none")):
        out = tmp_path / name
        Trainer(config(3, aggregator=agg), out).run()
        runs.append(str(out))
    png = tmp_path / "curves.png"
    result = subprocess.run([*PY, "plot", *runs, "--out", str(png), "--smooth", "2"], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] >= 1000 and im.size[1] >= 600
    with open(png.with_suffix(".csv")) as f:
        rows = list(csv.DictReader(f))
    assert {r["metric"] for r in rows} == {"reward", "coverage_pct", "survivors_found_pct", "collisions"}
    assert {r["run"].split(" ")[0] for r in rows} == {"fed", "solo"} and all(r["episodes"] == "3" for r in rows)


def test_trailing_mean_and_bad_input(tmp_path):
    np.testing.assert_allclose(trailing_mean(np.array([1.0, 3.0, 5.0, np.nan]), 2), [1.0, 2.0, 4.0, 5.0])
    result = subprocess.run([*PY, "plot", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "not a training run" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
