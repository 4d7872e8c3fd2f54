"""The store of evaluations: a report re-run reuses an evaluation only when nothing it depends on changed."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from services.env.config import load_scenario
from services.experiments import eval_cache
from services.experiments.base import Context, Scale
from services.experiments.runs import ensure_run, train_config


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    return ensure_run(train_config("tiny", 2, 0, k=1), tmp_path_factory.mktemp("runs"))


def context(root: Path) -> Context:
    return Context("t", Scale("tiny", (3,), (2,), eval_episodes=2), root / "out", root, "t")


def test_a_second_evaluation_is_read_back_equal_and_not_run_again(tmp_path, run):
    ctx = context(tmp_path)
    first = ctx.evaluate(3, "dqn", run / "model.pt")
    stored = list((tmp_path / "evaluations").glob("*.json"))
    assert len(stored) == 1 and len(first) == 2 and first[0]["seed"] != first[1]["seed"]
    stored[0].write_text(json.dumps([{**e, "coverage_pct": -1.0} for e in first]))  # mark the stored copy
    again = ctx.evaluate(3, "dqn", run / "model.pt")
    assert [e["coverage_pct"] for e in again] == [-1.0, -1.0]  # read from the store, not recomputed
    assert again[0]["found_per_step"] == first[0]["found_per_step"]


def test_what_the_episodes_depend_on_is_in_the_key(tmp_path, run):
    cfg = load_scenario("tiny", uavs=3)
    base = eval_cache.key(cfg, "dqn", run / "model.pt", False, 10_000, 2)
    assert base == eval_cache.key(cfg, "dqn", run / "model.pt", False, 10_000, 2)
    other = tmp_path / "other.pt"
    shutil.copy(run / "resume.pt", other)
    changed = [
        eval_cache.key(cfg.replace(debris=cfg.debris + 1), "dqn", run / "model.pt", False, 10_000, 2),
        eval_cache.key(cfg, "greedy", None, False, 10_000, 2),
        eval_cache.key(cfg, "dqn", other, False, 10_000, 2),  # another checkpoint's bytes
        eval_cache.key(cfg, "dqn", run / "model.pt", True, 10_000, 2),
        eval_cache.key(cfg, "dqn", run / "model.pt", False, 10_001, 2),
        eval_cache.key(cfg, "dqn", run / "model.pt", False, 10_000, 3),
    ]
    assert len({base, *changed}) == len(changed) + 1
    copy = tmp_path / "copy.pt"
    shutil.copy(run / "model.pt", copy)  # the same bytes elsewhere: the same evaluation
    assert eval_cache.key(cfg, "dqn", copy, False, 10_000, 2) == base


def test_a_change_to_the_code_that_steps_the_world_or_acts_changes_the_digest(tmp_path):
    for part in eval_cache.CODE:
        src = eval_cache.ROOT / part
        if src.is_dir():
            shutil.copytree(src, tmp_path / part, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            (tmp_path / part).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(src, tmp_path / part)
    assert eval_cache.code_digest(tmp_path) == eval_cache.code_digest()
    for module in ("services/env/world.py", "services/uav/policies.py", "services/experiments/measure.py"):
        path = tmp_path / module
        path.write_text(path.read_text() + "\n# changed\n")
        eval_cache.code_digest.cache_clear()
        assert eval_cache.code_digest(tmp_path) != eval_cache.code_digest(), module
        path.write_text(path.read_text()[: -len("\n# changed\n")])
