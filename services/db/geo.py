"""A place on Earth for the mission's grid: cells to WGS84 longitude / latitude, and the exports.

The swarm thinks in cells; a coordinator's tools (QGIS, a phone map) think in WGS84. A
:class:`Georef` ties the two: the centre of cell (0, 0) lies at ``origin_lat`` / ``origin_lon``,
a cell is ``cell_m`` metres wide (0: the mission's own cell size, from its scenario), and with
``rotation_deg`` = 0 the grid's +x axis points east and +y north; a positive rotation turns the grid
counter-clockwise about the origin (90: +x points north, +y west). A position in cells ``(x, y)``
(cell ``i`` spans ``i - 0.5 .. i + 0.5``, as on the coverage map) becomes metres east / north of the
origin, then degrees by the WGS84 ellipsoid's radii of curvature at the origin's latitude (the
meridian's ``M`` and the prime vertical's ``N``): a local tangent plane, off by well under a metre
over the few kilometres of a mission (the error grows as distance squared over Earth's radius).

The default georeference is ``0, 0`` ("null island", in the Gulf of Guinea, where no mission flies): an
export made without one says ``"georeferenced": false`` in its header so it is not taken for a
real place. Exports follow RFC 7946: ``[longitude, latitude]`` order, a ``FeatureCollection``,
polygon rings counter-clockwise, 7 decimals (about a centimetre).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from services.common.config import ConfigError, check, setting

#: WGS84: semi-major axis (m) and first eccentricity squared
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3
DECIMALS = 7


@dataclass(frozen=True)
class Georef:
    """Where the grid lies on Earth (the database's ``--origin-lat`` / ``--origin-lon`` / ``--geo-cell-m`` /
    ``--rotation``)."""

    origin_lat: float = setting(0.0, -85.0, 85.0, doc="WGS84 latitude of cell (0, 0)'s centre, degrees")
    origin_lon: float = setting(0.0, -180.0, 180.0, doc="WGS84 longitude of cell (0, 0)'s centre, degrees")
    cell_m: float = setting(0.0, 0.0, 1e5, doc="a cell's edge in metres (0: the mission's, from its scenario)")
    rotation_deg: float = setting(0.0, -360.0, 360.0, doc="the grid turned counter-clockwise by this (0: +x east)")

    def __post_init__(self) -> None:
        check(self)
        if 0.0 < self.cell_m < 0.01:
            raise ConfigError(f"cell_m: {self.cell_m} m is too small (at least 0.01, or 0 for the mission's)")

    @property
    def is_set(self) -> bool:
        """False for the default (null island): the exports then say they are not georeferenced."""
        return (self.origin_lat, self.origin_lon) != (0.0, 0.0)

    def header(self, cell_m: float) -> dict:
        return {**asdict(self), "cell_m": self.resolved_cell_m(cell_m), "georeferenced": self.is_set}

    def resolved_cell_m(self, mission_cell_m: float) -> float:
        return float(self.cell_m or mission_cell_m)

    def to_lonlat(self, x: np.ndarray | Sequence[float] | float, y: np.ndarray | Sequence[float] | float,
                  mission_cell_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Longitudes and latitudes (degrees, rounded to 7 decimals) of positions in cells."""
        cell = self.resolved_cell_m(mission_cell_m)
        x = np.asarray(x, dtype=np.float64) * cell
        y = np.asarray(y, dtype=np.float64) * cell
        t = math.radians(self.rotation_deg)
        east = x * math.cos(t) - y * math.sin(t)
        north = x * math.sin(t) + y * math.cos(t)
        phi = math.radians(self.origin_lat)
        w = 1.0 - WGS84_E2 * math.sin(phi) ** 2
        m = WGS84_A * (1.0 - WGS84_E2) / w**1.5  # metres per radian of latitude
        n = WGS84_A / math.sqrt(w)  # metres per radian of longitude, times cos(latitude)
        lat = self.origin_lat + np.degrees(north / m)
        lon = self.origin_lon + np.degrees(east / (n * math.cos(phi)))
        lon = (lon + 180.0) % 360.0 - 180.0  # a grid across the antimeridian wraps
        return np.round(lon, DECIMALS), np.round(lat, DECIMALS)


def _collection(features: list[dict], georef: Georef, cell_m: float, **extra) -> dict:
    # foreign members (RFC 7946 section 6.1) carry the georeference, so a file says where it came from
    return {"type": "FeatureCollection", "georeference": georef.header(cell_m), **extra, "features": features}


def survivors_geojson(rows: Sequence[Mapping], georef: Georef, cell_m: float, **extra) -> dict:
    """Survivors as Point features at their last known position; the properties are the row's fields."""
    lon, lat = georef.to_lonlat([r["x"] for r in rows], [r["y"] for r in rows], cell_m)
    features = [{"type": "Feature", "id": r["id"],
                 "geometry": {"type": "Point", "coordinates": [float(lon[i]), float(lat[i])]},
                 "properties": {k: v for k, v in r.items() if k != "encoding"}}
                for i, r in enumerate(rows)]
    return _collection(features, georef, cell_m, **extra)


CSV_FIELDS = ("id", "lon", "lat", "x", "y", "priority", "emotion", "status", "first_seen_s", "last_seen_s",
              "sightings", "reacquaintances", "max_disp", "has_encoding")


def survivors_csv(rows: Sequence[Mapping], georef: Georef, cell_m: float) -> str:
    """Survivors as CSV (RFC 4180, ``\\r\\n`` line ends), one row each, lon / lat in WGS84 degrees."""
    lon, lat = georef.to_lonlat([r["x"] for r in rows], [r["y"] for r in rows], cell_m)
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(CSV_FIELDS)
    for i, r in enumerate(rows):
        values = {**r, "lon": float(lon[i]), "lat": float(lat[i])}
        writer.writerow(["true" if v is True else "false" if v is False else v
                         for v in (values[f] for f in CSV_FIELDS)])
    return out.getvalue()


def cells_geojson(size_x: int, size_y: int, cells: Iterable[int], reward: np.ndarray, first_tick: Sequence[int],
                  last_tick: Sequence[int], now: int, georef: Georef, cell_m: float, **extra) -> dict:
    """Every ground cell as a Polygon (its four corners), with its reward and when it was covered.

    ``cells`` are the flat indices ``x * size_y + y`` covered in the episode, with their first / last tick;
    the others have ``covered: false`` and null ticks. ``age_ticks`` is how long since a cell was last
    covered (null: never).
    """
    seen = {int(c): (int(a), int(b)) for c, a, b in zip(cells, first_tick, last_tick, strict=True)}
    xs, ys = np.meshgrid(np.arange(size_x, dtype=np.float64), np.arange(size_y, dtype=np.float64), indexing="ij")
    xs, ys = xs.ravel(), ys.ravel()
    corners = [(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5)]  # counter-clockwise
    ring = [georef.to_lonlat(xs + dx, ys + dy, cell_m) for dx, dy in corners]
    features = []
    flat_reward = np.asarray(reward, dtype=np.float64).ravel()
    for i in range(size_x * size_y):
        first, last = seen.get(i, (None, None))
        features.append({"type": "Feature", "id": i, "geometry": {"type": "Polygon", "coordinates": [
            [[float(lon[i]), float(lat[i])] for lon, lat in ring]]},
            "properties": {"x": int(xs[i]), "y": int(ys[i]), "covered": first is not None,
                           "first_tick": first, "last_tick": last,
                           "age_ticks": None if last is None else max(now - last, 0),
                           "reward": round(float(flat_reward[i]), 2)}})
    return _collection(features, georef, cell_m, **extra)
