"""Structured logs: one JSON object per line on stderr, with the service's role and id.

A swarm is many processes; one line per event with fixed fields (time, level, service, message,
then any extra fields) is what lets an operator grep, or a harness parse, all of them together.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path


class JsonFormatter(logging.Formatter):
    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        doc = {"t": round(time.time(), 3), "level": record.levelname.lower(), "service": self.service,
               "msg": record.getMessage()}
        doc.update(getattr(record, "fields", {}))
        if record.exc_info:
            doc["error"] = self.formatException(record.exc_info).splitlines()[-1]
        return json.dumps(doc, default=str)


def get_logger(service: str, level: int = logging.INFO, path: Path | None = None) -> logging.Logger:
    """The logger of one service process (idempotent): JSON lines on stderr, or appended to ``path``
    (a harness that shares its terminal with a progress display keeps its own lines out of it)."""
    log = logging.getLogger(f"dreus.{service}")
    if not log.handlers:
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        handler = logging.StreamHandler(sys.stderr) if path is None else logging.FileHandler(path)
        handler.setFormatter(JsonFormatter(service))
        log.addHandler(handler)
        log.setLevel(level)
        log.propagate = False
    return log


def event(log: logging.Logger, msg: str, level: int = logging.INFO, **fields: object) -> None:
    """Log ``msg`` with extra structured fields."""
    log.log(level, msg, extra={"fields": fields})


class Throttle:
    """At most one log line per key per ``every_s``: a flood of one bad message costs one line a
    minute, while its count (kept by the caller, on ``/metrics``) stays exact."""

    def __init__(self, every_s: float = 60.0) -> None:
        self.every_s = every_s
        self._last: dict[str, float] = {}

    def due(self, key: str) -> bool:
        now = time.monotonic()
        if now - self._last.get(key, -self.every_s) < self.every_s:
            return False
        self._last[key] = now
        return True
