"""The database's pages for people: the rescue console at ``/`` and the OpenAPI page at ``/docs``, offline.

The console (``static/console/``: one HTML page, one script, one stylesheet, no framework) asks for a
token, keeps it in the tab's ``sessionStorage`` (never in a URL, never in ``localStorage``), and shows
from the REST API: a canvas map of the grid (cells by how long since they were seen, buildings by
damage severity, UAVs and their trails, survivors coloured by priority, open alerts ringed), the active
alerts most urgent first with acknowledge / resolve and a note (disabled, with the reason, for a
reader), the survivors most urgent first, a survivor's panel with its sightings over time and its latest
face (fetched with the token and shown from a ``blob:`` URL; responders and admins only), and the
mission's health (``/readyz``, ``/metrics``: ingest queue, rate, refusals). It refetches only when
``/events`` (``events.py``) says something changed: no polling loop. Every text from the database
(alert notes above all) goes into the page by ``textContent``, never as HTML.

FastAPI's own ``/docs`` loads Swagger UI's script and styles from a public CDN, so on a ground station
cut off from the internet (as after a collapse) it is a blank page. Here every asset ships in the
package (``services/db/static/``, vendored from the ``swagger-ui-dist`` npm package, Apache-2.0: its
LICENSE and NOTICE are beside it) and is served from ``/static/`` by Starlette's ``StaticFiles``.

Security of the pages:

- no inline script: the page's own set-up is a file (``static/docs-init.js``), so the
  Content-Security-Policy allows scripts from this origin only (``script-src 'self'``), no ``eval``;
- nothing from another origin at all (``default-src 'none'`` and each kind opened to ``'self'``); the
  only relaxation is ``style-src 'unsafe-inline'`` on ``/docs``, which Swagger UI's rendering needs
  and which cannot run code;
- ``X-Content-Type-Options: nosniff``, ``Referrer-Policy: no-referrer`` and ``frame-ancestors 'none'``
  (no framing, so no click-jacking of the Authorize button).

The bearer scheme is declared by ``services.db.auth.BEARER`` (FastAPI's ``HTTPBearer``), so the
page's Authorize button sends ``Authorization: Bearer <token>`` on every protected route.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import HTMLResponse
from starlette.responses import Response
from starlette.staticfiles import StaticFiles
from starlette.types import Scope

STATIC_DIR = Path(__file__).with_name("static")
STATIC_URL = "/static"

#: the console's policy: nothing inline at all, nothing from another origin; ``blob:`` images are the survivor's
#: face, which the script fetches with the token (an ``<img src>`` cannot send the header) and shows from memory
CONSOLE_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
               "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
#: the policy of ``/docs``: Swagger UI's React rendering sets inline styles, nothing else is relaxed
DOCS_CSP = ("default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
            "font-src 'self'; connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
PAGE_HEADERS = {"X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer", "Cache-Control": "no-store"}

_DOCS_HTML = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title} - API</title>
<link rel="icon" type="image/png" href="static/swagger/favicon-32x32.png">
<link rel="stylesheet" href="static/swagger/swagger-ui.css">
</head>
<body>
<div id="swagger-ui" data-openapi-url="{openapi_url}"></div>
<script src="static/swagger/swagger-ui-bundle.js"></script>
<script src="static/docs-init.js"></script>
</body>
</html>
"""


class _Assets(StaticFiles):
    """``StaticFiles`` with ``nosniff`` on every answer, and a short cache (the package can be upgraded)."""

    async def get_response(self, path: str, scope: Scope) -> Response:
        response = await super().get_response(path, scope)
        response.headers["X-Content-Type-Options"] = "nosniff"
        if response.status_code == 200:
            response.headers["Cache-Control"] = "public, max-age=3600"
        return response


def add_pages(app: FastAPI) -> None:
    """``/`` (the rescue console), ``/docs`` (Swagger UI, offline) and ``/static/`` (their assets) on ``app``.

    ``app`` must have been made with ``docs_url=None`` (FastAPI's own page would load from a CDN).
    The paths are relative (``static/...``, ``openapi.json``), so the page also works behind a proxy
    that serves the API under a prefix.
    """
    if app.docs_url is not None:
        raise ValueError("create the app with docs_url=None: FastAPI's own /docs loads Swagger UI from a CDN")
    openapi_url = (app.openapi_url or "/openapi.json").lstrip("/")
    html = _DOCS_HTML.format(title=app.title, openapi_url=openapi_url)

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return HTMLResponse(html, headers={**PAGE_HEADERS, "Content-Security-Policy": DOCS_CSP})

    console = (STATIC_DIR / "console" / "index.html").read_text()

    @app.get("/", include_in_schema=False)
    def console_page() -> HTMLResponse:
        return HTMLResponse(console, headers={**PAGE_HEADERS, "Content-Security-Policy": CONSOLE_CSP})

    app.mount(STATIC_URL, _Assets(directory=STATIC_DIR), name="static")
