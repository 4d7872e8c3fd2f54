"""The list-response cache: serves lists from memory for a short while, never past authentication."""

from __future__ import annotations

import httpx
import pytest
from db_fixtures import AUTH, READER_TOKEN, RESPONDER_TOKEN, bearer, populate, serve
from sqlalchemy import update

from services.db.api import create_app
from services.db.engine import open_db
from services.db.models import Alert, Survivor


@pytest.fixture
def sessions(tmp_path):
    engine, sessions = open_db(f"sqlite:///{tmp_path / 'db.sqlite'}")
    populate(sessions, "m1", 30, 60, seed=4)
    yield sessions
    engine.dispose()


def bump_priorities(sessions) -> None:
    with sessions.begin() as s:
        s.execute(update(Survivor).values(priority=Survivor.priority / 2))


def test_a_list_is_served_from_memory_until_the_ttl_then_fresh(sessions):
    with serve(create_app(sessions, "m1", AUTH, cache_s=60.0)) as cached, \
            serve(create_app(sessions, "m1", AUTH, cache_s=0.0)) as fresh:
        c = httpx.Client(headers=bearer(READER_TOKEN))
        before = c.get(f"{cached}/survivors").json()
        bump_priorities(sessions)
        assert c.get(f"{cached}/survivors").json() == before  # within the TTL: the same answer
        after = c.get(f"{fresh}/survivors").json()  # no cache: the change shows at once
        assert after != before and after["items"][0]["priority"] == before["items"][0]["priority"] / 2
        one = before["items"][0]["id"]
        assert c.get(f"{cached}/survivors/{one}").json()["priority"] == after["items"][0]["priority"]  # not cached
        text = httpx.get(f"{cached}/metrics").text
        assert "dreus_db_cache_hits 1" in text and "dreus_db_cache_misses" in text


def test_the_cache_never_answers_a_request_without_a_valid_token(sessions):
    with serve(create_app(sessions, "m1", AUTH, cache_s=60.0)) as url:
        assert httpx.get(f"{url}/survivors", headers=bearer(READER_TOKEN)).status_code == 200  # now cached
        assert httpx.get(f"{url}/survivors").status_code == 401
        assert httpx.get(f"{url}/survivors", headers=bearer("not-a-token-at-all-000")).status_code == 401
        assert httpx.get(f"{url}/survivors", headers={"Authorization": "Basic abc"}).status_code == 401


def test_a_successful_write_clears_the_cache(sessions):
    with sessions() as s:
        alert = s.query(Alert).filter(Alert.mission == "m1", Alert.state == "open").first()
    with serve(create_app(sessions, "m1", AUTH, cache_s=60.0)) as url:
        c = httpx.Client(headers=bearer(RESPONDER_TOKEN))
        states = {a["id"]: a["state"] for a in c.get(f"{url}/alerts", params={"limit": 500}).json()["items"]}
        assert states[alert.id] == "open"
        assert c.post(f"{url}/alerts/{alert.id}/ack").status_code == 200
        states = {a["id"]: a["state"] for a in c.get(f"{url}/alerts", params={"limit": 500}).json()["items"]}
        assert states[alert.id] == "acknowledged"  # the responder sees their own change at once
        assert c.post(f"{url}/alerts/999999/ack").status_code == 404  # a failed write clears nothing


def test_identical_requests_in_flight_are_answered_by_one_query(tmp_path):
    """Fifty consoles told of a change at once: the export runs once, the others wait for its answer."""
    import threading

    engine, big = open_db(f"sqlite:///{tmp_path / 'big.sqlite'}")
    populate(big, "m1", 4000, 0, seed=5)  # an export that takes a while to make
    try:
        with serve(create_app(big, "m1", AUTH, cache_s=60.0)) as url:
            start, bodies = threading.Barrier(20), []

            def fetch() -> None:
                with httpx.Client(headers=bearer(READER_TOKEN), timeout=60) as c:
                    start.wait()
                    bodies.append(c.get(f"{url}/survivors", params={"format": "geojson"}).content)

            threads = [threading.Thread(target=fetch) for _ in range(20)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(60)
            stats = {ln.split()[0]: float(ln.split()[1]) for ln in httpx.get(f"{url}/metrics").text.splitlines()
                     if ln.startswith("dreus_db_cache_")}
    finally:
        engine.dispose()
    assert len(bodies) == 20 and len(set(bodies)) == 1 and bodies[0].count(b'"Feature"') == 4000
    assert stats["dreus_db_cache_misses"] == 1  # one query; the rest joined it or hit what it left
    assert stats["dreus_db_cache_joined"] >= 1 and stats["dreus_db_cache_joined"] + stats["dreus_db_cache_hits"] == 19
