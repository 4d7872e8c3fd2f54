"""Evaluations kept beside the training runs, so that a report re-run evaluates only what changed.

An evaluation (``eval_episodes`` epsilon-0 episodes of one policy on one world) takes minutes at 150
UAVs, and every report re-evaluates every policy it shows. The store keeps each one under
``RUNS/evaluations/KEY.json``. The key is a hash of everything the episodes depend on: the full world
configuration, the policy and its checkpoint's bytes, the traffic shield, the evaluation seeds, and
the source of the code that steps the world and acts (``services/env``, ``services/uav``,
``services/common`` and the measuring loop). The trade-off: a change anywhere in that code, even a
comment, re-evaluates everything; a key that missed a behaviour change would be worse, a stale number
in a report.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from collections.abc import Callable
from pathlib import Path

from services.common.files import atomic_path
from services.env.config import WorldConfig

ROOT = Path(__file__).resolve().parents[2]
CODE = ("services/env", "services/uav", "services/common", "services/experiments/measure.py")


@functools.cache
def code_digest(root: Path = ROOT) -> str:
    """A hash of the source every evaluation runs, the ``CODE`` parts under ``root`` (read once a process)."""
    h = hashlib.sha1()
    for part in CODE:
        path = root / part
        for f in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


@functools.cache
def _file_digest(path: Path, size: int, mtime_ns: int) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 24):
            h.update(chunk)
    return h.hexdigest()


def file_digest(path: Path) -> str:
    """A checkpoint's content hash (memoised on its size and mtime: a resume file is gigabytes)."""
    st = path.stat()
    return _file_digest(path.resolve(), st.st_size, st.st_mtime_ns)


def key(cfg: WorldConfig, policy: str, checkpoint: Path | None, traffic: bool, seed: int, episodes: int,
        clearance: float = 0.0) -> str:
    doc = {"world": dataclasses.asdict(cfg), "policy": policy, "traffic": traffic, "seed": seed,
           "episodes": episodes, "checkpoint": file_digest(checkpoint) if checkpoint else None,
           "code": code_digest()}
    if clearance:  # absent when off, so the evaluations stored before it keep their keys
        doc["clearance"] = clearance
    return hashlib.sha1(json.dumps(doc, sort_keys=True, default=list).encode()).hexdigest()[:16]


def cached(root: Path, name: str, compute: Callable[[], list[dict]]) -> tuple[list[dict], bool]:
    """The evaluation stored as ``root/evaluations/name.json``, or ``compute()`` stored there; and
    whether it was reused."""
    path = Path(root) / "evaluations" / f"{name}.json"
    if path.exists():
        return json.loads(path.read_text()), True
    out = compute()
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(out))
    return json.loads(path.read_text()), False  # the same types whether reused or not
