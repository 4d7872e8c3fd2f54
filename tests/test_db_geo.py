"""A place on Earth: the georeference (cells to WGS84) and the survivor / coverage exports (RFC 7946, CSV)."""

from __future__ import annotations

import csv
import io
import math
import os
import subprocess
import sys

import httpx
import numpy as np
import pytest
from db_fixtures import AUTH, READER_TOKEN, SIZE_X, SIZE_Y, bearer, populate, serve

from services.common.config import ConfigError
from services.db import routes_data
from services.db.api import create_app
from services.db.engine import open_db
from services.db.geo import Georef

# by hand, from the WGS84 constants (a = 6378137 m, e^2 = 0.00669437999014): at the equator a metre east
# is 1 / a radians of longitude, a metre north 1 / (a (1 - e^2)) radians of latitude
DEG_LON_PER_M_EQUATOR = 180 / math.pi / 6378137.0  # 8.983152841e-06
DEG_LAT_PER_M_EQUATOR = 180 / math.pi / (6378137.0 * (1 - 0.00669437999014))  # 9.043694771e-06
GEO = Georef(origin_lat=0.0, origin_lon=10.0, cell_m=0.0, rotation_deg=0.0)  # cell size: the mission's (10 m)
CSV_HEADER = ["id", "lon", "lat", "x", "y", "priority", "emotion", "status", "first_seen_s", "last_seen_s",
              "sightings", "reacquaintances", "max_disp", "has_encoding"]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    _, sessions = open_db(f"sqlite:///{tmp_path_factory.mktemp('db') / 'geo.sqlite'}")
    data = populate(sessions, "m1", 40, 100, seed=6)
    with serve(create_app(sessions, "m1", AUTH, georef=GEO, cache_s=0)) as url, \
            httpx.Client(base_url=url, headers=bearer(READER_TOKEN), timeout=30) as client:
        yield client, data


def test_a_known_cell_by_hand_at_the_equator():
    lon, lat = GEO.to_lonlat([10.0], [0.0], 10.0)  # 10 cells of 10 m east of the origin: 100 m
    assert lon[0] == pytest.approx(10.0 + 100 * DEG_LON_PER_M_EQUATOR, abs=1e-7) and lon[0] == 10.0008983
    assert lat[0] == 0.0
    lon, lat = GEO.to_lonlat([0.0], [3.0], 10.0)  # 30 m north
    assert lon[0] == 10.0 and lat[0] == pytest.approx(30 * DEG_LAT_PER_M_EQUATOR, abs=1e-7) and lat[0] == 0.0002713
    lon, lat = Georef(0.0, 10.0, cell_m=2.5).to_lonlat([4.0], [0.0], 10.0)  # the georeference's own cell size wins
    assert lon[0] == pytest.approx(10.0 + 10 * DEG_LON_PER_M_EQUATOR, abs=1e-7)


def test_degree_lengths_at_45_degrees_match_the_published_table():
    # the length of a degree on WGS84 at 45 N: 111,132 m of latitude, 78,847 m of longitude
    g = Georef(origin_lat=45.0, origin_lon=0.0, cell_m=1000.0)
    lon, lat = g.to_lonlat([1.0, 0.0], [0.0, 1.0], 0.0)  # 1 km east, 1 km north
    assert 1000 / lon[0] == pytest.approx(78847, abs=2) and lat[0] == 45.0
    assert 1000 / (lat[1] - 45.0) == pytest.approx(111132, abs=2) and lon[1] == 0.0


def test_rotation_turns_the_grid_counter_clockwise():
    g = Georef(origin_lat=0.0, origin_lon=0.0, cell_m=10.0, rotation_deg=90.0)
    lon, lat = g.to_lonlat([1.0, 0.0], [0.0, 1.0], 0.0)
    assert lon[0] == pytest.approx(0.0, abs=1e-9) and lat[0] == pytest.approx(10 * DEG_LAT_PER_M_EQUATOR, abs=1e-7)
    assert lon[1] == pytest.approx(-10 * DEG_LON_PER_M_EQUATOR, abs=1e-7) and lat[1] == pytest.approx(0.0, abs=1e-9)
    g30 = Georef(origin_lat=0.0, origin_lon=0.0, cell_m=10.0, rotation_deg=30.0)
    lon, lat = g30.to_lonlat([1.0], [0.0], 0.0)
    assert lon[0] == pytest.approx(10 * math.cos(math.pi / 6) * DEG_LON_PER_M_EQUATOR, abs=1e-7)
    assert lat[0] == pytest.approx(10 * math.sin(math.pi / 6) * DEG_LAT_PER_M_EQUATOR, abs=1e-7)


def test_longitudes_wrap_at_the_antimeridian():
    lon, _ = Georef(origin_lat=0.0, origin_lon=180.0, cell_m=1000.0).to_lonlat([1.0], [0.0], 0.0)
    assert -180.0 <= lon[0] < -179.99


@pytest.mark.parametrize(("kwargs", "reason"), [
    ({"origin_lat": 91.0}, "origin_lat"), ({"origin_lat": 86.0}, "origin_lat"), ({"origin_lon": -181.0}, "origin_lon"),
    ({"origin_lat": float("nan")}, "finite"), ({"cell_m": -1.0}, "cell_m"), ({"cell_m": 0.001}, "too small"),
    ({"rotation_deg": 400.0}, "rotation_deg"), ({"origin_lon": "10"}, "expected float"),
])
def test_a_bad_georeference_is_a_config_error_naming_the_field(kwargs, reason):
    with pytest.raises(ConfigError, match=reason):
        Georef(**kwargs)


def _expected_lonlat(s: dict) -> tuple[float, float]:
    """By hand: rotation 0 at the equator, 10 m cells, origin 10 E."""
    return 10.0 + s["x"] * 10 * DEG_LON_PER_M_EQUATOR, s["y"] * 10 * DEG_LAT_PER_M_EQUATOR


def _by_priority(data) -> list[dict]:
    return sorted(data.survivors, key=lambda s: (-s["priority"], s["id"]))


def test_survivors_as_csv_header_and_rows(server):
    client, data = server
    r = client.get("/survivors", params={"format": "csv"})
    assert r.status_code == 200 and r.headers["content-type"] == "text/csv; charset=utf-8"
    assert r.headers["content-disposition"] == 'attachment; filename="survivors-m1.csv"'
    assert r.headers["x-total-count"] == str(len(data.survivors))
    assert r.text.startswith(",".join(CSV_HEADER) + "\r\n")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert list(rows[0]) == CSV_HEADER and len(rows) == len(data.survivors)  # every survivor, not a page of 50
    for row, s in zip(rows, _by_priority(data), strict=True):  # most urgent first, as the JSON list
        assert int(row["id"]) == s["id"] and row["emotion"] == s["emotion"] and row["status"] == s["status"]
        assert float(row["priority"]) == s["priority"] and float(row["x"]) == s["x"] and float(row["y"]) == s["y"]
        assert row["has_encoding"] == ("true" if s["has_encoding"] else "false")
        lon, lat = _expected_lonlat(s)
        assert float(row["lon"]) == pytest.approx(lon, abs=1.5e-7)
        assert float(row["lat"]) == pytest.approx(lat, abs=1.5e-7)
    fingerprint = repr(float(np.frombuffer(next(iter(data.encodings.values())), dtype="<f4")[0]))
    assert fingerprint not in r.text  # the CSV never carries a face encoding
    r = client.get("/survivors", params={"format": "csv", "emotion": "fear", "limit": 3})  # filters and pages apply
    rows = list(csv.DictReader(io.StringIO(r.text)))
    fearful = [s for s in _by_priority(data) if s["emotion"] == "fear"]
    assert [int(x["id"]) for x in rows] == [s["id"] for s in fearful[:3]]
    assert r.headers["x-total-count"] == str(len(fearful))


def test_survivors_as_geojson_points_in_lon_lat_order(server):
    client, data = server
    r = client.get("/survivors", params={"format": "geojson", "min_priority": 0.5})
    assert r.status_code == 200 and r.headers["content-type"] == "application/geo+json"
    body = r.json()
    assert body["type"] == "FeatureCollection" and body["mission"] == "m1"
    assert body["georeference"] == {"origin_lat": 0.0, "origin_lon": 10.0, "cell_m": 10.0, "rotation_deg": 0.0,
                                    "georeferenced": True}
    expected = [s for s in _by_priority(data) if s["priority"] >= 0.5]
    assert len(body["features"]) == len(expected) == body["total"] > 0
    for f, s in zip(body["features"], expected, strict=True):
        assert f["type"] == "Feature" and f["id"] == s["id"] and f["geometry"]["type"] == "Point"
        lon, lat = f["geometry"]["coordinates"]  # RFC 7946: longitude first
        assert lon == pytest.approx(_expected_lonlat(s)[0], abs=1.5e-7) and 10.0 <= lon < 10.01
        assert lat == pytest.approx(_expected_lonlat(s)[1], abs=1.5e-7) and 0.0 <= lat < 0.01
        props = f["properties"]
        assert props["priority"] == s["priority"] and props["emotion"] == s["emotion"] and "encoding" not in props


def test_coverage_as_geojson_a_polygon_per_cell(server):
    client, data = server
    r = client.get("/coverage", params={"format": "geojson"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/geo+json"
    body = r.json()
    assert body["type"] == "FeatureCollection" and body["episode"] == 1 and len(body["features"]) == SIZE_X * SIZE_Y
    cells = {c["cell"]: c for c in data.cells if c["episode"] == 1}
    reward = client.get("/coverage").json()["map"]
    for f in body["features"]:
        p = f["properties"]
        x, y = p["x"], p["y"]
        assert f["id"] == x * SIZE_Y + y and p["reward"] == reward[x][y]
        c = cells.get(f["id"])
        assert p["covered"] == (c is not None)
        assert p["last_tick"] == (c and c["last_tick"]) and p["age_ticks"] == (c and body["tick"] - c["last_tick"])
    f = next(f for f in body["features"] if (f["properties"]["x"], f["properties"]["y"]) == (2, 3))
    ring = f["geometry"]["coordinates"][0]
    assert f["geometry"]["type"] == "Polygon" and len(ring) == 5 and ring[0] == ring[-1]  # closed
    # by hand: cell (2, 3) spans x 1.5..2.5 and y 2.5..3.5 cells, 15..25 m east and 25..35 m north of 10 E, 0 N
    for (lon, lat), (east, north) in zip(ring, [(15, 25), (25, 25), (25, 35), (15, 35), (15, 25)], strict=True):
        assert lon == pytest.approx(10.0 + east * DEG_LON_PER_M_EQUATOR, abs=1e-7)
        assert lat == pytest.approx(north * DEG_LAT_PER_M_EQUATOR, abs=1e-7)
    area2 = sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(ring, ring[1:], strict=False))
    assert area2 > 0  # RFC 7946: an exterior ring is counter-clockwise


@pytest.mark.parametrize(("path", "fmt"), [("/survivors", "kml"), ("/survivors", "CSV"), ("/coverage", "csv"),
                                           ("/coverage", "shapefile"), ("/survivors", "")])
def test_a_bad_format_is_a_422_with_the_formats_offered(server, path, fmt):
    r = server[0].get(path, params={"format": fmt})
    assert r.status_code == 422
    (err,) = r.json()["detail"]
    assert err["loc"] == ["query", "format"] and "geojson" in err["msg"]


def test_too_large_an_export_is_a_400_that_says_how_to_narrow_it(server, monkeypatch):
    client, data = server
    monkeypatch.setattr(routes_data, "EXPORT_MAX", 10)
    r = client.get("/survivors", params={"format": "geojson"})
    assert r.status_code == 400 and "more than 10" in r.json()["detail"] and "limit and offset" in r.json()["detail"]
    r = client.get("/survivors", params={"format": "geojson", "limit": 10, "offset": 10})  # paged, it goes
    assert r.status_code == 200
    assert [f["id"] for f in r.json()["features"]] == [s["id"] for s in _by_priority(data)[10:20]]
    assert r.headers["x-total-count"] == str(len(data.survivors))


def test_exports_need_a_token_and_a_mission(server):
    client, _ = server
    r = httpx.get(str(client.base_url) + "/survivors", params={"format": "csv"})
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    for path in ("/survivors", "/coverage"):
        r = client.get(path, params={"format": "geojson", "mission": "nowhere"})
        assert r.status_code == 404 and "nowhere" in r.json()["detail"]


def test_without_a_georeference_the_export_says_so(tmp_path):
    _, sessions = open_db(f"sqlite:///{tmp_path / 'nogeo.sqlite'}")
    populate(sessions, "m1", 3, 5, seed=7)
    with serve(create_app(sessions, "m1", AUTH)) as url:
        body = httpx.get(url + "/survivors", params={"format": "geojson"}, headers=bearer(READER_TOKEN)).json()
    assert body["georeference"]["georeferenced"] is False and body["georeference"]["cell_m"] == 10.0
    assert all(abs(f["geometry"]["coordinates"][0]) < 0.01 for f in body["features"])  # near null island


@pytest.mark.parametrize(("args", "needle"), [(["--origin-lat", "91"], "origin_lat: 91.0 is out of range"),
                                              (["--rotation", "nan"], "rotation_deg: must be a finite number"),
                                              (["--geo-cell-m", "0.001"], "cell_m: 0.001 m is too small")])
def test_dreus_db_serve_refuses_a_bad_georeference_in_one_line(args, needle):
    env = {**os.environ, "DREUS_DB_TOKENS": "ops:admin:0123456789abcdef0123"}
    done = subprocess.run([sys.executable, "-m", "services.cli", "db", "serve", "--no-bus", "--port", "0", *args],
                          capture_output=True, text=True, timeout=120, env=env, check=False)
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and needle in done.stderr and done.stdout == ""
