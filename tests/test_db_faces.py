"""A survivor's face thumbnail: from a sighting on the bus into the database, served to the roles that may see faces,
shown in the console's survivor panel (real SQLite files, real uvicorn, a real `dreus db serve` on a real router,
Debian's Chromium). Faces are cut from Ultralytics' zidane.jpg, an installed package's photo, by the perception's
own thumbnail function."""

from __future__ import annotations

import importlib.util
from datetime import UTC, datetime, timedelta
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from browser import console_login, policy
from conftest import subscribed, wait_for
from db_fixtures import ADMIN_TOKEN, AUTH, READER_TOKEN, RESPONDER_TOKEN, bearer, serve
from sqlalchemy import func, select, update
from test_db_service import client, committed, metrics, start_db, stop

from services.common import codec
from services.db.api import create_app
from services.db.engine import open_db
from services.db.ingest import Ingestor, MissionInfo, Write
from services.db.models import Sighting, SurvivorFace
from services.db.retention import purge_faces
from services.perception.thumbnail import face_jpeg

ASSETS = Path(importlib.util.find_spec("ultralytics").submodule_search_locations[0]) / "assets"
#: Zidane's and Ancelotti's faces in zidane.jpg (xyxy px, as the Haar cascade finds them)
FACES = ((916, 108, 1067, 259), (532, 13, 631, 112))


@pytest.fixture(scope="module")
def jpegs() -> list[bytes]:
    image = cv2.imread(str(ASSETS / "zidane.jpg"))
    out = [face_jpeg(image, box) for box in FACES]
    assert all(out)
    return out


def sighting(i: int, t: float, face: bytes = b"", track: int = 0, x: float = 5.0, uav: int = 1) -> codec.Sighting:
    return codec.Sighting(schema=1, write_id=f"w{i}", uav_id=uav, tick=int(t), time_s=t, x=x, y=x, confidence=0.9,
                          track_id=track, face_jpeg=face)


def oversized_jpeg(face: bytes) -> bytes:
    """A whole, valid JPEG past the 16 KiB cap: the thumbnail with comment segments (COM) after its SOI."""
    com = b"\xff\xfe" + (65535).to_bytes(2, "big") + b"x" * 65533
    return face[:2] + com + face[2:]


def test_a_thumbnail_is_a_small_jpeg_and_a_sighting_without_one_is_as_before(jpegs):
    for data in jpegs:
        w, h = codec.jpeg_size(data)
        assert max(w, h) == 64 and len(data) <= codec.FACE_JPEG_MAX_BYTES and codec.face_jpeg_problem(data) is None
        assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (h, w, 3)
    plain = sighting(0, 1.0)
    assert plain.SerializeToString() == codec.Sighting(schema=1, write_id="w0", uav_id=1, tick=1, time_s=1.0, x=5.0,
                                                       y=5.0, confidence=0.9).SerializeToString()  # field 12 absent
    assert codec.decode(codec.encode(plain), codec.Sighting).face_jpeg == b""  # an older sender's sighting
    big = oversized_jpeg(jpegs[0])
    assert codec.jpeg_size(big) == codec.jpeg_size(jpegs[0])  # well formed, only too large
    assert codec.face_jpeg_problem(big).startswith("too_large:")
    for bad in (jpegs[0][:-7], jpegs[0][:300], b"\xff\xd8\xff\xe0 not a jpeg", b"GIF89a"):
        assert codec.face_jpeg_problem(bad).startswith("malformed:"), bad[:12]
    # a bad thumbnail is no reason to refuse the sighting: the codec lets it through, the receivers drop it alone
    assert codec.decode(codec.encode(sighting(1, 1.0, face=b"junk")), codec.Sighting).face_jpeg == b"junk"


def test_the_database_keeps_the_latest_face_of_each_survivor(tmp_path, jpegs):
    engine, sessions = open_db(f"sqlite:///{tmp_path / 'db.sqlite'}")
    ing = Ingestor(sessions, MissionInfo("m1", 64, 64))
    a, b = jpegs
    ing.apply([Write("sighting", ("uav", "1"), sighting(0, 10.0, a, track=3)),
               Write("sighting", ("uav", "1"), sighting(1, 12.0, b, track=3)),  # later in world time: kept
               Write("sighting", ("uav", "1"), sighting(2, 11.0, a, track=3)),  # earlier, arriving last: not kept
               Write("sighting", ("uav", "2"), sighting(3, 10.0, a, track=1, x=40.0, uav=2))])  # another survivor
    ing.apply([Write("sighting", ("uav", "1"), sighting(4, 5.0, a, track=3))])  # an old one, late: not kept
    with sessions() as s:
        rows = s.execute(select(SurvivorFace.survivor_id, SurvivorFace.time_s, SurvivorFace.write_id, SurvivorFace.jpeg)
                         .order_by(SurvivorFace.survivor_id)).all()
        assert s.scalar(select(func.count()).select_from(Sighting)) == 5
    assert [(r.time_s, r.write_id, r.jpeg) for r in rows] == [(12.0, "w1", b), (10.0, "w3", a)]  # one per survivor
    ing.apply([Write("sighting", ("uav", "1"), sighting(5, 20.0, a, track=3))])
    with sessions() as s:
        assert s.get(SurvivorFace, rows[0].survivor_id).jpeg == a and s.scalar(
            select(func.count()).select_from(SurvivorFace)) == 2
    ing.load()  # a restart keeps them (the database is the truth)
    engine.dispose()


@pytest.fixture(scope="module")
def served(tmp_path_factory, jpegs):
    """A real uvicorn over a SQLite file fed through the ingester: survivor 1 seen with a face, 2 without."""
    engine, sessions = open_db(f"sqlite:///{tmp_path_factory.mktemp('faces') / 'db.sqlite'}")
    ing = Ingestor(sessions, MissionInfo("m1", 20, 15))
    ing.apply([Write("sighting", ("perception", "0"), sighting(0, 30.0, jpegs[0], track=4, x=3.0, uav=7)),
               Write("sighting", ("perception", "0"), sighting(1, 31.0, track=5, x=12.0))])
    with sessions() as s:
        ids = s.execute(select(Sighting.survivor_id).order_by(Sighting.write_id)).scalars().all()
    assert len(set(ids)) == 2
    with serve(create_app(sessions, "m1", AUTH, cache_s=0)) as url:
        yield url, ids[0], ids[1]
    engine.dispose()


def test_the_face_route_serves_the_jpeg_to_responders_and_admins_only(served, jpegs):
    url, with_face, faceless = served
    for token in (RESPONDER_TOKEN, ADMIN_TOKEN):
        r = httpx.get(f"{url}/survivors/{with_face}/face", headers=bearer(token))
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg" and r.content == jpegs[0]
        assert r.headers["cache-control"] == "no-store" and r.headers["x-content-type-options"] == "nosniff"
        assert float(r.headers["x-face-time-s"]) == 30.0 and r.headers["x-face-uav"] == "7"
    r = httpx.get(f"{url}/survivors/{with_face}/face", headers=bearer(READER_TOKEN))
    assert r.status_code == 403 and "personal data" in r.json()["detail"] and "'reader'" in r.json()["detail"]
    r = httpx.get(f"{url}/survivors/999999/face", headers=bearer(READER_TOKEN))
    assert r.status_code == 403  # a reader learns nothing, not even whether the survivor exists
    r = httpx.get(f"{url}/survivors/{with_face}/face")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    r = httpx.get(f"{url}/survivors/999999/face", headers=bearer(RESPONDER_TOKEN))
    assert r.status_code == 404 and "no survivor 999999" in r.json()["detail"]
    r = httpx.get(f"{url}/survivors/{with_face}/face", params={"mission": "other"}, headers=bearer(RESPONDER_TOKEN))
    assert r.status_code == 404
    r = httpx.get(f"{url}/survivors/{faceless}/face", headers=bearer(RESPONDER_TOKEN))
    assert r.status_code == 404 and "no face seen" in r.json()["detail"]
    for bad in ("0", "abc", str(2**63)):
        assert httpx.get(f"{url}/survivors/{bad}/face", headers=bearer(RESPONDER_TOKEN)).status_code == 422
    # a survivor's JSON never carries the face
    assert "jpeg" not in httpx.get(f"{url}/survivors/{with_face}", headers=bearer(ADMIN_TOKEN)).text


def test_the_face_route_is_in_the_openapi_document_with_the_bearer_scheme(served):
    url, _, _ = served
    op = httpx.get(f"{url}/openapi.json").json()["paths"]["/survivors/{survivor_id}/face"]["get"]
    assert op["security"] == [{"HTTPBearer": []}]
    assert set(op["responses"]["200"]["content"]) == {"image/jpeg"}
    assert {"401", "403", "404", "422", "503"} <= set(op["responses"])


def test_a_bad_face_on_the_bus_is_dropped_and_counted_and_its_sighting_stored(router, tmp_path, jpegs):
    """Through a real router into a real `dreus db serve`: a truncated and an oversized thumbnail are dropped and
    counted on /metrics, the sightings they came with are stored (and acked), the good one is served."""
    tokens = {"DREUS_DB_TOKENS": f"ops:admin:{ADMIN_TOKEN},medic:responder:{RESPONDER_TOKEN}"}
    db, url = start_db(router, "mf", tmp_path / "db.sqlite", tmp_path / "db.log", env=tokens)
    try:
        with client(router, "mf") as bus:
            key = bus.keys.sightings("perception", 0)
            acks: list[str] = []
            bus.subscribe(bus.keys.acks("perception", 0), codec.Ack, lambda k, m: acks.extend(m.write_ids))
            assert subscribed(bus.session, key)
            sent = [("good", jpegs[0], 1.0), ("cut", jpegs[1][:-40], 5.0), ("huge", oversized_jpeg(jpegs[1]), 9.0)]
            for i, (name, data, x) in enumerate(sent):
                bus.publish(key, codec.Sighting(write_id=name, uav_id=0, tick=1 + i, time_s=1.0 + i, x=x, y=x,
                                                confidence=0.8, track_id=0, face_jpeg=data))
            assert wait_for(lambda: {"good", "cut", "huge"} <= set(acks), timeout=20)
        assert sorted(committed(tmp_path / "db.sqlite")) == ["cut", "good", "huge"]
        seen = metrics(url)
        assert seen.get("dreus_db_rejected_face_crop_malformed") == 1
        assert seen.get("dreus_db_rejected_face_crop_too_large") == 1 and seen.get("dreus_db_faces_stored") == 1
        auth = bearer(RESPONDER_TOKEN)
        survivors = httpx.get(f"{url}/survivors", params={"sort": "id"}, headers=auth).json()["items"]
        faces = {s["id"]: httpx.get(f"{url}/survivors/{s['id']}/face", headers=auth) for s in survivors}
        assert sorted(r.status_code for r in faces.values()) == [200, 404, 404]
        assert next(r for r in faces.values() if r.status_code == 200).content == jpegs[0]
        assert "dropped a sighting's face thumbnail" in (tmp_path / "db.log").read_text()
        assert db.poll() is None
    finally:
        stop(db)
    assert db.returncode == 0


# ---------------------------------------------------------------- retention: faces are personal data


def test_the_retention_rule_deletes_the_faces_stored_before_the_cutoff_and_keeps_the_rest(tmp_path, jpegs):
    engine, sessions = open_db(f"sqlite:///{tmp_path / 'db.sqlite'}")
    ing = Ingestor(sessions, MissionInfo("m1", 64, 64))
    ing.apply([Write("sighting", ("uav", "1"), sighting(0, 10.0, jpegs[0], track=3)),
               Write("sighting", ("uav", "2"), sighting(1, 10.0, jpegs[1], track=1, x=40.0, uav=2))])
    with sessions() as s:
        old, new = s.execute(select(SurvivorFace.survivor_id).order_by(SurvivorFace.survivor_id)).scalars().all()
        stored = s.get(SurvivorFace, new).updated_at
        s.execute(update(SurvivorFace).where(SurvivorFace.survivor_id == old)
                  .values(updated_at=datetime.now(UTC) - timedelta(hours=2)))
        s.commit()
    assert purge_faces(sessions, 3 * 3600) == 0  # both younger than three hours
    assert purge_faces(sessions, 3600) == 1  # the one stored two hours ago
    with sessions() as s:
        assert s.scalars(select(SurvivorFace.survivor_id)).all() == [new]
        assert s.scalar(select(func.count()).select_from(Sighting)) == 2  # the sightings stay
    later = (stored if stored.tzinfo else stored.replace(tzinfo=UTC)) + timedelta(seconds=61)
    assert purge_faces(sessions, 60, now=later) == 1  # the other one, a minute after it was stored
    ing.apply([Write("sighting", ("uav", "1"), sighting(2, 20.0, jpegs[0], track=3))])  # seen again with a face
    with sessions() as s:
        assert s.get(SurvivorFace, old).write_id == "w2"  # stored afresh
    engine.dispose()


def test_an_admin_deletes_a_face_now_and_nobody_else_may(tmp_path, jpegs):
    engine, sessions = open_db(f"sqlite:///{tmp_path / 'db.sqlite'}")
    Ingestor(sessions, MissionInfo("m1", 20, 15)).apply(
        [Write("sighting", ("perception", "0"), sighting(0, 30.0, jpegs[0], track=4, x=3.0))])
    with sessions() as s:
        sid = s.scalar(select(Sighting.survivor_id))
    with serve(create_app(sessions, "m1", AUTH, cache_s=0)) as url:
        for token in (READER_TOKEN, RESPONDER_TOKEN):
            r = httpx.delete(f"{url}/survivors/{sid}/face", headers=bearer(token))
            assert r.status_code == 403 and "'admin'" in r.json()["detail"]
        assert httpx.get(f"{url}/survivors/{sid}/face", headers=bearer(RESPONDER_TOKEN)).status_code == 200
        r = httpx.delete(f"{url}/survivors/{sid}/face", headers=bearer(ADMIN_TOKEN))
        assert r.status_code == 204 and not r.content
        r = httpx.get(f"{url}/survivors/{sid}/face", headers=bearer(RESPONDER_TOKEN))
        assert r.status_code == 404 and "no face seen" in r.json()["detail"]
        r = httpx.delete(f"{url}/survivors/{sid}/face", headers=bearer(ADMIN_TOKEN))
        assert r.status_code == 404 and "no face stored" in r.json()["detail"]
        assert httpx.delete(f"{url}/survivors/999999/face", headers=bearer(ADMIN_TOKEN)).status_code == 404
        assert httpx.delete(f"{url}/survivors/abc/face", headers=bearer(ADMIN_TOKEN)).status_code == 422
        assert httpx.get(f"{url}/survivors/{sid}", headers=bearer(READER_TOKEN)).status_code == 200  # still there
    engine.dispose()


def test_db_serve_deletes_faces_past_their_retention_and_counts_them(router, tmp_path, jpegs):
    """A real `dreus db serve --face-retention-s 1` on a real router: the face is stored, then deleted by the
    writer's retention check, counted on /metrics and logged; the sighting stays."""
    tokens = {"DREUS_DB_TOKENS": f"medic:responder:{RESPONDER_TOKEN}"}
    db, url = start_db(router, "mr", tmp_path / "db.sqlite", tmp_path / "db.log", "--face-retention-s", "1",
                       "--refresh-s", "0.2", env=tokens)
    try:
        with client(router, "mr") as bus:
            key = bus.keys.sightings("perception", 0)
            assert subscribed(bus.session, key)
            bus.publish(key, codec.Sighting(write_id="f1", uav_id=0, tick=1, time_s=1.0, x=2.0, y=2.0,
                                            confidence=0.8, track_id=0, face_jpeg=jpegs[0]))
            assert wait_for(lambda: committed(tmp_path / "db.sqlite") == ["f1"], timeout=20)
        auth = bearer(RESPONDER_TOKEN)
        sid = httpx.get(f"{url}/survivors", headers=auth).json()["items"][0]["id"]
        assert wait_for(lambda: metrics(url).get("dreus_db_faces_purged") == 1, timeout=30), metrics(url)
        assert metrics(url).get("dreus_db_faces_stored") == 1
        assert httpx.get(f"{url}/survivors/{sid}/face", headers=auth).status_code == 404
        assert committed(tmp_path / "db.sqlite") == ["f1"]
        assert "deleted face thumbnails past their retention" in (tmp_path / "db.log").read_text()
        assert db.poll() is None
    finally:
        stop(db)
    assert db.returncode == 0


# ---------------------------------------------------------------- in a real browser (Debian's Chromium)


def test_the_console_shows_the_face_to_a_responder_and_hides_it_from_a_reader(served, browser, tmp_path):
    url, with_face, faceless = served
    csp = policy(httpx.get(url + "/").headers["content-security-policy"])
    assert csp["img-src"] == ["'self'", "data:", "blob:"] and csp["script-src"] == ["'self'"]
    wd = browser
    console_login(wd, url, RESPONDER_TOKEN)
    row = "#survivors tbody tr[data-id='{}']"
    wd.wait(f"return document.querySelector(\"{row.format(with_face)}\")")
    wd.click(row.format(with_face))
    wd.wait("return document.getElementById('d-face-box').dataset.face === 'shown'")
    width = wd.wait("const i = document.getElementById('d-face'); return i.complete && i.naturalWidth")
    assert width == 64 and wd.js("return document.getElementById('d-face').src").startswith("blob:")
    assert wd.js("return document.getElementById('d-face').hidden") is False
    assert "UAV 7" in wd.js("return document.getElementById('d-face-note').textContent")
    wd.screenshot(tmp_path / "face-responder.png")
    wd.click(row.format(faceless))
    wd.wait("return document.getElementById('d-face-box').dataset.face === 'none'")
    assert wd.js("return document.getElementById('d-face-note').textContent") == "no face seen"
    assert wd.js("return document.getElementById('d-face').hidden") is True
    logs = wd._s("POST", "/se/log", {"type": "browser"})
    assert not [e for e in logs if "Content Security Policy" in e.get("message", "")], logs

    wd.click("#logout")
    console_login(wd, url, READER_TOKEN)
    wd.wait(f"return document.querySelector(\"{row.format(with_face)}\")")
    wd.click(row.format(with_face))
    wd.wait("return document.getElementById('d-face-box').dataset.face === 'hidden'")
    assert wd.js("return document.getElementById('d-face-note').textContent") == "faces hidden for your role"
    assert wd.js("return document.getElementById('d-face').hidden && !document.getElementById('d-face').src")

