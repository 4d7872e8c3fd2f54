"""The run archive: a finished run kept in the repository comes back in a fresh store untrained."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.common.config import ConfigError
from services.experiments import archive
from services.experiments.base import Context, Scale
from services.experiments.cli import run_experiment
from services.experiments.runs import ensure_run, finished, read_rows, train_config

CFG = train_config("tiny", 2, 0, k=1)


@pytest.fixture(scope="module")
def archived(tmp_path_factory) -> tuple[Path, Path]:
    """(the trained run's folder, the archive it was saved to)."""
    root = tmp_path_factory.mktemp("archive")
    return ensure_run(CFG, root / "store", archive=root / "archive"), root / "archive"


def test_a_trained_run_is_archived_without_its_replay(archived):
    folder, arch = archived
    kept = sorted(p.name for p in (arch / folder.name).iterdir())
    assert kept == ["config.json", "metrics.jsonl.gz", "model.pt"]
    assert (folder / "resume.pt").exists()  # the store keeps everything


def test_a_fresh_store_gets_the_run_back_without_training(archived, tmp_path):
    folder, arch = archived
    store = tmp_path / "fresh"
    assert finished(CFG, store, arch) and not finished(CFG, store)
    back = ensure_run(CFG, store, archive=arch)
    assert back == store / folder.name
    assert (back / "model.pt").read_bytes() == (folder / "model.pt").read_bytes()
    assert read_rows(back) == read_rows(folder)
    assert not archive.has_swarm(back) and archive.has_swarm(folder)  # restored, not trained again


def test_archiving_the_same_run_twice_writes_the_same_bytes(archived, tmp_path):
    folder, arch = archived
    again = archive.save(folder, tmp_path / "again")
    for name in ("metrics.jsonl.gz", "model.pt", "config.json"):
        assert (again / name).read_bytes() == (arch / folder.name / name).read_bytes()


def test_a_restore_replaces_an_interrupted_runs_leftovers(archived, tmp_path):
    folder, arch = archived
    stale = tmp_path / "store" / folder.name
    stale.mkdir(parents=True)
    (stale / "resume.pt").write_bytes(b"an interrupted run")
    (stale / "metrics.jsonl").write_text(json.dumps({"episode": 0, "coverage_pct": -1.0}) + "\n")
    assert archive.restore(folder.name, tmp_path / "store", arch)
    assert not archive.has_swarm(stale) and read_rows(stale) == read_rows(folder)


def test_the_archive_never_overwrites_a_run_the_store_holds(archived, tmp_path):
    folder, arch = archived
    store = tmp_path / "store"
    ensure_run(CFG, store, archive=arch)
    (store / folder.name / "model.pt").write_bytes(b"the store's own")
    assert not archive.restore(folder.name, store, arch)
    assert (store / folder.name / "model.pt").read_bytes() == b"the store's own"


def test_flying_a_restored_runs_swarm_says_what_is_missing(archived, tmp_path):
    folder, arch = archived
    back = ensure_run(CFG, tmp_path / "store", archive=arch)
    ctx = Context("t", Scale("tiny", (3,), (2,), eval_episodes=1), tmp_path / "out", tmp_path / "store", "t")
    with pytest.raises(ConfigError, match="resume.pt"):
        ctx.evaluate(3, "dqn", back / "resume.pt")
    assert len(ctx.evaluate(3, "dqn", back / "model.pt")) == 1  # the global model flies


def test_a_report_from_archived_runs_leaves_the_swarm_rows_out_and_says_so(tmp_path):
    arch = tmp_path / "archive"
    first = run_experiment("looks", tmp_path / "a", tmp_path / "store-a", quick=True, archive=arch)
    assert any((arch / key / "model.pt").exists() for key in json.loads(first["json"].read_text())["runs"])
    second = run_experiment("looks", tmp_path / "b", tmp_path / "store-b", quick=True, archive=arch)
    a, b = (json.loads(p["json"].read_text()) for p in (first, second))
    assert a["runs"].keys() == b["runs"].keys()  # the same runs, restored rather than trained
    assert not any((tmp_path / "store-b" / key / "resume.pt").exists() for key in b["runs"])
    rows = lambda doc: {r[0] for t in doc["tables"] for r in t["rows"]}  # noqa: E731
    assert any(", swarm" in r for r in rows(a)) and not any(", swarm" in r for r in rows(b))
    assert any("global model" in r for r in rows(b))
    assert any("restored from the run archive" in note for note in b["notes"])
