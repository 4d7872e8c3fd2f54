"""The database's REST API: rescue teams query survivors, coverage, damage and alerts.

:func:`create_app` builds a FastAPI app over a session factory. Design choices:

- Sync endpoints with one SQLAlchemy session per request (a dependency): the drivers are blocking and
  the thread pool bounds concurrent database work, which SQLite wants anyway.
- Lists never touch sightings or the encoding blob; they select columns and count with a single
  ``SELECT count(*)`` over the same filters, so ``GET /survivors`` in its default order is two short
  index scans, and a list is serialized once, by pydantic-core (see ``routes_data``).
- Every sort ends with the id, so pages are stable and disjoint while nothing is written.
- Never a 500: the database being locked or gone is a 503 with a reason (the client should retry), and
  any other exception is logged with its traceback and answered 503 too. Bodies over the limit are 413.
- CORS is closed unless origins are configured.
"""

from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Callable
from typing import Any

from fastapi import FastAPI, HTTPException, Request, Response
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy import text
from sqlalchemy.exc import OperationalError, SQLAlchemyError
from sqlalchemy.orm import sessionmaker
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.db import events as events_mod
from services.db import routes_alerts, routes_data, routes_models, routes_webhooks, web
from services.db.auth import ROLES, AuthConfig
from services.db.cache import ResponseCache
from services.db.geo import Georef
from services.db.metrics import CONTENT_TYPE, Metrics
from services.db.webhooks import Notifier

log = logging.getLogger(__name__)

MAX_JSON_BYTES = 64 * 1024

DESCRIPTION = f"""The DREUS swarm's shared database, for rescue teams and the ground station.

**Authentication**: every route but `/healthz`, `/readyz`, `/metrics` and the pages (`/docs`, `/static/`) needs
`Authorization: Bearer <token>` (the Authorize button here sets it).
Roles, each including the ones before it: {', '.join(f'`{r}`' for r in ROLES)}.

- `reader` (rescue teams): survivors, sightings, coverage, damage, alerts, UAVs. Never face encodings.
- `responder`: also acknowledges and resolves alerts.
- `admin`: also uploads / downloads models, registers alert webhooks (`/webhooks`) and may read a survivor's
  face encoding (`GET /survivors/{{id}}?include_encoding=true`).

**Priority**: each survivor carries a rescue priority in [0, 1] (higher = more urgent), recomputed by the
ingestion side (`services.db.priority`) as a weighted sum of four terms in [0, 1]: distress shown by the
smoothed emotion (fear, sadness, anger above neutral and happy), time since the last sighting (saturating),
immobility (seen in place for a while: maybe trapped or injured) and nearness to severely damaged buildings.
A survivor whose priority crosses the alert threshold gets an alert.
`GET /survivors` lists the most urgent first by default.

Data is for the service's mission unless `?mission=` names another. Errors carry a reason in `detail`.
"""


class _Guard:
    """Pure ASGI middleware: request metrics, body-size limits, and 503 instead of any 500.

    It sits outside FastAPI's exception handling, so it sees the final status of every response, and
    inside Starlette's server-error middleware, so an exception caught here is answered (and logged)
    once, never turned into a 500.
    """

    def __init__(self, app: Any, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        is_upload = scope["method"] == "PUT" and scope["path"].startswith("/models/")
        limit = routes_models.MAX_MODEL_BYTES if is_upload else MAX_JSON_BYTES
        state = {"status": 0, "received": 0}

        async def send_wrapper(message: dict) -> None:
            if message["type"] == "http.response.start":
                state["status"] = message["status"]
            await send(message)

        async def receive_wrapper() -> dict:
            message = await receive()
            if message["type"] == "http.request":
                state["received"] += len(message.get("body", b""))
                if state["received"] > limit:  # FastAPI passes an HTTPException from here through
                    raise HTTPException(413, detail=f"request body larger than {limit} bytes")
            return message

        try:
            length = dict(scope.get("headers") or ()).get(b"content-length")
            if length is not None and length.isdigit() and int(length) > limit:
                response = JSONResponse({"detail": f"request body larger than {limit} bytes"}, 413)
                await response(scope, receive, send_wrapper)
            else:
                await self.app(scope, receive_wrapper, send_wrapper)
        except Exception as exc:
            log.exception("unhandled error in %s %s", scope["method"], scope["path"])
            if state["status"] == 0:
                response = JSONResponse({"detail": f"internal error: {type(exc).__name__}"}, 503)
                await response(scope, receive, send_wrapper)
        finally:
            route = getattr(scope.get("route"), "path", "<unmatched>")
            self.metrics.observe(scope["method"], route, state["status"] or 503,
                                 (time.perf_counter() - start) * 1000.0)


def _db_reason(exc: SQLAlchemyError) -> str:
    orig = getattr(exc, "orig", None) or exc
    return str(orig).strip().splitlines()[0][:200] if str(orig).strip() else type(orig).__name__


async def _operational_error(_request: Request, exc: Exception) -> JSONResponse:
    log.warning("database unavailable: %s", exc)
    assert isinstance(exc, SQLAlchemyError)
    return JSONResponse({"detail": f"database unavailable, retry later: {_db_reason(exc)}"}, 503,
                        headers={"Retry-After": "1"})


class _AsciiJSON(JSONResponse):
    """JSON with every non-ASCII character escaped: a lone surrogate a client sent (valid in a JSON
    string, not in UTF-8) is echoed back as ``\\udXXX`` instead of failing to encode."""

    def render(self, content: Any) -> bytes:
        return json.dumps(content, ensure_ascii=True, separators=(",", ":")).encode("ascii")


async def _not_allowed(request: Request, exc: Exception) -> Response:
    """Starlette's 405 names the methods of the first route that matched the path only; a path served by
    two routes (``GET`` and ``POST /webhooks``) must list both in ``Allow``: taken from the OpenAPI paths."""
    from fastapi.exception_handlers import http_exception_handler

    assert isinstance(exc, StarletteHTTPException)
    if exc.status_code == 405:
        for pattern, methods in _path_methods(request.app):
            if pattern.fullmatch(request.url.path):
                exc.headers = {**(exc.headers or {}), "Allow": ", ".join(methods)}
                break
    return await http_exception_handler(request, exc)


def _path_methods(app: FastAPI) -> list[tuple[re.Pattern, list[str]]]:
    """Each documented path with more than one method, as a regex, and its methods (HEAD with GET)."""
    cached = getattr(app.state, "path_methods", None)
    if cached is None:
        cached = []
        for path, ops in app.openapi()["paths"].items():
            methods = {m.upper() for m in ops} & {"GET", "POST", "PUT", "DELETE", "PATCH"}
            if len(methods) > 1:
                regex = re.compile(re.sub(r"\\{[^}]+\\}", "[^/]+", re.escape(path)))
                cached.append((regex, sorted(methods | ({"HEAD"} if "GET" in methods else set()))))
        app.state.path_methods = cached
    return cached


async def _invalid_request(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    return _AsciiJSON({"detail": jsonable_encoder(exc.errors())}, 422)


def _health_routes(app: FastAPI) -> None:
    @app.get("/healthz", tags=["health"], summary="Liveness: the process answers")
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"], summary="Readiness: ingestion ready and the database answers",
             responses={503: {"description": "not ready, with a reason"}})
    def readyz(request: Request) -> JSONResponse:
        ok, reason = True, ""
        ready = request.app.state.ready
        if ready is not None:
            try:
                ok, reason = ready()
            except Exception as exc:  # a broken probe means not ready, not a crash
                ok, reason = False, f"readiness check failed: {type(exc).__name__}: {exc}"
        if ok:
            try:
                with request.app.state.sessions() as session:
                    session.execute(text("SELECT 1"))
            except SQLAlchemyError as exc:
                ok, reason = False, f"database: {_db_reason(exc)}"
        body: dict[str, Any] = {"ready": True} if ok else {"ready": False, "reason": reason or "not ready"}
        return JSONResponse(body, 200 if ok else 503)

    @app.get("/metrics", tags=["health"], response_class=Response, summary="Prometheus metrics (text 0.0.4)")
    def metrics(request: Request) -> Response:
        extra: dict[str, float | int] = {}
        stats = request.app.state.stats
        if stats is not None:
            try:
                extra = dict(stats())
            except Exception:
                log.exception("stats() failed while rendering /metrics")
                extra = {"stats_errors": 1}
        extra.update(request.app.state.cache_stats)
        extra.update(request.app.state.events.stats())
        return Response(request.app.state.metrics.render(extra), media_type=CONTENT_TYPE)


def create_app(sessions: sessionmaker, mission: str, auth: AuthConfig, *,
               stats: Callable[[], dict] | None = None,
               ready: Callable[[], tuple[bool, str]] | None = None,
               cors_origins: tuple[str, ...] = (), cache_s: float = 0.5, georef: Georef | None = None,
               events: events_mod.EventHub | None = None, webhooks: Notifier | None = None) -> FastAPI:
    """The REST API over ``sessions`` for ``mission`` (the default of every ``?mission=``).

    ``stats`` feeds extra ``dreus_db_<key>`` gauges into ``/metrics``; ``ready`` is asked by ``/readyz``
    (``(False, reason)`` makes it 503); ``cors_origins`` opens CORS to exactly those origins;
    ``cache_s``: list responses may be served this old from memory (``cache.py``; 0: never);
    ``georef``: where the grid lies on Earth, for the WGS84 exports (``geo.py``; default: null island);
    ``events``: the hub ``/events`` streams from (``events.py``), which the ingestion publishes to (default:
    a hub of the app's own, fed by its alert transitions only);
    ``webhooks``: queues alert transitions for the registered webhooks (``webhooks.py``; None: registering
    one is a 409, as on a database without a dispatcher).
    """
    if not isinstance(auth, AuthConfig):
        raise TypeError("auth must be an AuthConfig (the API never starts without tokens)")
    # FastAPI's OpenTelemetry hooks cost ~0.5 ms of CPU a request even with no exporter, a tenth of the
    # latency budget of GET /survivors; /metrics covers what this service needs, so they are off.
    # docs_url=None: FastAPI's own page loads Swagger UI from a CDN; web.add_pages serves it offline
    app = FastAPI(title="DREUS swarm database", description=DESCRIPTION, version="1", docs_url=None,
                  redoc_url=None, telemetry={"tracing": False, "metrics": False, "logs": False,
                                             "operation_spans": False})
    app.state.sessions = sessions
    app.state.mission = mission
    app.state.georef = georef if georef is not None else Georef()
    app.state.events = events if events is not None else events_mod.EventHub()
    app.state.auth = auth
    app.state.webhooks = webhooks
    app.state.stats = stats
    app.state.ready = ready
    app.state.metrics = Metrics()
    app.state.cache_stats = {}
    app.add_exception_handler(OperationalError, _operational_error)
    app.add_exception_handler(RequestValidationError, _invalid_request)
    app.add_exception_handler(StarletteHTTPException, _not_allowed)
    app.include_router(routes_data.router)
    app.include_router(routes_alerts.router)
    app.include_router(routes_models.router)
    app.include_router(routes_webhooks.router)
    app.include_router(events_mod.router)
    _health_routes(app)
    web.add_pages(app)
    if cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=list(cors_origins),
                           allow_methods=["GET", "POST", "PUT", "DELETE"],
                           allow_headers=["Authorization", "Content-Type"],
                           expose_headers=["X-Total-Count", "X-Content-SHA256"])
    app.add_middleware(ResponseCache, auth=auth, ttl_s=cache_s, stats=app.state.cache_stats)
    app.add_middleware(_Guard, metrics=app.state.metrics)  # added last: outermost of the user middleware
    return app

