"""The database's REST contract, against a real uvicorn and a real SQLite file."""

from __future__ import annotations

import hashlib
import json
import os
import socket
from dataclasses import dataclass

import httpx
import numpy as np
import pytest
from db_fixtures import ADMIN_TOKEN, AUTH, READER_TOKEN, RESPONDER_TOKEN, Populated, bearer, populate, serve
from sqlalchemy import insert
from sqlalchemy.orm import sessionmaker

from services.db.api import create_app
from services.db.coverage import coverage_png, covered_mask, reward_map
from services.db.engine import open_db
from services.db.metrics import Metrics, sanitize
from services.db.models import SEVERITIES, Cell, Mission

PNG = b"\x89PNG\r\n\x1a\n"


@dataclass
class Env:
    url: str
    client: httpx.Client
    sessions: sessionmaker
    m1: Populated
    m2: Populated
    ops: Populated
    readiness: dict


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    _, sessions = open_db(f"sqlite:///{tmp_path_factory.mktemp('db') / 'api.sqlite'}")
    m1 = populate(sessions, "m1", 5000, 100_000, seed=1)
    m2 = populate(sessions, "m2", 60, 400, seed=2)
    ops = populate(sessions, "ops", 40, 80, seed=3)  # the only mission that tests write to
    readiness = {"ok": True, "reason": ""}
    app = create_app(sessions, "m1", AUTH, stats=lambda: {"ingest.batches": 7, "queue depth": 3},
                     ready=lambda: (readiness["ok"], readiness["reason"]))
    with serve(app) as url, httpx.Client(base_url=url, headers=bearer(READER_TOKEN), timeout=30) as client:
        yield Env(url, client, sessions, m1, m2, ops, readiness)


def all_pages(client: httpx.Client, path: str, params: dict, limit: int = 500) -> tuple[list[dict], int]:
    items, offset, total = [], 0, None
    while total is None or offset < total:
        r = client.get(path, params={**params, "limit": limit, "offset": offset})
        assert r.status_code == 200, r.text
        page = r.json()
        assert page["limit"] == limit and page["offset"] == offset
        assert r.headers["X-Total-Count"] == str(page["total"])
        total = page["total"] if total is None else total
        assert page["total"] == total
        items += page["items"]
        offset += limit
    return items, total


def in_bbox(s: dict, x0: float, y0: float, x1: float, y1: float) -> bool:
    return x0 <= s["x"] <= x1 and y0 <= s["y"] <= y1


FILTERS = [
    ({"min_priority": 0.8}, lambda s: s["priority"] >= 0.8),
    ({"emotion": ["fear", "sad"]}, lambda s: s["emotion"] in ("fear", "sad")),
    ({"emotion": "unknown"}, lambda s: s["emotion"] == "unknown"),
    ({"status": ["located", "responding"]}, lambda s: s["status"] in ("located", "responding")),
    ({"bbox": "2,3,9.5,8"}, lambda s: in_bbox(s, 2, 3, 9.5, 8)),
    ({"since": 350}, lambda s: s["last_seen_s"] >= 350),
    ({"min_priority": 0.3, "emotion": ["happy", "angry"], "status": "alerted", "bbox": "0,0,12,14", "since": 100},
     lambda s: s["priority"] >= 0.3 and s["emotion"] in ("happy", "angry") and s["status"] == "alerted"
     and in_bbox(s, 0, 0, 12, 14) and s["last_seen_s"] >= 100),
]


@pytest.mark.parametrize(("params", "keep"), FILTERS, ids=[json.dumps(p) for p, _ in FILTERS])
def test_filters_return_exactly_the_matching_survivors(env, params, keep):
    items, total = all_pages(env.client, "/survivors", params)
    expected = {s["id"] for s in env.m1.survivors if keep(s)}
    assert 0 < len(expected) < len(env.m1.survivors)  # the filter really filters
    assert [s["id"] for s in items if not keep(s)] == []
    assert {s["id"] for s in items} == expected and total == len(expected) == len(items)


SORTS = {"priority": "priority", "last_seen": "last_seen_s", "first_seen": "first_seen_s", "id": "id"}


@pytest.mark.parametrize("sort", [*SORTS, *(f"-{k}" for k in SORTS)])
def test_sort_orders_with_ties_broken_by_id(env, sort):
    items, _ = all_pages(env.client, "/survivors", {"mission": "m2", "sort": sort}, limit=500)
    key = SORTS[sort.lstrip("-")]
    sign = -1 if sort.startswith("-") else 1
    expected = sorted(env.m2.survivors, key=lambda s: (sign * s[key], s["id"]))
    assert [s["id"] for s in items] == [s["id"] for s in expected]


def test_default_sort_is_priority_descending_and_ties_exist(env):
    r = env.client.get("/survivors", params={"limit": 500})
    prio = [(s["priority"], s["id"]) for s in r.json()["items"]]
    assert prio == sorted(prio, key=lambda p: (-p[0], p[1]))
    assert len({p for p, _ in prio}) < len(prio)  # ties were there to break


def test_pages_are_disjoint_and_cover_everything(env):
    seen: list[int] = []
    for offset in range(0, 70, 7):
        page = env.client.get("/survivors", params={"mission": "m2", "limit": 7, "offset": offset}).json()
        assert page["total"] == len(env.m2.survivors)
        seen += [s["id"] for s in page["items"]]
    assert len(seen) == len(set(seen)) == len(env.m2.survivors)
    assert set(seen) == {s["id"] for s in env.m2.survivors}
    past = env.client.get("/survivors", params={"mission": "m2", "offset": 1000}).json()
    assert past["items"] == [] and past["total"] == len(env.m2.survivors)


@pytest.mark.parametrize("params", [
    {"emotion": "joy"}, {"status": "lost"}, {"min_priority": 1.5}, {"min_priority": -0.1}, {"limit": 0},
    {"limit": 501}, {"offset": -1}, {"sort": "name"}, {"bbox": "1,2,3"}, {"bbox": "a,b,c,d"}, {"bbox": ""},
    {"bbox": "0,0,inf,3"}, {"bbox": "0,0,1e999,3"}, {"bbox": "0,0,nan,3"}, {"since": "nan"}])
def test_bad_survivor_queries_are_422_with_a_reason(env, params):
    r = env.client.get("/survivors", params=params)
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert detail and (isinstance(detail, list) or "bbox" in detail)


def test_a_bbox_is_two_opposite_corners_in_any_order(env):
    want = all_pages(env.client, "/survivors", {"bbox": "2,3,9.5,8"})[0]
    for corners in ("9.5,8,2,3", "2,8,9.5,3", " 9.5 , 3 , 2 , 8 "):
        assert all_pages(env.client, "/survivors", {"bbox": corners})[0] == want


def test_survivor_detail_and_mission_scoping(env):
    want = env.m1.survivors[17]
    got = env.client.get(f"/survivors/{want['id']}").json()
    for k in ("priority", "emotion", "status", "x", "y", "last_seen_s", "emotion_scores"):
        assert got[k] == want[k]
    assert got["has_encoding"] is want["has_encoding"] and got["encoding"] is None
    other = env.m2.survivors[0]["id"]
    r = env.client.get(f"/survivors/{other}")
    assert r.status_code == 404 and str(other) in r.json()["detail"]
    assert env.client.get(f"/survivors/{other}", params={"mission": "m2"}).status_code == 200
    assert env.client.get("/survivors/99999999").status_code == 404


def test_a_survivors_detail_says_what_its_priority_is_made_of(env):
    """The four weighted terms, recomputed by hand from the seeded row, the mission's clock and its severe
    buildings (the console's survivor panel shows them)."""
    import numpy as np

    from services.common.codec import EMOTIONS
    from services.db.priority import DISTRESS, PriorityConfig

    cfg, m1 = PriorityConfig(), env.m1
    now = m1.mission["last_time_s"]
    severe = [(b["x"], b["y"]) for b in m1.buildings if b["severity"] == "severe"]
    for want in (m1.survivors[3], m1.survivors[17], next(s for s in m1.survivors if s["emotion_scores"] is None)):
        t = env.client.get(f"/survivors/{want['id']}").json()["priority_terms"]
        e = np.asarray(want["emotion_scores"] or [0.0] * 7)
        distress = float(e @ [DISTRESS[k] for k in EMOTIONS] / e.sum()) if e.sum() else DISTRESS["neutral"]
        d = min((np.hypot(want["x"] - x, want["y"] - y) for x, y in severe), default=np.inf)
        still = want["last_seen_s"] - want["first_seen_s"] >= cfg.immobile_after_s and want["max_disp"] <= 1.0
        assert t["distress"] == pytest.approx(cfg.w_emotion * distress, abs=1e-4)
        assert t["unseen"] == pytest.approx(cfg.w_stale * (1 - np.exp(-(now - want["last_seen_s"]) / 300.0)), abs=1e-4)
        assert t["immobile"] == (cfg.w_immobile if still else 0.0)
        assert t["near_severe"] == pytest.approx(cfg.w_damage * np.exp(-d / 5.0), abs=1e-4)
    assert "priority_terms" not in env.client.get("/survivors", params={"limit": 1}).json()["items"][0]


def test_sightings_are_paged_oldest_first(env):
    counts: dict[int, int] = {}
    for s in env.m1.sightings:
        counts[s["survivor_id"]] = counts.get(s["survivor_id"], 0) + 1
    sid = max(counts, key=counts.get)
    items, total = all_pages(env.client, f"/survivors/{sid}/sightings", {}, limit=6)
    want = sorted((s for s in env.m1.sightings if s["survivor_id"] == sid), key=lambda s: (s["time_s"], s["write_id"]))
    assert total == counts[sid] > 6
    assert [s["write_id"] for s in items] == [s["write_id"] for s in want]
    assert env.client.get("/survivors/99999999/sightings").status_code == 404


def test_reward_map_follows_the_world_rule():
    # never covered: initial + steps since the episode started; covered: steps since last covered
    r = reward_map(3, 2, np.array([0 * 2 + 1, 2 * 2 + 0]), np.array([20, 25]), now_tick=25, episode_start_tick=10,
                   initial=10.0)
    assert r.dtype == np.float32 and r.shape == (3, 2)
    assert r.tolist() == [[25.0, 5.0], [25.0, 25.0], [0.0, 25.0]]
    start = reward_map(2, 2, np.array([], dtype=np.int64), np.array([]), 7, 7, 10.0)
    assert (start == 10.0).all()
    assert reward_map(1, 1, np.array([0]), np.array([9]), 5, 0, 10.0)[0, 0] == 0.0  # clock behind: clipped
    assert covered_mask(3, 2, np.array([1, 4])).tolist() == [[False, True], [False, False], [True, False]]
    with pytest.raises(ValueError):
        reward_map(2, 2, np.array([4]), np.array([1]), 5, 0, 10.0)
    assert coverage_png(r, covered_mask(3, 2, np.array([1])), "t").startswith(PNG)


def test_coverage_json_against_a_hand_made_grid(env):
    with env.sessions() as s:
        s.execute(insert(Mission), [{"id": "cov", "size_x": 4, "size_y": 3, "last_tick": 20, "last_episode": 1,
                                     "initial_cell_reward": 10.0}])
        s.execute(insert(Cell), [
            {"mission": "cov", "episode": 1, "cell": 1 * 3 + 2, "first_tick": 12, "last_tick": 18},
            {"mission": "cov", "episode": 1, "cell": 0, "first_tick": 10, "last_tick": 10},
            {"mission": "cov", "episode": 0, "cell": 11, "first_tick": 0, "last_tick": 5}])
        s.commit()
    c = env.client.get("/coverage", params={"mission": "cov"}).json()
    assert (c["episode"], c["tick"], c["size_x"], c["size_y"]) == (1, 20, 4, 3)
    assert (c["covered"], c["cells_total"], c["coverage_pct"]) == (2, 12, round(100 * 2 / 12, 2))
    expected = [[20.0] * 3 for _ in range(4)]  # uncovered: 10 + (20 - 10)
    expected[1][2], expected[0][0] = 2.0, 10.0  # covered: 20 - last_tick
    assert c["map"] == expected
    past = env.client.get("/coverage", params={"mission": "cov", "episode": 0}).json()
    assert past["tick"] == 5 and past["map"][3][2] == 0.0 and past["map"][0][0] == 10.0 + 5
    assert env.client.get("/coverage", params={"mission": "cov", "episode": 2}).status_code == 404
    assert env.client.get("/coverage", params={"mission": "nowhere"}).status_code == 404


def test_coverage_of_the_populated_mission_and_png(env):
    c = env.client.get("/coverage").json()
    cells = [x for x in env.m1.cells if x["episode"] == 1]
    assert c["covered"] == len(cells) and c["tick"] == env.m1.mission["last_tick"]
    flat = np.array(c["map"]).ravel()
    for x in cells:
        assert flat[x["cell"]] == env.m1.mission["last_tick"] - x["last_tick"]
    r = env.client.get("/coverage", params={"format": "png"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png" and r.content.startswith(PNG)
    assert env.client.get("/coverage", params={"format": "gif"}).status_code == 422


def test_damage_is_severe_first_then_by_building_and_paged(env):
    got, total = all_pages(env.client, "/damage", {}, limit=7)
    rank = {s: -i for i, s in enumerate(SEVERITIES)}
    want = sorted(env.m1.buildings, key=lambda b: (rank[b["severity"]], b["building_id"]))
    assert total == len(want) > 7
    assert [(b["building_id"], b["severity"]) for b in got] == [(b["building_id"], b["severity"]) for b in want]
    first = env.client.get("/damage", params={"limit": 2})
    assert len(first.json()["items"]) == 2 and first.headers["X-Total-Count"] == str(len(want))
    severe, n_severe = all_pages(env.client, "/damage", {"severity": "severe"})
    assert severe and {b["severity"] for b in severe} == {"severe"} and n_severe == len(severe)
    assert env.client.get("/damage", params={"severity": "total"}).status_code == 422


def test_alerts_filter_sort_and_page(env):
    items, total = all_pages(env.client, "/alerts", {"state": ["open", "resolved"]}, limit=20)
    want = sorted((a for a in env.m1.alerts if a["state"] in ("open", "resolved")),
                  key=lambda a: (-a["priority"], a["id"]))
    assert total == len(want) > 20 and [a["id"] for a in items] == [a["id"] for a in want]


def test_uavs_sorted_by_id_and_paged(env):
    items, total = all_pages(env.client, "/uavs", {}, limit=3)
    assert total == 4 and [u["uav_id"] for u in items] == [0, 1, 2, 3]
    page = env.client.get("/uavs", params={"limit": 2, "offset": 1}).json()
    assert [u["uav_id"] for u in page["items"]] == [1, 2] and page["total"] == 4


def test_alert_state_machine(env):
    responder = {**bearer(RESPONDER_TOKEN)}
    ops = {"mission": "ops"}
    open_ids = [a["id"] for a in env.ops.alerts if a["state"] == "open"]
    a1, a2 = open_ids[:2]
    r = env.client.post(f"/alerts/{a1}/ack", params=ops, headers=responder, json={"note": "team 3 en route"})
    acked = r.json()
    assert r.status_code == 200 and acked["state"] == "acknowledged" and acked["acknowledged_by"] == "medic-1"
    assert acked["note"] == "team 3 en route" and acked["acknowledged_at"]
    survivor = acked["survivor_id"]
    assert env.client.get(f"/survivors/{survivor}", params=ops).json()["status"] == "responding"
    again = env.client.post(f"/alerts/{a1}/ack", params=ops, headers=responder)
    assert again.status_code == 200 and again.json() == acked  # idempotent, unchanged
    same = env.client.post(f"/alerts/{a1}/ack", params=ops, headers=responder, json={"note": "team 3 en route"})
    assert same.status_code == 200 and same.json() == acked
    other = env.client.post(f"/alerts/{a1}/ack", params=ops, headers=responder, json={"note": "team 4 instead"})
    assert other.status_code == 409 and "team 3 en route" in other.json()["detail"]
    assert next(a for a in all_pages(env.client, "/alerts", ops)[0] if a["id"] == a1)["note"] == "team 3 en route"
    done = env.client.post(f"/alerts/{a1}/resolve", params=ops, headers=responder).json()
    assert done["state"] == "resolved" and done["resolved_by"] == "medic-1" and done["resolved_at"]
    assert env.client.get(f"/survivors/{survivor}", params=ops).json()["status"] == "resolved"
    for action in ("ack", "resolve"):
        r = env.client.post(f"/alerts/{a1}/{action}", params=ops, headers=responder)
        assert r.status_code == 409 and "resolved" in r.json()["detail"]
    assert env.client.post(f"/alerts/{a2}/resolve", params=ops, headers=responder).json()["state"] == "resolved"
    assert env.client.post("/alerts/99999999/ack", params=ops, headers=responder).status_code == 404
    assert env.client.post(f"/alerts/{a1}/ack", headers=responder).status_code == 404  # not in mission m1


@pytest.mark.parametrize(("body", "status"), [
    (b"{not json", 422), (json.dumps({"note": "x" * 501}).encode(), 422), (b'{"notes": "typo"}', 422),
    (b'["a list"]', 422), (json.dumps({"note": "x" * 70_000}).encode(), 413)])
def test_malformed_alert_bodies_are_refused_with_a_reason(env, body, status):
    alert = next(a["id"] for a in env.ops.alerts if a["state"] == "acknowledged")
    r = env.client.post(f"/alerts/{alert}/ack", params={"mission": "ops"}, content=body,
                        headers={**bearer(RESPONDER_TOKEN), "Content-Type": "application/json"})
    assert r.status_code == status and r.json()["detail"]


def test_models_upload_latest_and_content(env):
    admin = bearer(ADMIN_TOKEN)
    blobs = [bytes(range(256)) * 40, b"second version"]
    for i, blob in enumerate(blobs, start=1):
        r = env.client.put("/models/face-net.v1", content=blob, headers=admin)
        assert r.status_code == 201
        meta = r.json()
        assert (meta["version"], meta["size"], meta["created_by"]) == (i, len(blob), "ground")
        assert meta["sha256"] == hashlib.sha256(blob).hexdigest()
    latest = env.client.get("/models/face-net.v1/latest", headers=admin).json()
    assert latest["version"] == 2 and latest["size"] == len(blobs[1])
    r = env.client.get("/models/face-net.v1/1/content", headers=admin)
    assert r.content == blobs[0] and r.headers["content-type"] == "application/octet-stream"
    assert r.headers["X-Content-SHA256"] == hashlib.sha256(blobs[0]).hexdigest()
    assert env.client.get("/models/face-net.v1/9/content", headers=admin).status_code == 404
    assert env.client.get("/models/nothing/latest", headers=admin).status_code == 404
    assert env.client.put("/models/empty", content=b"", headers=admin).status_code == 422
    assert env.client.put("/models/bad%20name!", content=b"x", headers=admin).status_code == 422
    assert env.client.put("/models/" + "n" * 65, content=b"x", headers=admin).status_code == 422


def test_model_larger_than_allowed_is_413_before_the_body(env):
    host, port = env.url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=5) as sock:
        sock.sendall(f"PUT /models/huge HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {ADMIN_TOKEN}\r\n"
                     f"Content-Length: {257 * 1024 * 1024}\r\n\r\n".encode())
        head = sock.recv(4096)
    assert head.startswith(b"HTTP/1.1 413")


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        status = f.read()
    return int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmRSS:"))) / 1024


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads the resident set from Linux's /proc")
def test_a_chunked_upload_over_the_cap_is_413_and_never_held_in_memory(env):
    """No Content-Length to refuse early: the body is read up to the cap, to disk, not to memory
    (the server runs in this process, so its resident set is ours)."""
    def body():
        chunk = b"\0" * (1 << 20)
        for _ in range(300):
            yield chunk

    before = _rss_mb()
    r = env.client.put("/models/big", content=body(), headers=bearer(ADMIN_TOKEN), timeout=120)
    assert r.status_code == 413 and "larger than" in r.json()["detail"]
    assert _rss_mb() - before < 100  # the old in-memory buffer grew by the whole 256 MB cap
    assert env.client.get("/models/big/latest", headers=bearer(ADMIN_TOKEN)).status_code == 404


def test_health_ready_and_metrics(env):
    anon = httpx.Client(base_url=env.url)
    assert anon.get("/healthz").json() == {"status": "ok"}
    assert anon.get("/readyz").json() == {"ready": True}
    env.readiness.update(ok=False, reason="ingester catching up")
    try:
        r = anon.get("/readyz")
        assert r.status_code == 503 and r.json() == {"ready": False, "reason": "ingester catching up"}
    finally:
        env.readiness.update(ok=True, reason="")
    for _ in range(3):
        env.client.get("/uavs")
    r = anon.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
    lines = r.text.splitlines()
    count = next(line for line in lines if line.startswith('dreus_db_http_requests_total{method="GET",route="/uavs"'))
    assert 'status="200"' in count and int(count.split()[-1]) >= 3
    assert any(line.startswith('dreus_db_http_request_duration_ms_bucket{route="/uavs",le="+Inf"}') for line in lines)
    assert "dreus_db_ingest_batches 7" in lines and "dreus_db_queue_depth 3" in lines


def test_metrics_histogram_is_cumulative_and_keys_sanitized():
    m = Metrics()
    for ms in (0.5, 3, 3, 40, 5000):
        m.observe("GET", "/x", 200, ms)
    text = m.render({"a-b c": 1.5, "bad": "text"})
    buckets = [float(line.split()[-1]) for line in text.splitlines() if "_bucket" in line]
    assert buckets == sorted(buckets) and buckets[0] == 1 and buckets[-1] == 5
    assert 'dreus_db_http_request_duration_ms_count{route="/x"} 5' in text and "dreus_db_a_b_c 1.5" in text
    assert "bad" not in text and sanitize("x.y/z") == "x_y_z"


def test_openapi_lists_the_routes(env):
    spec = httpx.get(env.url + "/openapi.json").json()
    assert spec["info"]["title"] == "DREUS swarm database" and "responder" in spec["info"]["description"]
    for path in ("/survivors", "/survivors/{survivor_id}", "/survivors/{survivor_id}/sightings", "/coverage", "/damage",
                 "/alerts", "/alerts/{alert_id}/ack", "/alerts/{alert_id}/resolve", "/uavs", "/models/{name}",
                 "/models/{name}/latest", "/models/{name}/{version}/content", "/healthz", "/readyz", "/metrics"):
        assert path in spec["paths"], path
    assert httpx.get(env.url + "/docs").status_code == 200


def test_openapi_declares_the_bearer_scheme_and_every_error(env):
    """What a client generator needs: how to authorise, and every status a route can answer, each
    with the one error body ({"detail": ...})."""
    spec = httpx.get(env.url + "/openapi.json").json()
    schemes = spec["components"]["securitySchemes"]
    assert [s["scheme"].lower() for s in schemes.values() if s["type"] == "http"] == ["bearer"]
    public = {"/healthz", "/readyz", "/metrics", "/openapi.json"}
    extra = {"/survivors/{survivor_id}": {"404"}, "/survivors/{survivor_id}/sightings": {"404"},
             "/alerts/{alert_id}/ack": {"404", "409", "413"}, "/alerts/{alert_id}/resolve": {"404", "409", "413"},
             "/models/{name}": {"409", "413"}, "/models/{name}/latest": {"404"},
             "/models/{name}/{version}/content": {"404"}, "/webhooks/{hook_id}": {"404"}}
    for path, ops in spec["paths"].items():
        if path in public:
            continue
        for method, op in ops.items():
            assert op.get("security"), f"{method} {path} declares no security"
            codes = set(op["responses"])
            assert {"401", "403", "422", "503"} | extra.get(path, set()) <= codes, (path, codes)
            for code in codes - {"200", "201", "204"}:
                ref = op["responses"][code]["content"]["application/json"]["schema"]["$ref"]
                assert ref.endswith("/ErrorOut"), (path, code, ref)
    # a bbox the schema's pattern refuses is a 422 in the same documented shape
    r = env.client.get("/survivors", params={"bbox": "1,2"})
    assert r.status_code == 422 and r.json()["detail"]


PREFLIGHT = {"Origin": "https://ops.example", "Access-Control-Request-Method": "GET",
             "Access-Control-Request-Headers": "authorization"}


def test_cors_closed_by_default_open_when_configured(env):
    r = httpx.options(env.url + "/survivors", headers=PREFLIGHT)
    assert "access-control-allow-origin" not in r.headers
    app = create_app(env.sessions, "m1", AUTH, cors_origins=("https://ops.example",))
    with serve(app) as url:
        r = httpx.options(url + "/survivors", headers=PREFLIGHT)
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == "https://ops.example"
        r = httpx.options(url + "/survivors", headers={**PREFLIGHT, "Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in r.headers


def test_database_failures_are_503_never_500(tmp_path):
    _, broken = open_db(f"sqlite:///{tmp_path / 'gone.sqlite'}")
    broken.kw["bind"].dispose()
    (tmp_path / "gone.sqlite").unlink()
    (tmp_path / "gone.sqlite").mkdir()  # now the path cannot be opened as a database

    def exploding():
        raise RuntimeError("boom")

    with serve(create_app(broken, "m1", AUTH)) as url, serve(create_app(exploding, "m1", AUTH)) as url2:
        r = httpx.get(url + "/survivors", headers=bearer(READER_TOKEN))
        assert r.status_code == 503 and "database unavailable" in r.json()["detail"]
        r = httpx.get(url + "/readyz")
        assert r.status_code == 503 and r.json()["ready"] is False and r.json()["reason"]
        r = httpx.get(url2 + "/survivors", headers=bearer(READER_TOKEN))
        assert r.status_code == 503 and r.json() == {"detail": "internal error: RuntimeError"}


def test_the_api_serves_the_same_contract_from_postgresql(postgres_db):
    """The REST side on a real PostgreSQL server: filters, pages, the alert state machine."""
    engine, sessions = open_db(postgres_db)
    data = populate(sessions, "m1", 300, 900, seed=5)
    try:
        with serve(create_app(sessions, "m1", AUTH, cache_s=0)) as url:
            c = httpx.Client(base_url=url, headers=bearer(READER_TOKEN))
            page = c.get("/survivors", params={"min_priority": 0.5, "limit": 500}).json()
            want = sorted((s for s in data.survivors if s["priority"] >= 0.5), key=lambda s: (-s["priority"], s["id"]))
            assert [s["id"] for s in page["items"]] == [s["id"] for s in want] and page["total"] == len(want)
            alert = next(a for a in data.alerts if a["state"] == "open")
            r = httpx.post(f"{url}/alerts/{alert['id']}/resolve", headers=bearer(RESPONDER_TOKEN))
            assert r.status_code == 200 and r.json()["state"] == "resolved"
            assert httpx.post(f"{url}/alerts/{alert['id']}/resolve", headers=bearer(RESPONDER_TOKEN)).status_code == 409
            assert c.get("/coverage").json()["size_x"] == data.mission["size_x"]
    finally:
        engine.dispose()


@pytest.mark.parametrize("path", [
    "/survivors?offset=9223372036854775808", "/survivors/9223372036854775808",
    "/survivors/9223372036854775808/sightings", "/alerts?offset=99999999999999999999", "/damage?offset=-1",
    "/uavs?limit=0", "/survivors/0"])
def test_out_of_range_integers_are_a_422_with_a_reason(env, path):
    r = env.client.get(path)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][0] in ("query", "path")


def test_huge_alert_ids_and_model_versions_are_a_422(env):
    for action in ("ack", "resolve"):
        r = env.client.post(f"/alerts/{2**63}/{action}", headers=bearer(RESPONDER_TOKEN))
        assert r.status_code == 422 and r.json()["detail"]
    r = env.client.get(f"/models/m/{2**64}/content", headers=bearer(ADMIN_TOKEN))
    assert r.status_code == 422


@pytest.mark.parametrize("body", [b'{"note": "\\ud800"}', b'{"notes": "\\udfff"}', b'{"note": 1, "x": "\\ud83d"}'])
def test_a_lone_surrogate_is_a_422_that_encodes(env, body):
    alert = all_pages(env.client, "/alerts", {"mission": "ops", "state": "open"})[0][-1]["id"]
    r = env.client.post(f"/alerts/{alert}/ack", params={"mission": "ops"}, content=body,
                        headers={**bearer(RESPONDER_TOKEN), "Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"]
    still_open = all_pages(env.client, "/alerts", {"mission": "ops", "state": "open"})[0]
    assert alert in {a["id"] for a in still_open}
