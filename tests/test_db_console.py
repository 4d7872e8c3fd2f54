"""The rescue console at / and its pushed updates (/events): offline, strict CSP, user text escaped, role-aware."""

from __future__ import annotations

import asyncio
import json
import re
from collections.abc import Iterator
from types import SimpleNamespace
from urllib.parse import urljoin, urlsplit

import httpx
import pytest
from browser import PageRefs, console_login, map_count, policy
from db_fixtures import ADMIN_TOKEN, AUTH, READER_TOKEN, RESPONDER_TOKEN, bearer, populate, serve
from sqlalchemy import insert, select

from services.common import codec
from services.db.api import create_app
from services.db.auth import Principal
from services.db.engine import open_db
from services.db.events import EventHub
from services.db.models import Survivor, Uav
from services.db.service import DbService
from services.db.web import STATIC_DIR

XSS_NOTE = '<img src=x onerror="window.__pwned=1"><script>window.__pwned=2</script> & "team 3"'


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    _, sessions = open_db(f"sqlite:///{tmp_path_factory.mktemp('db') / 'console.sqlite'}")
    data = populate(sessions, "m1", 300, 900, seed=8)
    hub = EventHub()
    with serve(create_app(sessions, "m1", AUTH, events=hub, cache_s=0)) as url:
        yield SimpleNamespace(url=url, sessions=sessions, data=data, hub=hub)
        hub.close()  # ends the open streams, so the server can stop


def test_the_console_page_is_offline_with_a_strictpolicy(env):
    r = httpx.get(env.url + "/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    csp = policy(r.headers["content-security-policy"])
    assert csp["default-src"] == ["'none'"] and csp["script-src"] == ["'self'"] and csp["style-src"] == ["'self'"]
    assert csp["connect-src"] == ["'self'"] and csp["frame-ancestors"] == ["'none'"]
    assert "unsafe" not in r.headers["content-security-policy"]
    assert "http://" not in r.text and "https://" not in r.text and " style=" not in r.text
    refs = PageRefs()
    refs.feed(r.text)
    assert not any(s.strip() for s in refs.inline_scripts) and not refs.handlers
    served = set()
    for ref in refs.urls:
        absolute = urljoin(env.url + "/", ref)
        assert urlsplit(absolute).netloc == urlsplit(env.url).netloc, ref
        if ref.startswith("static/"):
            got = httpx.get(absolute)
            assert got.status_code == 200 and got.headers["x-content-type-options"] == "nosniff", ref
            served.add(ref.rsplit("/", 1)[-1])
    assert {"console.js", "console.css"} <= served


def test_the_console_script_never_writes_html_and_keeps_the_token_in_the_tab():
    js = (STATIC_DIR / "console" / "console.js").read_text()
    code = "\n".join(line for line in js.splitlines() if not line.lstrip().startswith("//"))
    for bad in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(", "new Function",
                "localStorage", "setAttribute(\"on", "?token=", "&token="):
        assert bad not in code, bad
    assert "sessionStorage.setItem(KEY, token)" in code and "Authorization: \"Bearer \"" in code


@pytest.mark.parametrize(("token", "name", "role"), [(READER_TOKEN, "team-a", "reader"),
                                                      (RESPONDER_TOKEN, "medic-1", "responder"),
                                                      (ADMIN_TOKEN, "ground", "admin")])
def test_me_tells_the_tokens_name_and_role(env, token, name, role):
    assert httpx.get(env.url + "/me", headers=bearer(token)).json() == {"name": name, "role": role}


def test_me_and_events_need_a_token(env):
    for path in ("/me", "/events"):
        r = httpx.get(env.url + path)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert "Authorization" in r.json()["detail"]


class _Stream:
    """One /events connection, read frame by frame (each read waits for the server, with a timeout)."""

    def __init__(self, url: str, token: str) -> None:
        self._client = httpx.Client(timeout=httpx.Timeout(20.0))
        self._cm = self._client.stream("GET", url + "/events", headers=bearer(token))
        self.response = self._cm.__enter__()
        self._lines: Iterator[str] = self.response.iter_lines()

    def next(self) -> tuple[str, dict]:
        kind, data = "message", ""
        for line in self._lines:
            if line == "" and (data or kind != "message"):
                return kind, json.loads(data or "{}")
            if line.startswith("event: "):
                kind = line[7:]
            elif line.startswith("data: "):
                data += line[6:]
        raise EOFError("the stream ended")

    def close(self) -> None:
        self._cm.__exit__(None, None, None)
        self._client.close()


def test_events_push_alert_changes_and_filter_by_role(env):
    reader, admin = _Stream(env.url, READER_TOKEN), _Stream(env.url, ADMIN_TOKEN)
    try:
        assert reader.response.headers["content-type"].startswith("text/event-stream")
        assert reader.next() == ("hello", {"name": "team-a", "role": "reader"})
        assert admin.next() == ("hello", {"name": "ground", "role": "admin"})
        alert = next(a for a in env.data.alerts if a["state"] == "open")
        r = httpx.post(f"{env.url}/alerts/{alert['id']}/ack", headers=bearer(RESPONDER_TOKEN))
        assert r.status_code == 200
        expected = ("alert", {"id": alert["id"], "mission": "m1", "state": "acknowledged", "by": "medic-1"})
        assert reader.next() == expected and admin.next() == expected
        r = httpx.put(env.url + "/models/console-test", content=b"weights", headers=bearer(ADMIN_TOKEN))
        assert r.status_code == 201
        env.hub.publish("uavs", {"uavs": []})  # a marker every role gets, after the admin-only event
        assert admin.next() == ("model", {"name": "console-test", "version": 1})
        assert admin.next() == ("uavs", {"uavs": []})
        assert reader.next() == ("uavs", {"uavs": []})  # the model event never reached the reader
    finally:
        reader.close()
        admin.close()


def test_closing_the_hub_ends_the_streams_and_refuses_new_ones(tmp_path):
    _, sessions = open_db(f"sqlite:///{tmp_path / 'close.sqlite'}")
    hub = EventHub(max_subscribers=1)
    with serve(create_app(sessions, "m1", AUTH, events=hub)) as url:
        s = _Stream(url, READER_TOKEN)
        try:
            assert s.next()[0] == "hello"
            r = httpx.get(url + "/events", headers=bearer(READER_TOKEN))  # one stream at most here
            assert r.status_code == 503 and "already open" in r.json()["detail"] and r.headers["retry-after"]
            hub.close()
            with pytest.raises(EOFError):
                s.next()
        finally:
            s.close()
        r = httpx.get(url + "/events", headers=bearer(READER_TOKEN))
        assert r.status_code == 503 and "shutting down" in r.json()["detail"]


def test_a_stream_that_falls_behind_is_told_to_resync():
    async def run() -> list:
        hub = EventHub(queue_max=4)
        sub = hub.subscribe(Principal("t", "reader"))
        for i in range(10):
            hub.publish("survivors", {"i": i})
        await asyncio.sleep(0)  # a yield to the loop: the offers were scheduled with call_soon_threadsafe
        got = [sub.queue.get_nowait() for _ in range(sub.queue.qsize())]
        return [sub.dropped, [json.loads(d)["i"] for _, _, d in got]]

    dropped, kept = asyncio.run(run())
    assert dropped == 6 and kept == [6, 7, 8, 9]  # the oldest went; the stream sends resync before the next


def test_the_writer_announces_what_changed_at_most_once_a_second():
    hub = EventHub()
    sent = []
    hub.publish_many = lambda events, role="reader": sent.extend(events)
    hub._subs = {object()}  # someone is listening
    svc = DbService.__new__(DbService)  # only the announcing state, no database or bus
    svc.events, svc.cfg, svc._changed, svc._uav_states, svc._announced_at = hub, SimpleNamespace(announce_s=1.0), \
        set(), {}, 0.0
    svc.ingest, svc._full_at, svc._debris, svc._debris_told, svc._alerts_raised = None, None, None, -1, 0
    states = [codec.UavState(uav_id=2, tick=5, x=1, y=2, z=1), codec.UavState(uav_id=2, tick=7, x=3, y=4, z=2),
              codec.UavState(uav_id=1, tick=6, x=0, y=0, z=1), codec.UavState(uav_id=2, tick=6, x=9, y=9, z=1)]
    batch = [SimpleNamespace(kind="state", msg=s) for s in states] + [SimpleNamespace(kind="cells", msg=None)]
    svc._note_changes(batch)
    svc._announce(now=10.0)
    assert [k for k, _ in sent] == ["coverage", "uavs"]
    got = [(u["uav_id"], u["tick"], u["x"], u["y"], u["z"]) for u in sent[1][1]["uavs"]]
    assert got == [(1, 6, 0, 0, 1), (2, 7, 3, 4, 2)]  # each UAV's latest tick, in id order
    sent.clear()
    for _ in range(5):  # five batches of sightings within the second: nothing yet, then one announcement
        svc._note_changes([SimpleNamespace(kind="sighting", msg=None)])
        svc._announce(now=10.5)
    assert sent == []
    svc._announce(now=11.0)
    assert [k for k, _ in sent] == ["survivors"]  # no alert was raised: the consoles need not refetch alerts
    assert sent[0][1] == {"full": True}  # the first: every console reads every survivor
    sent.clear()
    svc._announce(now=13.0)
    assert sent == []  # nothing changed since
    svc._note_changes([SimpleNamespace(kind="sighting", msg=None)])
    svc._announce(now=14.0)
    assert sent[0] == ("survivors", {"full": False, "changed": {}})  # within 30 s: the changes, pushed
    sent.clear()
    svc._note_changes([SimpleNamespace(kind="sighting", msg=None)])
    svc._announce(now=41.0)
    assert sent[0] == ("survivors", {"full": True})  # 30 s on: all again (priorities are re-scored)


def test_debris_from_the_ticks_is_announced_once_per_tick_inside_the_grid():
    hub = EventHub()
    sent = []
    hub.publish_many = lambda events, role="reader": sent.extend(events)
    hub._subs = {object()}
    svc = DbService.__new__(DbService)
    svc.events, svc.cfg, svc._changed, svc._uav_states, svc._announced_at = hub, SimpleNamespace(announce_s=1.0), \
        set(), {}, 0.0
    svc.ingest, svc._full_at, svc._debris_told, svc._alerts_raised = None, None, -1, 0
    svc.world = SimpleNamespace(size_x=12, size_y=12, size_z=4)
    svc._debris = (7, svc._debris_cells([1, 2, 1, 11, 11, 3, 12, 0, 1, 0, 0, 4, 5, 5]))  # off-grid ones and a stray
    assert svc._debris[1] == [[1, 2, 1], [11, 11, 3]]
    svc._announce(now=10.0)
    assert sent == [("debris", {"tick": 7, "debris": [[1, 2, 1], [11, 11, 3]]})]
    sent.clear()
    svc._announce(now=12.0)
    assert sent == []  # the same tick's debris: told once


def test_the_survivors_a_batch_changed_are_pushed_from_memory(tmp_path):
    from services.db.ingest import Ingestor, MissionInfo, Write

    engine, sessions = open_db(f"sqlite:///{tmp_path / 'db.sqlite'}")
    ing = Ingestor(sessions, MissionInfo("m1", 64, 64))
    svc = DbService.__new__(DbService)
    hub = EventHub()
    sent = []
    hub.publish_many = lambda events, role="reader": sent.extend(events)
    hub._subs = {object()}
    svc.events, svc.cfg, svc._changed, svc._uav_states, svc._announced_at = hub, SimpleNamespace(announce_s=1.0), \
        set(), {}, 0.0
    svc.ingest, svc._full_at, svc._debris, svc._debris_told, svc._alerts_raised = ing, 0.0, None, -1, 0

    def sighting(i: int, x: float, t: float) -> Write:
        return Write("sighting", ("uav", "1"), codec.Sighting(schema=1, write_id=f"w{i}", uav_id=1, tick=int(t),
                     time_s=t, x=x, y=x, confidence=0.9, emotion_scores=[0, 0, 1, 0, 0, 0, 0], track_id=0))

    svc._note_changes([])  # a console listens: the ingester keeps what sightings touch
    ing.apply([sighting(0, 5.0, 1.0), sighting(1, 40.0, 1.0)])
    svc._note_changes([SimpleNamespace(kind="sighting", msg=None)])
    svc._announce(now=10.0)
    pushed = sent[0][1]["changed"]
    with sessions() as s:
        rows = s.execute(select(Survivor.id, Survivor.x, Survivor.last_seen_s, Survivor.emotion, Survivor.sightings)
                         .order_by(Survivor.id)).all()
    assert pushed["id"] == [r.id for r in rows] and pushed["x"] == [r.x for r in rows]
    assert pushed["emotion"] == [r.emotion for r in rows] == ["fear", "fear"]
    assert pushed["last_seen_s"] == [1.0, 1.0] and pushed["sightings"] == [1, 1]
    sent.clear()
    ing.apply([sighting(2, 40.2, 2.0)])  # only the second is seen again: only it is pushed
    svc._note_changes([SimpleNamespace(kind="sighting", msg=None)])
    svc._announce(now=11.0)
    assert sent[0][1]["changed"]["id"] == [rows[1].id] and sent[0][1]["changed"]["sightings"] == [2]
    assert [k for k, _ in sent] == ["survivors"]  # no alert raised: no alerts refetch
    sent.clear()
    ing.apply([sighting(3, 5.0, 75.0)])  # the first, afraid and still for 74 s: an alert is raised
    svc._note_changes([SimpleNamespace(kind="sighting", msg=None)])
    svc._announce(now=12.0)
    assert [k for k, _ in sent] == ["survivors", "alerts"]
    engine.dispose()


# ---------------------------------------------------------------- in a real browser (Debian's Chromium)


def test_the_console_in_chromium_live_updates_roles_and_escaped_notes(env, browser, tmp_path):
    wd, url = browser, env.url
    n = len(env.data.survivors)
    console_login(wd, url, READER_TOKEN)
    assert wd.js("return document.getElementById('who').textContent") == "team-a (reader)"
    wd.wait(f"return document.getElementById('map').dataset.survivors === '{n}'")
    wd.wait("return document.getElementById('live').textContent === 'live'")  # the event stream is open
    assert wd.js("return sessionStorage.getItem('dreus.console.token')") == READER_TOKEN
    assert READER_TOKEN not in wd.js("return location.href") and wd.js("return localStorage.length") == 0
    active = httpx.get(f"{url}/alerts", params={"state": ["open", "acknowledged"]}, headers=bearer(READER_TOKEN))
    wd.wait(f"return document.querySelectorAll('#alerts li').length === {active.json()['total']}")
    assert wd.js("return [...document.querySelectorAll('#alerts button')].every(b => b.disabled)")  # a reader
    assert "responder" in wd.js("return document.getElementById('alert-role').textContent")

    # pushed, no reload: a new survivor and a new UAV appear once the hub says so
    with env.sessions() as s:
        newest = max(x["last_seen_s"] for x in env.data.survivors)  # a survivor just seen: after every other
        s.execute(insert(Survivor), [{**env.data.survivors[0], "id": 99_001, "x": 3.0, "y": 4.0, "priority": 0.99,
                                      "last_seen_s": newest + 10.0}])
        s.execute(insert(Uav), [{"mission": "m1", "uav_id": 42, "tick": 501, "episode": 1, "x": 5, "y": 5, "z": 2,
                                 "status": "flying", "collisions": 0, "reward": 0.0}])
        s.commit()
    uavs_before = map_count(wd, "uavs")
    wd.js("window.__marker = 1")  # gone if the page reloads
    env.hub.publish("survivors")
    env.hub.publish("uavs", {"uavs": [{"uav_id": 42, "tick": 501, "x": 5, "y": 5, "z": 2, "status": "flying"}]})
    wd.wait(f"return document.getElementById('map').dataset.survivors === '{n + 1}'")
    wd.wait(f"return Number(document.getElementById('map').dataset.uavs) === {uavs_before + 1}")
    assert wd.js("return window.__marker") == 1
    order = wd.js("return [...document.querySelectorAll('#survivors tbody tr')].map(r => Number(r.dataset.id))")
    ranked = sorted([*env.data.survivors, {"id": 99_001, "priority": 0.99}], key=lambda s: (-s["priority"], s["id"]))
    assert order == [s["id"] for s in ranked[:100]]  # the most urgent first, the new one among them
    wd.screenshot(tmp_path / "reader.png")

    # a responder acknowledges an open alert with a note that is markup: it shows as text
    wd.click("#logout")
    assert wd.js("return sessionStorage.getItem('dreus.console.token')") is None
    console_login(wd, url, RESPONDER_TOKEN)
    wd.wait("return document.querySelector('#alerts li[data-state=open] button[data-action=ack]:not(:disabled)')")
    alert_id = wd.js("return document.querySelector('#alerts li[data-state=open]').dataset.alert")
    sel = f"#alerts li[data-alert='{alert_id}']"
    wd.type(f"{sel} input", XSS_NOTE)
    wd.click(f"{sel} button[data-action=ack]")
    wd.wait(f"return document.querySelector(\"{sel}\")?.dataset.state === 'acknowledged'")
    assert wd.js(f"return document.querySelector(\"{sel} .alert-note\").textContent") == XSS_NOTE
    assert wd.js(f"return document.querySelectorAll(\"{sel} img, {sel} script, #alerts img\").length") == 0
    assert wd.js("return window.__pwned === undefined")
    stored = httpx.get(f"{url}/alerts", params={"state": "acknowledged", "limit": 500}, headers=bearer(READER_TOKEN))
    assert any(a["id"] == int(alert_id) and a["note"] == XSS_NOTE for a in stored.json()["items"])
    # a survivor's panel: its sightings over time
    wd.click("#survivors tbody tr:nth-child(2)")
    wd.wait("return !document.getElementById('detail').hidden")
    assert re.match(r"#\d+", wd.js("return document.getElementById('d-id').textContent"))
    wd.screenshot(tmp_path / "responder.png")
    assert (tmp_path / "responder.png").read_bytes()[:4] == b"\x89PNG"
