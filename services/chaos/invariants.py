"""What must hold after a mission under faults, read from the files the run left behind.

Every producer of writes that must reach the database (the env's cells, damage and simulated
sightings; perception's sightings) puts them in a durable outbox, whose ``ledger`` keeps every write
id it ever accepted. The database records every write it applied in ``applied_writes`` (and every
write it refused, with the reason, in ``dead_letters``). So after the run, with no process left:

- lost = produced and neither applied nor dead-lettered (must be 0 once links return);
- duplicates = writes applied that no producer made, plus sightings stored twice (must be 0);
- resends the database dropped as already applied show that at-least-once delivery did its work.
"""

from __future__ import annotations

import sqlite3
from collections import Counter
from pathlib import Path

OUTBOXES = ("env-outbox.sqlite", "perception-outbox.sqlite")
KINDS = {"sightings": "sighting", "cells": "cells", "damage": "damage"}  # key chunk -> applied_writes.kind


def _rows(path: Path, sql: str) -> list[tuple]:
    if not path.exists():
        return []
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as conn:
        try:
            return conn.execute(sql).fetchall()
        except sqlite3.OperationalError:  # a table this file never got
            return []


def writes(out: Path) -> tuple[dict[str, dict[str, int]], int]:
    """Per kind of write: produced, committed, dead-lettered, lost, duplicates; and how many writes are still
    pending in the outboxes."""
    produced: dict[str, set[str]] = {k: set() for k in KINDS}
    pending = 0
    for name in OUTBOXES:
        for write_id, key in _rows(out / name, "SELECT write_id, key FROM ledger"):
            what = key.split("/")[2] if key.count("/") >= 2 else ""
            if what in produced:
                produced[what].add(write_id)
        pending += sum(n for (n,) in _rows(out / name, "SELECT COUNT(*) FROM outbox"))
    db = out / "dreus.sqlite"
    applied = {w: k for w, k in _rows(db, "SELECT write_id, kind FROM applied_writes")}
    dead = {w for (w,) in _rows(db, "SELECT write_id FROM dead_letters")}
    stored = Counter(w for (w,) in _rows(db, "SELECT write_id FROM sightings"))
    everyone = set().union(*produced.values())
    result = {}
    for what, kind in KINDS.items():
        ids = produced[what]
        committed = {w for w, k in applied.items() if k == kind}
        foreign = committed - everyone
        twice = sum(n - 1 for n in stored.values() if n > 1) if what == "sightings" else 0
        result[what] = {"produced": len(ids), "committed": len(ids & committed), "dead_letters": len(ids & dead),
                        "lost": len(ids - committed - dead), "duplicates": len(foreign) + twice}
    return result, pending


def rounds(aggregator_log: Path) -> list[tuple[float, int]]:
    """``(epoch seconds, round)`` of every federated round the aggregator logged."""
    import json

    out = []
    if aggregator_log.exists():
        for line in aggregator_log.read_text().splitlines():
            if '"round aggregated"' in line:
                rec = json.loads(line)
                out.append((float(rec.get("t", 0.0)), int(rec.get("round", 0))))
    return out
