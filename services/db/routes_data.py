"""REST routes over the mission's data: survivors, sightings, coverage, damage, UAVs (alerts: routes_alerts).

Every route takes ``?mission=`` (default: the app's mission) and a token of at least ``reader``; acking
and resolving alerts needs ``responder``, a survivor's face thumbnail (``/survivors/{id}/face``) too (faces
are personal data: the teams on the ground and the ground station see them, a ``reader`` does not), and a face
encoding needs ``admin``. Lists select columns, not
ORM objects, never the encoding blob, and count with one ``SELECT count(*)`` over the same filters.
Sorts always end with the ascending id, so pages are stable and disjoint; SQLite walks its
``(mission, priority)`` / ``(mission, last_seen_s)`` indices for the sort key and only orders ties.

The helpers here (sessions, the mission, roles, paging, the JSON body) serve the other route modules too.
"""

from __future__ import annotations

import json
from collections.abc import AsyncIterator, Sequence
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, TypeAdapter
from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from services.common.codec import EMOTIONS
from services.db import geo
from services.db import priority as prio
from services.db.auth import Principal, require
from services.db.coverage import coverage_png, covered_mask, reward_map
from services.db.models import (
    SEVERITIES,
    SURVIVOR_STATUSES,
    Building,
    Cell,
    Mission,
    Sighting,
    Survivor,
    SurvivorEncoding,
    SurvivorFace,
    Uav,
)
from services.db.retention import forget_face
from services.db.schemas import (
    MAX_ROW_ID,
    BuildingOut,
    CoverageOut,
    MeOut,
    Page,
    SightingOut,
    SurvivorDetailOut,
    SurvivorOut,
    UavOut,
    errors,
)

router = APIRouter(responses=errors(401, 403, 422, 503))
#: the most rows one export (``?format=csv|geojson`` without ``limit``) holds; more is a 400 that says how to narrow
EXPORT_MAX = 50_000


async def get_session(request: Request) -> AsyncIterator[Session]:
    """One session per request, closed when the response is done.

    An async dependency: making a session does no I/O (it connects on first use, in the endpoint's
    thread), and a sync generator dependency would cost two thread-pool hops a request. Closing returns
    the connection to the pool with a ROLLBACK: microseconds on SQLite, so it stays on the event loop; a
    network round trip elsewhere, so it goes to the thread pool there.
    """
    session = request.app.state.sessions()
    try:
        yield session
    finally:
        bind = session.get_bind()
        if bind.dialect.name == "sqlite":
            session.close()
        else:
            await run_in_threadpool(session.close)


async def mission_of(request: Request, mission: Annotated[str | None, Query(
        min_length=1, max_length=64, description="mission (default: the service's)")] = None) -> str:
    """``?mission=`` or the app's; async because a sync dependency costs a thread-pool hop."""
    return mission or request.app.state.mission


Db = Annotated[Session, Depends(get_session)]
MissionId = Annotated[str, Depends(mission_of)]
Reader = Annotated[Principal, Depends(require("reader"))]
Responder = Annotated[Principal, Depends(require("responder"))]
Admin = Annotated[Principal, Depends(require("admin"))]
Limit = Annotated[int, Query(ge=1, le=500, description="page size")]
Offset = Annotated[int, Query(ge=0, le=MAX_ROW_ID, description="rows to skip")]
#: a row id in a path: bounded by SQLite's INTEGER, so a huge one is a 422, never an OverflowError
RowId = Annotated[int, Path(ge=1, le=MAX_ROW_ID, description="row id")]
Emotion = Literal[(*EMOTIONS, "unknown")]
SurvivorStatus = Literal[SURVIVOR_STATUSES]
Severity = Literal[SEVERITIES]
SurvivorSort = Literal["priority", "-priority", "last_seen", "-last_seen", "first_seen", "-first_seen", "id", "-id"]



def _columns(table, schema: type[BaseModel], *, skip: tuple[str, ...] = ()) -> tuple:
    """The table's columns behind ``schema``'s fields: lists select these, never whole rows."""
    return tuple(getattr(table, f) for f in schema.model_fields if f not in skip)


_SURVIVOR_FIELDS = tuple(f for f in SurvivorOut.model_fields if f != "encoding")
_SURVIVOR_COLS = _columns(Survivor, SurvivorOut, skip=("encoding",))
_SURVIVORS = TypeAdapter(list[SurvivorOut])
_SIGHTINGS = TypeAdapter(list[SightingOut])
_BUILDINGS = TypeAdapter(list[BuildingOut])
_UAVS = TypeAdapter(list[UavOut])
_SURVIVOR_KEYS = {"priority": Survivor.priority, "last_seen": Survivor.last_seen_s,
                  "first_seen": Survivor.first_seen_s, "id": Survivor.id}
_SEVERITY_RANK = case({s: -i for i, s in enumerate(SEVERITIES)}, value=Building.severity, else_=1)


def _order(sort: str, keys: dict, id_col) -> tuple:
    """ORDER BY for ``sort`` (``-`` = descending), ties broken by ascending ``id_col``."""
    col = keys[sort.lstrip("-")]
    first = col.desc() if sort.startswith("-") else col.asc()
    return (first,) if col is id_col else (first, id_col.asc())


def _page(session: Session, table, query, conds: list, order: tuple, limit: int, offset: int,
          adapter: TypeAdapter) -> tuple[list, int]:
    """One page of ``query`` under ``conds`` as validated items, and the total over all pages.

    The total is one ``SELECT count(*)`` over ``table`` with the same filters, skipped when the page
    itself shows it (a non-empty page shorter than ``limit`` is the last one).
    """
    rows = session.execute(query.where(*conds).order_by(*order).limit(limit).offset(offset)).all()
    if 0 < len(rows) < limit or (not rows and offset == 0):
        total = offset + len(rows)
    else:
        total = session.scalar(select(func.count()).select_from(table).where(*conds)) or 0
    return adapter.validate_python(_dicts(rows)), total


def _dicts(rows: Sequence) -> list[dict]:
    """Rows as dicts; ``dict(zip(fields, row))`` is several times faster than ``row._mapping``."""
    if not rows:
        return []
    keys = rows[0]._fields
    return [dict(zip(keys, row, strict=True)) for row in rows]


def _json(model: BaseModel | list, total: int | None = None, adapter: TypeAdapter | None = None) -> Response:
    """A list endpoint's JSON response, serialized once by pydantic-core; ``X-Total-Count`` if ``total``.

    Returning the model would make FastAPI validate it again, in one more thread-pool hop: together a
    sizeable share of a list's CPU time. The route's ``response_model`` still documents the shape.
    """
    headers = None if total is None else {"X-Total-Count": str(total)}
    body = adapter.dump_json(model) if adapter is not None else model.__pydantic_serializer__.to_json(model)
    return Response(body, media_type="application/json", headers=headers)


_NUMBER = r"\s*[-+]?(\d{1,12}(\.\d{0,12})?|\.\d{1,12})\s*"
#: four plain decimal numbers (no exponent, no inf or nan), so every bbox the schema allows is one
BBOX_PATTERN = f"^{_NUMBER},{_NUMBER},{_NUMBER},{_NUMBER}$"


def _bbox(raw: str) -> tuple[float, float, float, float]:
    """Two opposite corners in any order (the schema's pattern has made sure of four numbers)."""
    xa, ya, xb, yb = (float(p) for p in raw.split(","))
    return min(xa, xb), min(ya, yb), max(xa, xb), max(ya, yb)


_GEOJSON = "application/geo+json"
_CSV = "text/csv; charset=utf-8"


def _filename(kind: str, mission: str, ext: str) -> str:
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in mission)
    return f'attachment; filename="{kind}-{safe}.{ext}"'


def _mission_cell_m(session: Session, request: Request, mission: str) -> float:
    """The cell size the exports use: the georeference's, else the mission's (404 for an unknown mission)."""
    georef: geo.Georef = request.app.state.georef
    m = session.get(Mission, mission)
    if m is None and not georef.cell_m:
        raise HTTPException(404, detail=f"no mission {mission!r}")
    return georef.resolved_cell_m(m.cell_m if m is not None else 0.0)


@router.get("/survivors", response_model=Page[SurvivorOut], tags=["survivors"], responses={
    **errors(400, 404),
    200: {"content": {_GEOJSON: {}, "text/csv": {}}, "description": "JSON page; or every match as "
          "GeoJSON (RFC 7946 FeatureCollection of Points, WGS84) or CSV with lon / lat columns"}},
            summary="Survivors, most urgent first (filters combine with AND); ?format=csv|geojson exports")
def list_survivors(principal: Reader, session: Db, mission: MissionId, request: Request,
                   min_priority: Annotated[float | None, Query(ge=0, le=1)] = None,
                   emotion: Annotated[list[Emotion] | None, Query(description="repeatable")] = None,
                   status: Annotated[list[SurvivorStatus] | None, Query(description="repeatable")] = None,
                   bbox: Annotated[str | None, Query(pattern=BBOX_PATTERN, description=(
                       "x0,y0,x1,y1: two opposite corners in cells (any order), inclusive"))] = None,
                   since: Annotated[float | None, Query(allow_inf_nan=False,
                                                        description="last_seen_s >= since (world s)")] = None,
                   limit: Annotated[int | None, Query(ge=1, le=500, description=(
                       "page size (default 50; a csv or geojson export without it has every match, "
                       f"up to {EXPORT_MAX:,})"))] = None,
                   offset: Offset = 0, sort: SurvivorSort = "-priority",
                   fmt: Annotated[Literal["json", "csv", "geojson"], Query(alias="format", description=(
                       "json (a page), csv or geojson (WGS84, by the service's georeference)"))] = "json",
                   ) -> Response:
    conds = [Survivor.mission == mission]
    if min_priority is not None:
        conds.append(Survivor.priority >= min_priority)
    if emotion:
        conds.append(Survivor.emotion.in_(emotion))
    if status:
        conds.append(Survivor.status.in_(status))
    if bbox is not None:
        x0, y0, x1, y1 = _bbox(bbox)
        conds += [Survivor.x.between(x0, x1), Survivor.y.between(y0, y1)]
    if since is not None:
        conds.append(Survivor.last_seen_s >= since)
    order = _order(sort, _SURVIVOR_KEYS, Survivor.id)
    if fmt != "json":
        return _export_survivors(session, request, mission, conds, order, limit, offset, fmt)
    limit = 50 if limit is None else limit
    items, total = _page(session, Survivor, select(*_SURVIVOR_COLS), conds, order, limit, offset, _SURVIVORS)
    return _json(Page[SurvivorOut](items=items, total=total, limit=limit, offset=offset), total)


def _export_survivors(session: Session, request: Request, mission: str, conds: list, order: tuple,
                      limit: int | None, offset: int, fmt: str) -> Response:
    cell_m = _mission_cell_m(session, request, mission)
    take = EXPORT_MAX + 1 if limit is None else limit
    rows = session.execute(select(*_SURVIVOR_COLS).where(*conds).order_by(*order).limit(take).offset(offset)).all()
    if limit is None and len(rows) > EXPORT_MAX:
        raise HTTPException(400, detail=f"more than {EXPORT_MAX:,} survivors match: narrow the export (min_priority, "
                                        "status, bbox, since) or page it with limit and offset")
    total = (offset + len(rows) if limit is None or 0 < len(rows) < limit
             else session.scalar(select(func.count()).select_from(Survivor).where(*conds)) or 0)
    items = [{k: v for k, v in item.items() if k != "encoding"}
             for item in _SURVIVORS.dump_python(_SURVIVORS.validate_python(_dicts(rows)), mode="json")]
    georef: geo.Georef = request.app.state.georef
    headers = {"X-Total-Count": str(total), "Content-Disposition": _filename("survivors", mission, fmt)}
    if fmt == "csv":
        return Response(geo.survivors_csv(items, georef, cell_m), media_type=_CSV, headers=headers)
    body = geo.survivors_geojson(items, georef, cell_m, mission=mission, total=total)
    return Response(json.dumps(body, separators=(",", ":")), media_type=_GEOJSON, headers=headers)


def _survivor(session: Session, mission: str, survivor_id: int) -> Survivor:
    row = session.get(Survivor, survivor_id)
    if row is None or row.mission != mission:
        raise HTTPException(404, detail=f"no survivor {survivor_id} in mission {mission!r}")
    return row


@router.get("/survivors/{survivor_id}", response_model=SurvivorDetailOut, tags=["survivors"], responses=errors(404),
            summary="One survivor with its priority's terms; an admin may ask for the face encoding")
def get_survivor(survivor_id: RowId, principal: Reader, session: Db, mission: MissionId,
                 include_encoding: Annotated[bool, Query(description="admin only")] = False) -> SurvivorDetailOut:
    if include_encoding and not principal.can("admin"):
        raise HTTPException(403, detail="include_encoding needs the 'admin' role: face encodings are biometric")
    row = _survivor(session, mission, survivor_id)
    out = SurvivorDetailOut.model_validate({f: getattr(row, f) for f in _SURVIVOR_FIELDS})
    out.priority_terms = _priority_terms(session, mission, row)
    stored = session.get(SurvivorEncoding, survivor_id) if include_encoding else None
    if stored is not None:
        blob = stored.encoding[: len(stored.encoding) // 4 * 4]
        out.encoding = np.frombuffer(blob, dtype="<f4").astype(np.float64).tolist()
    return out


def _priority_terms(session: Session, mission: str, row: Survivor) -> dict[str, float]:
    """The survivor's priority terms at the mission's latest world time (the ingester's default weights)."""
    cfg = prio.PriorityConfig()
    now = session.scalar(select(Mission.last_time_s).where(Mission.id == mission)) or row.last_seen_s
    severe = session.execute(select(Building.x, Building.y).where(Building.mission == mission,
                                                                    Building.severity == "severe")).all()
    d = prio.nearest_severe(np.array([[row.x, row.y]]), np.array(severe, dtype=np.float64).reshape(-1, 2))[0]
    still = bool(prio.immobile(np.array([row.first_seen_s]), np.array([row.last_seen_s]),
                               np.array([row.max_disp]), cfg)[0])
    return prio.terms(row.emotion_scores, now - row.last_seen_s, still, d, cfg)


FACE_ROLE = "responder"  # who may see a survivor's face: responders (to find the person) and admins


@router.get("/survivors/{survivor_id}/face", tags=["survivors"], response_class=Response, responses={
    **errors(404),
    200: {"description": "the survivor's latest face thumbnail (at most 64 px a side); not cached by the browser",
          "content": {"image/jpeg": {"schema": {"type": "string", "format": "binary"}}},
          "headers": {"X-Face-Time-S": {"description": "world time of the sighting it came with, s",
                                        "schema": {"type": "number"}},
                      "X-Face-Uav": {"description": "the UAV that saw it", "schema": {"type": "integer"}}}}},
            summary="A survivor's latest face thumbnail (JPEG); responders and admins only: faces are personal data")
def get_face(survivor_id: RowId, principal: Reader, session: Db, mission: MissionId) -> Response:
    if not principal.can(FACE_ROLE):  # before looking the survivor up: a reader learns nothing of who exists
        raise HTTPException(403, detail=f"faces need the {FACE_ROLE!r} role: they are personal data (token "
                                        f"{principal.name!r} is {principal.role!r})")
    _survivor(session, mission, survivor_id)
    face = session.get(SurvivorFace, survivor_id)
    if face is None:
        raise HTTPException(404, detail=f"no face seen for survivor {survivor_id} (no sighting of it had one)")
    return Response(face.jpeg, media_type="image/jpeg", headers={
        "Cache-Control": "no-store", "X-Content-Type-Options": "nosniff",
        "X-Face-Time-S": repr(float(face.time_s)), "X-Face-Uav": str(face.uav_id)})


@router.delete("/survivors/{survivor_id}/face", status_code=204, response_class=Response, tags=["survivors"],
               responses=errors(404),
               summary="Delete a survivor's face thumbnail now (admins only); `--face-retention-s` deletes them by age")
def delete_face(survivor_id: RowId, principal: Admin, session: Db, mission: MissionId) -> Response:
    _survivor(session, mission, survivor_id)
    if not forget_face(session, survivor_id):
        raise HTTPException(404, detail=f"no face stored for survivor {survivor_id}")
    session.commit()
    return Response(status_code=204)


@router.get("/survivors/{survivor_id}/sightings", response_model=Page[SightingOut], tags=["survivors"],
            responses=errors(404),
            summary="A survivor's sightings, oldest first")
def list_sightings(survivor_id: RowId, principal: Reader, session: Db, mission: MissionId,
                   limit: Limit = 50, offset: Offset = 0) -> Response:
    _survivor(session, mission, survivor_id)
    items, total = _page(session, Sighting, select(*_columns(Sighting, SightingOut)),
                         [Sighting.survivor_id == survivor_id], (Sighting.time_s.asc(), Sighting.write_id.asc()),
                         limit, offset, _SIGHTINGS)
    return _json(Page[SightingOut](items=items, total=total, limit=limit, offset=offset), total)


@router.get("/coverage", response_model=CoverageOut, tags=["coverage"],
            summary="The shared ground reward map of an episode (JSON, ?format=png, or ?format=geojson: a "
                    "polygon per cell in WGS84)",
            responses={**errors(404), 200: {"content": {"image/png": {}, _GEOJSON: {}}}})
def get_coverage(principal: Reader, session: Db, mission: MissionId, request: Request,
                 episode: Annotated[int | None, Query(ge=0, description="default: the latest")] = None,
                 fmt: Annotated[Literal["json", "png", "geojson"], Query(alias="format")] = "json"):
    m = session.get(Mission, mission)
    if m is None:
        raise HTTPException(404, detail=f"no mission {mission!r}")
    ep = m.last_episode if episode is None else episode
    if ep > m.last_episode:
        raise HTTPException(404, detail=f"mission {mission!r} has no episode {ep} (latest: {m.last_episode})")
    total = m.size_x * m.size_y
    rows = session.execute(select(Cell.cell, Cell.first_tick, Cell.last_tick).where(
        Cell.mission == mission, Cell.episode == ep, Cell.cell >= 0, Cell.cell < total)).all()
    arr = np.array(rows, dtype=np.int64).reshape(-1, 3)
    # the clock of a past episode stopped at its last coverage; the latest one runs to the mission's tick
    now = m.last_tick if ep == m.last_episode or not len(arr) else int(arr[:, 2].max())
    start = int(arr[:, 1].min()) if len(arr) else now
    reward = reward_map(m.size_x, m.size_y, arr[:, 0], arr[:, 2], now, start, m.initial_cell_reward)
    if fmt == "geojson":
        georef: geo.Georef = request.app.state.georef
        body = geo.cells_geojson(m.size_x, m.size_y, arr[:, 0], reward, arr[:, 1], arr[:, 2], now, georef,
                                 georef.resolved_cell_m(m.cell_m), mission=mission, episode=ep, tick=now)
        return Response(json.dumps(body, separators=(",", ":")), media_type=_GEOJSON,
                        headers={"Content-Disposition": _filename(f"coverage-ep{ep}", mission, "geojson")})
    if fmt == "png":
        png = coverage_png(reward, covered_mask(m.size_x, m.size_y, arr[:, 0]),
                           f"{mission} episode {ep} tick {now}: {len(arr)}/{total} cells covered")
        return Response(png, media_type="image/png")
    return CoverageOut(mission=mission, episode=ep, tick=now, size_x=m.size_x, size_y=m.size_y, covered=len(arr),
                       cells_total=total, coverage_pct=round(100.0 * len(arr) / total, 2) if total else 0.0,
                       map=np.round(reward.astype(np.float64), 2).tolist())


@router.get("/damage", response_model=Page[BuildingOut], tags=["damage"],
            summary="Assessed buildings, severe first")
def list_damage(principal: Reader, session: Db, mission: MissionId,
                severity: Annotated[list[Severity] | None, Query(description="repeatable")] = None,
                limit: Limit = 50, offset: Offset = 0) -> Response:
    conds = [Building.mission == mission]
    if severity:
        conds.append(Building.severity.in_(severity))
    items, total = _page(session, Building, select(*_columns(Building, BuildingOut)), conds,
                         (_SEVERITY_RANK, Building.building_id), limit, offset, _BUILDINGS)
    return _json(Page[BuildingOut](items=items, total=total, limit=limit, offset=offset), total)


@router.get("/me", response_model=MeOut, tags=["auth"],
            summary="Who this token is: its name and role (what the console shows and enables)")
async def whoami(principal: Reader) -> MeOut:
    return MeOut(name=principal.name, role=principal.role)


@router.get("/uavs", response_model=Page[UavOut], tags=["uavs"], summary="Each UAV's last reported state")
def list_uavs(principal: Reader, session: Db, mission: MissionId,
              limit: Limit = 50, offset: Offset = 0) -> Response:
    items, total = _page(session, Uav, select(*_columns(Uav, UavOut)), [Uav.mission == mission],
                         (Uav.uav_id,), limit, offset, _UAVS)
    return _json(Page[UavOut](items=items, total=total, limit=limit, offset=offset), total)
