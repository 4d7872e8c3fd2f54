"""Alert webhooks: registered by an admin, signed, retried through the database's outbox, kept across a SIGKILL.

Real parts: uvicorn serving the API (in a thread, and as a `dreus db serve` process that a test SIGKILLs),
SQLite files through SQLAlchemy, the ingester raising alerts, and a real HTTP receiver on 127.0.0.1
(``http.server`` in a thread) that checks every delivery's HMAC-SHA256 signature.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import wait_for
from db_fixtures import ADMIN_TOKEN, AUTH, READER_TOKEN, RESPONDER_TOKEN, bearer, populate, serve
from sqlalchemy import select

from services.common import codec
from services.common.outbox import Outbox
from services.db import models as m
from services.db.api import create_app
from services.db.engine import open_db
from services.db.ingest import Ingestor, MissionInfo, Write
from services.db.webhooks import SIGNATURE_HEADER, Dispatcher, Notifier, WebhookConfig, verify

PY = [sys.executable, "-m", "services.cli"]
FAST = WebhookConfig(timeout_s=2.0, retry_s=0.05, max_retry_s=0.2, attempts=50, poll_s=0.05)


class Receiver:
    """A webhook receiver on 127.0.0.1: answers ``status`` (switchable), records each delivery and whether
    its signature verified under ``secret``."""

    def __init__(self) -> None:
        self.status, self.secret = 200, ""
        self.got: list[dict] = []  # every request: headers, body, parsed, verified, answered
        self.lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 - http.server's name
                body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                with outer.lock:
                    status = outer.status
                    outer.got.append({"headers": dict(self.headers), "body": body, "json": json.loads(body),
                                      "verified": verify(outer.secret, body, self.headers.get(SIGNATURE_HEADER, "")),
                                      "status": status})
                self.send_response(status)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def delivered(self) -> list[dict]:
        """Requests answered with a 2xx."""
        with self.lock:
            return [g for g in self.got if 200 <= g["status"] < 300]

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    r = Receiver()
    yield r
    r.close()


@contextmanager
def api(tmp_path: Path, cfg: WebhookConfig = FAST, n_survivors: int = 40) -> Iterator[tuple[str, object]]:
    """The REST API with a webhook dispatcher on a seeded SQLite file, under a real uvicorn."""
    db = tmp_path / "db.sqlite"
    engine, sessions = open_db(f"sqlite:///{db}")
    data = populate(sessions, "m1", n_survivors, 50, seed=3)
    notifier = Notifier()
    dispatcher = Dispatcher(db, sessions, notifier, cfg).start()
    try:
        with serve(create_app(sessions, "m1", AUTH, cache_s=0, webhooks=notifier)) as url:
            yield url, data
    finally:
        dispatcher.stop()
        engine.dispose()


def register(url: str, hook_url: str) -> dict:
    r = httpx.post(f"{url}/webhooks", json={"url": hook_url, "description": "ops room"}, headers=bearer(ADMIN_TOKEN))
    assert r.status_code == 201, r.text
    return r.json()


def hook_state(url: str, hook_id: int) -> dict:
    r = httpx.get(f"{url}/webhooks/{hook_id}", headers=bearer(ADMIN_TOKEN))
    assert r.status_code == 200, r.text
    return r.json()


def test_acknowledged_and_resolved_alerts_are_posted_signed_and_counted(tmp_path, receiver):
    with api(tmp_path) as (url, data):
        hook = register(url, receiver.url)
        receiver.secret = hook["secret"]
        assert hook["pending"] == hook["delivered"] == hook["failed"] == 0 and len(hook["secret"]) >= 40
        listed = httpx.get(f"{url}/webhooks", headers=bearer(ADMIN_TOKEN)).json()
        assert [h["id"] for h in listed] == [hook["id"]] and "secret" not in listed[0]  # shown once only
        assert "secret" not in hook_state(url, hook["id"])
        alert = next(a for a in data.alerts if a["state"] == "open")
        r = httpx.post(f"{url}/alerts/{alert['id']}/ack", json={"note": "team 2 on the way"},
                       headers=bearer(RESPONDER_TOKEN))
        assert r.status_code == 200, r.text
        assert httpx.post(f"{url}/alerts/{alert['id']}/ack", headers=bearer(RESPONDER_TOKEN)).status_code == 200
        assert httpx.post(f"{url}/alerts/{alert['id']}/resolve", json={"note": "evacuated"},
                          headers=bearer(RESPONDER_TOKEN)).status_code == 200
        assert wait_for(lambda: len(receiver.delivered()) == 2, 10)
        first, second = receiver.delivered()
        assert first["verified"] and second["verified"]
        assert [g["json"]["event"] for g in (first, second)] == ["alert.acknowledged", "alert.resolved"]
        assert first["headers"]["X-Dreus-Event"] == "alert.acknowledged"
        assert first["headers"]["X-Dreus-Delivery"] == first["json"]["delivery"]
        body = second["json"]
        sv = data.survivor(alert["survivor_id"])
        assert body["mission"] == "m1" and body["alert"]["id"] == alert["id"]
        assert body["alert"]["state"] == "resolved" and body["alert"]["note"] == "evacuated"
        assert body["alert"]["acknowledged_by"] == body["alert"]["resolved_by"] == "medic-1"
        assert (body["survivor"]["id"], body["survivor"]["x"], body["survivor"]["y"]) == (sv["id"], sv["x"], sv["y"])
        assert not verify("another secret", second["body"], second["headers"][SIGNATURE_HEADER])
        assert wait_for(lambda: hook_state(url, hook["id"])["delivered"] == 2, 5)
        state = hook_state(url, hook["id"])
        assert (state["pending"], state["failed"], state["last_error"]) == (0, 0, None)
        assert state["last_delivered_at"] is not None
        assert httpx.delete(f"{url}/webhooks/{hook['id']}", headers=bearer(ADMIN_TOKEN)).status_code == 204
        assert httpx.get(f"{url}/webhooks/{hook['id']}", headers=bearer(ADMIN_TOKEN)).status_code == 404
        assert httpx.delete(f"{url}/webhooks/{hook['id']}", headers=bearer(ADMIN_TOKEN)).status_code == 404


def test_a_failing_receiver_is_retried_with_backoff_then_given_up(tmp_path, receiver):
    cfg = WebhookConfig(timeout_s=2.0, retry_s=0.05, max_retry_s=0.4, attempts=4, poll_s=0.05)
    with api(tmp_path, cfg) as (url, data):
        hook = register(url, receiver.url)
        receiver.secret, receiver.status = hook["secret"], 500
        open_alerts = [a for a in data.alerts if a["state"] == "open"]
        assert len(open_alerts) >= 2
        httpx.post(f"{url}/alerts/{open_alerts[0]['id']}/ack", headers=bearer(RESPONDER_TOKEN)).raise_for_status()
        assert wait_for(lambda: len(receiver.got) >= 2, 10)  # failed and retried
        state = hook_state(url, hook["id"])
        assert state["pending"] == 1 and state["delivered"] == 0 and state["last_error"] == "DeliveryError: HTTP 500 " \
            "from the receiver"
        assert wait_for(lambda: hook_state(url, hook["id"])["failed"] == 1, 10)  # 4 sends, then given up
        assert len(receiver.got) == 4 and hook_state(url, hook["id"])["pending"] == 0
        receiver.status = 204  # back: the next alert is delivered, the failed one stays failed
        httpx.post(f"{url}/alerts/{open_alerts[1]['id']}/resolve", headers=bearer(RESPONDER_TOKEN)).raise_for_status()
        assert wait_for(lambda: hook_state(url, hook["id"])["delivered"] == 1, 10)
        assert [g["json"]["alert"]["id"] for g in receiver.delivered()] == [open_alerts[1]["id"]]
        assert hook_state(url, hook["id"])["failed"] == 1


@pytest.mark.parametrize("hook_url,needle", [
    ("ftp://127.0.0.1/x", "scheme must be http or https"), ("http://", "no host"), ("not a url", "space"),
    ("http://user:pw@127.0.0.1/x", "no user name or password"), ("http://127.0.0.1/x#frag", "fragment"),
    ("http://127.0.0.1:99999/x", "not a URL"), ("http://127.0.0.1:0/x", "port 0"),
    ("http://127.0.0.1/" + "a" * 2100, "2048"), ("http://127.0.0.1/\x00", "control character"),
])
def test_a_bad_webhook_url_is_a_422_with_the_reason(tmp_path, hook_url, needle):
    with api(tmp_path, n_survivors=0) as (url, _):
        r = httpx.post(f"{url}/webhooks", json={"url": hook_url}, headers=bearer(ADMIN_TOKEN))
        assert r.status_code == 422 and needle in r.text, r.text


def test_webhook_routes_are_for_admins_and_refuse_bad_requests_with_4xx(tmp_path, receiver):
    with api(tmp_path, n_survivors=0) as (url, _):
        for token in (READER_TOKEN, RESPONDER_TOKEN):
            assert httpx.post(f"{url}/webhooks", json={"url": receiver.url}, headers=bearer(token)).status_code == 403
            assert httpx.get(f"{url}/webhooks", headers=bearer(token)).status_code == 403
        assert httpx.get(f"{url}/webhooks").status_code == 401
        hook = register(url, receiver.url)
        r = httpx.post(f"{url}/webhooks", json={"url": receiver.url}, headers=bearer(ADMIN_TOKEN))
        assert r.status_code == 409 and "already registered" in r.text
        for body in ({}, {"url": 5}, {"url": receiver.url + "2", "extra": 1}, [1, 2]):
            assert httpx.post(f"{url}/webhooks", json=body, headers=bearer(ADMIN_TOKEN)).status_code == 422
        r = httpx.post(f"{url}/webhooks", content=b"\xff\xfe{", headers={**bearer(ADMIN_TOKEN),
                                                                       "Content-Type": "application/json"})
        assert 400 <= r.status_code < 500, r.text
        for path in ("/webhooks/0", "/webhooks/abc", f"/webhooks/{10**30}"):
            assert httpx.get(f"{url}{path}", headers=bearer(ADMIN_TOKEN)).status_code == 422
        assert httpx.get(f"{url}/webhooks/{hook['id'] + 1}", headers=bearer(ADMIN_TOKEN)).status_code == 404


def test_an_alert_the_ingester_raises_is_delivered_and_enqueued_in_its_transaction(tmp_path, receiver):
    db = tmp_path / "db.sqlite"
    engine, sessions = open_db(f"sqlite:///{db}")
    with sessions() as s:
        s.add(m.Webhook(url=receiver.url, secret="s3cret", created_by="test"))
        s.commit()
    receiver.secret = "s3cret"
    ing = Ingestor(sessions, MissionInfo("m1", 64, 64))
    notifier = Notifier()
    ing.survivors.notifier = notifier
    face = np.random.default_rng(0).normal(0, 0.09, 128).astype(np.float32).tolist()
    fear = [0, 0, 1, 0, 0, 0, 0]

    def sighting(t: float) -> Write:
        return Write("sighting", ("uav", "1"), codec.Sighting(schema=1, write_id=f"w{t}", uav_id=1, tick=int(t),
                     time_s=t, x=5, y=5, confidence=0.9, emotion_scores=fear, track_id=0, encoding=face))

    ing.apply([sighting(0.0), sighting(70.0)])  # afraid and still for 70 s: an alert
    with sessions() as s:
        alert = s.execute(select(m.Alert)).scalar_one()
        queued = s.execute(select(m.WebhookOutbox)).scalars().all()
    assert [q.write_id for q in queued] == [f"1-{alert.id}-open"]  # committed with the alert
    assert notifier.wake.is_set()
    dispatcher = Dispatcher(db, sessions, notifier, FAST).start()
    try:
        assert wait_for(lambda: len(receiver.delivered()) == 1, 10)
    finally:
        dispatcher.stop()
        engine.dispose()
    got = receiver.delivered()[0]
    assert got["verified"] and got["json"]["event"] == "alert.raised"
    assert got["json"]["alert"]["id"] == alert.id and got["json"]["alert"]["state"] == "open"
    assert got["json"]["survivor"]["id"] == alert.survivor_id and got["json"]["survivor"]["priority"] >= 0.5


def test_outboxes_share_a_file_by_table_and_give_up_after_max_attempts(tmp_path):
    sent: list[str] = []

    def fail(wid: str, key: str, payload: bytes) -> None:
        sent.append(wid)
        raise ConnectionError("down")

    clock = [0.0]
    a = Outbox(tmp_path / "x.sqlite", lambda *x: None, clock=lambda: clock[0])
    b = Outbox(tmp_path / "x.sqlite", fail, clock=lambda: clock[0], table="hooks", max_attempts=2, base_delay=1.0)
    a.put("k", b"a")
    b.put("k", b"b", write_id="w1")
    assert (a.pending(), b.pending()) == (1, 1)
    b.pump()
    clock[0] = 0.5
    assert b.pump() == 0 and sent == ["w1"]  # not due before its backoff
    clock[0] = 1.0
    b.pump()
    assert sent == ["w1", "w1"] and (b.pending(), b.failed(), a.pending()) == (0, 1, 1)
    assert b.stats()["gave_up"] == 1 and [w for w, _ in b.ledger()] == ["w1"]
    with sqlite3.connect(tmp_path / "x.sqlite") as conn:
        assert conn.execute("SELECT error FROM hooks_failed").fetchone()[0] == "ConnectionError: down"
    a.close()
    b.close()


def _start(db: Path, log: Path) -> tuple[subprocess.Popen, str]:
    env = {**os.environ, "DREUS_DB_TOKENS": f"ops:admin:{ADMIN_TOKEN},medic:responder:{RESPONDER_TOKEN}"}
    proc = subprocess.Popen([*PY, "db", "serve", "--db", f"sqlite:///{db}", "--no-bus", "--mission", "m1",
                             "--port", "0", "--cache-ms", "0", "--webhook-retry-s", "0.05",
                             "--webhook-max-retry-s", "0.2", "--webhook-attempts", "1000"],
                            stdout=subprocess.PIPE, stderr=open(log, "ab"), text=True, env=env)  # noqa: SIM115
    line = proc.stdout.readline()
    assert line, f"db serve did not start: {log.read_text()[-2000:]}"
    url = json.loads(line)["http"]
    assert wait_for(lambda: httpx.get(f"{url}/readyz").status_code == 200, 20)
    return proc, url


def test_deliveries_pending_at_a_sigkill_are_delivered_after_the_restart(tmp_path, receiver):
    db, log = tmp_path / "db.sqlite", tmp_path / "db.log"
    engine, sessions = open_db(f"sqlite:///{db}")
    data = populate(sessions, "m1", 60, 0, seed=11)
    engine.dispose()
    targets = [a for a in data.alerts if a["state"] != "resolved"]
    assert len(targets) >= 4
    receiver.status = 503  # the receiver is down: every delivery stays pending
    proc, url = _start(db, log)
    try:
        hook = register(url, receiver.url)
        receiver.secret = hook["secret"]
        for a in targets:
            r = httpx.post(f"{url}/alerts/{a['id']}/resolve", json={"note": "done"}, headers=bearer(RESPONDER_TOKEN))
            assert r.status_code == 200, r.text
        assert wait_for(lambda: len(receiver.got) > len(targets), 10)  # tried and retried
        state = hook_state(url, hook["id"])
        assert state["pending"] == len(targets) and state["last_error"].endswith("HTTP 503 from the receiver")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with sqlite3.connect(db) as conn:  # committed with the transitions, still queued after the kill
        assert conn.execute("SELECT COUNT(*) FROM webhook_outbox").fetchone()[0] == len(targets)
    receiver.status = 200
    proc, url = _start(db, log)
    try:
        assert wait_for(lambda: hook_state(url, hook["id"])["delivered"] == len(targets), 20)
        state = hook_state(url, hook["id"])
        assert (state["pending"], state["failed"]) == (0, 0)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
    delivered = receiver.delivered()
    assert all(g["verified"] for g in delivered)
    assert sorted(g["json"]["alert"]["id"] for g in delivered) == sorted(a["id"] for a in targets)
    assert {g["json"]["event"] for g in delivered} == {"alert.resolved"}
