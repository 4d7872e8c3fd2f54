"""The rescue console on a real mission: `dreus up --perception sim` (router, database, aggregator, UAVs,
env with simulated sightings) watched in headless Chromium, as the issue's browser test describes.

Nothing is seeded: survivors, UAVs and alerts come from the swarm over the bus. A responder logs in,
sees survivors and UAVs appear and grow without a reload (pushed on /events), acknowledges a real
alert with a note that is markup (shown as text); a reader finds the buttons disabled. Readiness is
waited on (the launcher's database line, /readyz, what the page shows), never slept for.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator

import httpx
import pytest
from browser import console_login, map_count
from conftest import wait_for
from db_fixtures import READER_TOKEN, RESPONDER_TOKEN, bearer

from services.env.config import load_scenario

PY = [sys.executable, "-m", "services.cli"]
NOTE = '<img src=x onerror="window.__pwned=1"><b>team 2</b> & on site'


@pytest.fixture
def mission(tmp_path) -> Iterator[str]:
    """A live mission on the small preset; yields the database's URL once it is ready."""
    env = {**os.environ, "DREUS_DB_TOKENS": f"team-a:reader:{READER_TOKEN},medic-1:responder:{RESPONDER_TOKEN}"}
    proc = subprocess.Popen([*PY, "up", "--scenario", "small", "--episodes", "1000", "--perception", "sim",
                             "--out", str(tmp_path / "up")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env)
    lines: list[str] = []
    found = threading.Event()

    def read() -> None:  # the launcher's output, drained so that it never blocks on a full pipe
        for line in proc.stdout:
            lines.append(line)
            if re.search(r"swarm database: http://127\.0\.0\.1:\d+", line):
                found.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        assert found.wait(120), f"no database line from dreus up: {''.join(lines)[-2000:]}"
        url = re.search(r"http://127\.0\.0\.1:\d+", next(ln for ln in lines if "swarm database" in ln)).group(0)
        assert wait_for(lambda: httpx.get(f"{url}/readyz").status_code == 200, 60)
        yield url
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.timeout(400)
def test_the_console_follows_a_live_mission_acks_a_real_alert_and_a_reader_cannot(mission, browser, tmp_path):
    wd, url = browser, mission
    console_login(wd, url, RESPONDER_TOKEN)
    assert wd.js("return document.getElementById('who').textContent") == "medic-1 (responder)"
    wd.wait("return document.getElementById('live').textContent === 'live'")
    wd.js("window.__marker = 1")  # gone if the page reloads
    wd.wait("return Number(document.getElementById('map').dataset.uavs) === 10", 90)  # the small preset's swarm
    debris = load_scenario("small").debris
    wd.wait(f"return Number(document.getElementById('map').dataset.debris) === {debris}", 90)  # its moving debris
    wd.wait("return Number(document.getElementById('map').dataset.survivors) > 0", 90)
    first = map_count(wd, "survivors")
    wd.wait(f"return Number(document.getElementById('map').dataset.survivors) > {first}", 90)  # pushed, no reload
    assert wd.js("return window.__marker") == 1

    # a real alert (raised by the database from the swarm's sightings), acknowledged with a note that is markup
    wd.wait("return document.querySelector('#alerts li[data-state=open] button[data-action=ack]:not(:disabled)')", 120)
    alert_id = wd.js("return document.querySelector('#alerts li[data-state=open]').dataset.alert")
    sel = f"#alerts li[data-alert='{alert_id}']"
    wd.type(f"{sel} input", NOTE)
    wd.click(f"{sel} button[data-action=ack]")
    wd.wait(f"return document.querySelector(\"{sel}\")?.dataset.state === 'acknowledged'")
    assert wd.js(f"return document.querySelector(\"{sel} .alert-note\").textContent") == NOTE
    assert wd.js("return document.querySelectorAll('#alerts img, #alerts b').length") == 0
    assert wd.js("return window.__pwned === undefined")
    stored = httpx.get(f"{url}/alerts", params={"state": "acknowledged", "limit": 500}, headers=bearer(READER_TOKEN))
    assert any(a["id"] == int(alert_id) and a["note"] == NOTE and a["acknowledged_by"] == "medic-1"
               for a in stored.json()["items"])
    wd.screenshot(tmp_path / "responder-live.png")
    assert (tmp_path / "responder-live.png").read_bytes()[:4] == b"\x89PNG"

    # a reader sees the same mission and cannot act on alerts
    wd.click("#logout")
    console_login(wd, url, READER_TOKEN)
    wd.wait("return document.querySelectorAll('#alerts li').length > 0", 60)
    assert wd.js("return [...document.querySelectorAll('#alerts button')].every(b => b.disabled)")
    wd.wait("return Number(document.getElementById('map').dataset.survivors) > 0")
    wd.screenshot(tmp_path / "reader-live.png")
