"""Webhooks for alerts: every new, acknowledged or resolved alert is POSTed, signed, to each registered URL.

Delivery is the project's outbox pattern (``services.common.outbox``), with the queue inside the
database itself:

- **enqueue** (:meth:`Notifier.enqueue`): in the *same transaction* as the alert transition (the
  writer thread's batch that raises it, or the REST route that acknowledges / resolves it), one row
  per registered hook goes into ``webhook_outbox`` (and its ledger). A transition that commits has
  its deliveries committed with it; one that rolls back has none. Nothing is lost between the two.
- **send** (:class:`Dispatcher`): a thread of ``dreus db serve`` opens an ``Outbox`` on the same SQLite
  file (``table="webhook_outbox"``) and pumps it: each due delivery is POSTed; a 2xx acks it (the row
  goes), anything else (an HTTP error status, a refused connection, a timeout) is retried with capped
  exponential backoff, up to ``max_attempts`` sends, after which it moves to ``webhook_outbox_failed``
  with its last error. On every start the Outbox makes each stored delivery due at once, so deliveries
  pending when the process was killed go out after the restart (at least once: a receiver that got a
  delivery but whose 2xx was lost gets it again; ``X-Dreus-Delivery`` is stable, to deduplicate).

A delivery (``Content-Type: application/json``)::

    {"event": "alert.raised" | "alert.acknowledged" | "alert.resolved", "delivery": "<id>",
     "mission": "...", "occurred_at": "<ISO 8601>",
     "alert": {id, survivor_id, state, priority, raised_at, acknowledged_by, acknowledged_at,
               resolved_by, resolved_at, note},
     "survivor": {id, x, y, priority, emotion, lon?, lat?}}

with headers ``X-Dreus-Event``, ``X-Dreus-Delivery``, and ``X-Dreus-Signature-256: sha256=<hex>``, the
HMAC-SHA256 of the exact body bytes under the hook's secret (the receiver recomputes it and compares
in constant time; ``lon`` / ``lat`` appear when the database is georeferenced). Only PostgreSQL-backed
databases lack the dispatcher (``Outbox`` is SQLite): registering a hook there is refused with a 409.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy import event as sa_event
from sqlalchemy import insert, select, update
from sqlalchemy.orm import Session, sessionmaker

from services.common.config import check, setting
from services.common.outbox import Outbox
from services.db.geo import Georef
from services.db.models import Mission, Survivor, Webhook, WebhookLedger, WebhookOutbox, utcnow

log = logging.getLogger("dreus.db.webhooks")

TABLE = "webhook_outbox"
EVENTS = {"open": "alert.raised", "acknowledged": "alert.acknowledged", "resolved": "alert.resolved"}
SIGNATURE_HEADER = "X-Dreus-Signature-256"
_ALERT_FIELDS = ("id", "survivor_id", "state", "priority", "raised_at", "acknowledged_by", "acknowledged_at",
                 "resolved_by", "resolved_at", "note")


@dataclass(frozen=True)
class WebhookConfig:
    """How deliveries are sent and retried (``dreus db serve --webhook-*``)."""

    timeout_s: float = setting(5.0, 0.1, 120.0, doc="seconds one POST may take")
    retry_s: float = setting(1.0, 0.01, 3600.0, doc="first retry after this; doubled per failed send")
    max_retry_s: float = setting(300.0, 0.01, 86400.0, doc="longest wait between two sends")
    attempts: int = setting(12, 1, 1000, doc="sends before a delivery is given up (failed)")
    poll_s: float = setting(0.5, 0.01, 60.0, doc="look for new deliveries at least this often")

    def __post_init__(self) -> None:
        check(self)


def hook_key(hook_id: int) -> str:
    """The outbox key of a hook's deliveries."""
    return f"hook/{int(hook_id)}"


def sign(secret: str, body: bytes) -> str:
    """The ``X-Dreus-Signature-256`` value of ``body`` under ``secret``: ``sha256=<hex HMAC-SHA256>``."""
    return "sha256=" + hmac.new(secret.encode(), body, hashlib.sha256).hexdigest()


def verify(secret: str, body: bytes, signature: str) -> bool:
    """Whether ``signature`` is ``body``'s under ``secret`` (constant time): what a receiver does."""
    return hmac.compare_digest(sign(secret, body), signature or "")


def _iso(v: Any) -> Any:
    return v.isoformat() if isinstance(v, datetime) else v


class Notifier:
    """Enqueues alert deliveries in the caller's transaction and wakes the dispatcher once it commits."""

    def __init__(self, georef: Georef | None = None) -> None:
        self.georef = georef if georef is not None else Georef()
        self.wake = threading.Event()  # set after a commit that enqueued something
        self.counts = {"enqueued": 0}

    def enqueue(self, s: Session, mission: str, alerts: Sequence[Any]) -> int:
        """Queue one delivery per registered hook for each alert in ``alerts`` (ORM rows or mappings with
        the alert's columns; its ``state`` names the event), inside ``s``'s open transaction. Returns
        how many rows were queued (0 without hooks: one indexed read)."""
        hooks = s.execute(select(Webhook.id)).scalars().all()
        if not hooks or not alerts:
            return 0
        rows = [a if isinstance(a, dict) else {f: getattr(a, f) for f in _ALERT_FIELDS} for a in alerts]
        sids = sorted({int(r["survivor_id"]) for r in rows})
        survivors = {r.id: r for r in s.execute(select(Survivor.id, Survivor.x, Survivor.y, Survivor.priority,
                                                       Survivor.emotion).where(Survivor.id.in_(sids)))}
        cell_m = s.scalar(select(Mission.cell_m).where(Mission.id == mission)) or 10.0
        now_wall, now = time.time(), time.monotonic()  # next_try on the Outbox's clock (system-wide monotonic)
        queue, ledger = [], []
        for r in rows:
            kind = EVENTS[r["state"]]
            sv = survivors.get(int(r["survivor_id"]))
            survivor: dict[str, Any] = {"id": int(r["survivor_id"])}
            if sv is not None:
                survivor.update(x=sv.x, y=sv.y, priority=sv.priority, emotion=sv.emotion)
                if self.georef.is_set:
                    lon, lat = self.georef.to_lonlat(sv.x, sv.y, cell_m)
                    survivor.update(lon=float(lon), lat=float(lat))
            alert = {f: _iso(r.get(f)) for f in _ALERT_FIELDS}
            occurred = {"open": r.get("raised_at"), "acknowledged": r.get("acknowledged_at"),
                        "resolved": r.get("resolved_at")}[r["state"]] or utcnow()
            for hook in hooks:
                wid = f"{hook}-{int(r['id'])}-{r['state']}"
                body = json.dumps({"event": kind, "delivery": wid, "mission": mission, "occurred_at": _iso(occurred),
                                   "alert": alert, "survivor": survivor}, separators=(",", ":")).encode()
                queue.append({"write_id": wid, "key": hook_key(hook), "payload": body, "created": now_wall,
                              "attempts": 0, "next_try": now})
                ledger.append({"write_id": wid, "key": hook_key(hook), "created": now_wall})
        s.execute(insert(WebhookOutbox), queue)
        s.execute(insert(WebhookLedger), ledger)
        if not sa_event.contains(s, "after_commit", self._committed):
            sa_event.listen(s, "after_commit", self._committed, once=True)
        self.counts["enqueued"] += len(queue)
        return len(queue)

    def _committed(self, _session: Session) -> None:
        self.wake.set()


def sqlite_path(url: str) -> Path | None:
    """The file behind a SQLite URL (None for PostgreSQL or an in-memory database: no dispatcher there)."""
    from sqlalchemy.engine import make_url

    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite" or not parsed.database or parsed.database == ":memory:":
        return None
    return Path(parsed.database)


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args: Any, **kwargs: Any) -> None:  # a 3xx is an error, not a new target
        return None


class DeliveryError(Exception):
    """A delivery the receiver did not take (HTTP status, refused, timed out)."""


class Dispatcher:
    """Sends the queued deliveries from a thread: an ``Outbox`` over the database's ``webhook_outbox``."""

    def __init__(self, path: str | Path, sessions: sessionmaker[Session], notifier: Notifier,
                 cfg: WebhookConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else WebhookConfig()
        self.sessions, self.notifier = sessions, notifier
        self._opener = urllib.request.build_opener(_NoRedirect)
        self.outbox = Outbox(path, self._send, table=TABLE, base_delay=self.cfg.retry_s,
                             max_delay=self.cfg.max_retry_s, max_attempts=self.cfg.attempts)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counts = {"delivered": 0, "errors": 0}

    def start(self) -> Dispatcher:
        self._thread = threading.Thread(target=self._loop, name="db-webhooks", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop sending (what is pending stays queued for the next start) and close the outbox."""
        self._stop.set()
        self.notifier.wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self.outbox.close()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.notifier.wake.clear()
                nxt = self.outbox.next_due()  # a read: it never waits on (or holds up) the ingestion's writes
                if nxt is not None and nxt <= time.monotonic():
                    self.outbox.pump(limit=100)  # claims in a write transaction: only when something is due
                    nxt = self.outbox.next_due()
            except Exception as exc:  # noqa: BLE001 - the database busy or gone: try again later
                log.warning("webhook pump failed: %s: %s", type(exc).__name__, exc)
                nxt = None
            wait = self.cfg.poll_s if nxt is None else min(self.cfg.poll_s, max(0.0, nxt - time.monotonic()))
            if wait > 0:
                self.notifier.wake.wait(wait)

    def _send(self, write_id: str, key: str, payload: bytes) -> None:
        hook_id = int(key.split("/", 1)[1])
        with self.sessions() as s:
            hook = s.get(Webhook, hook_id)
            if hook is None:  # deleted meanwhile: nobody to tell
                self.outbox.ack([write_id])
                return
            url, secret = hook.url, hook.secret
        kind = json.loads(payload).get("event", "")
        req = urllib.request.Request(url, data=payload, method="POST", headers={
            "Content-Type": "application/json", "User-Agent": "dreus-webhooks/1", "X-Dreus-Event": kind,
            "X-Dreus-Delivery": write_id, SIGNATURE_HEADER: sign(secret, payload)})
        try:
            try:
                with self._opener.open(req, timeout=self.cfg.timeout_s) as resp:
                    status = resp.status
            except urllib.error.HTTPError as exc:
                status = exc.code
            if not 200 <= status < 300:
                raise DeliveryError(f"HTTP {status} from the receiver")
        except Exception as exc:
            self.counts["errors"] += 1
            reason = exc.reason if isinstance(exc, urllib.error.URLError) else exc
            self._record(hook_id, last_error=f"{type(exc).__name__}: {reason}"[:1000], last_error_at=utcnow())
            raise
        self.outbox.ack([write_id])
        self.counts["delivered"] += 1
        self._record(hook_id, last_delivered_at=utcnow())

    def _record(self, hook_id: int, **values: Any) -> None:
        try:
            with self.sessions() as s:
                s.execute(update(Webhook).where(Webhook.id == hook_id).values(**values))
                s.commit()
        except Exception as exc:  # noqa: BLE001 - diagnostics only; the delivery itself is in the outbox
            log.warning("could not record webhook %d's state: %s", hook_id, exc)

    def stats(self) -> dict[str, int]:
        return {"webhooks_delivered": self.counts["delivered"], "webhooks_errors": self.counts["errors"],
                "webhooks_enqueued": self.notifier.counts["enqueued"]}
