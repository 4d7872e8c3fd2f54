"""The database's pages work offline: /docs loads only assets shipped in the package, under a strict CSP."""

from __future__ import annotations

from urllib.parse import urljoin, urlsplit

import httpx
import pytest
from browser import PageRefs, chromium, dump_dom, policy
from conftest import skip_unless_required
from db_fixtures import AUTH, READER_TOKEN, bearer, populate, serve

from services.db.api import create_app
from services.db.engine import open_db
from services.db.web import STATIC_DIR


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    _, sessions = open_db(f"sqlite:///{tmp_path_factory.mktemp('db') / 'web.sqlite'}")
    populate(sessions, "m1", 40, 100, seed=4)
    with serve(create_app(sessions, "m1", AUTH)) as url:
        yield url


def test_docs_references_only_local_assets_that_answer(server):
    r = httpx.get(server + "/docs")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "http://" not in r.text and "https://" not in r.text and "//cdn" not in r.text
    refs = PageRefs()
    refs.feed(r.text)
    assert not any(s.strip() for s in refs.inline_scripts) and not refs.handlers  # no inline code at all
    assert len(refs.urls) >= 4, refs.urls  # the icon, the stylesheet, Swagger UI and its set-up
    kinds = {}
    for ref in refs.urls:
        absolute = urljoin(server + "/docs", ref)
        assert urlsplit(absolute).netloc == urlsplit(server).netloc, ref  # same origin: nothing from a CDN
        got = httpx.get(absolute)  # no token: the page must load before anyone logs in
        assert got.status_code == 200, (ref, got.status_code)
        assert got.headers["x-content-type-options"] == "nosniff"
        kinds[ref.rsplit("/", 1)[-1]] = got
    bundle = kinds["swagger-ui-bundle.js"]
    assert "SwaggerUIBundle" in bundle.text and len(bundle.content) > 10**6
    assert bundle.headers["content-type"].startswith("text/javascript")
    assert kinds["swagger-ui.css"].headers["content-type"].startswith("text/css")
    assert ".swagger-ui" in kinds["swagger-ui.css"].text
    assert "openapi.json" in r.text and "validatorUrl: null" in kinds["docs-init.js"].text
    # the served files are the shipped ones, and Swagger UI's licence ships beside them
    assert bundle.content == (STATIC_DIR / "swagger" / "swagger-ui-bundle.js").read_bytes()
    assert "Apache License" in (STATIC_DIR / "swagger" / "LICENSE").read_text()


def test_docs_has_a_strict_content_securitypolicy(server):
    r = httpx.get(server + "/docs")
    csp = policy(r.headers["content-security-policy"])
    assert csp["default-src"] == ["'none'"] and csp["script-src"] == ["'self'"]  # no inline, no eval, no CDN
    assert csp["frame-ancestors"] == ["'none'"] and csp["base-uri"] == ["'none'"]
    assert not any(v.startswith(("http", "*")) for values in csp.values() for v in values)
    assert r.headers["x-content-type-options"] == "nosniff" and r.headers["referrer-policy"] == "no-referrer"


@pytest.mark.parametrize("path", ["/static/../api.py", "/static/%2e%2e/api.py", "/static/swagger/../../auth.py",
                                  "/static/nothing.js", "/static/"])
def test_static_serves_nothing_outside_its_folder(server, path):
    r = httpx.get(server + path)
    assert r.status_code == 404 and "ROLES" not in r.text


def test_openapi_declares_the_bearer_scheme_the_authorize_button_uses(server):
    spec = httpx.get(server + "/openapi.json").json()
    (name, scheme), = spec["components"]["securitySchemes"].items()
    assert scheme == {**scheme, "type": "http", "scheme": "bearer"}
    protected = {p: ops for p, ops in spec["paths"].items() if p not in {"/healthz", "/readyz", "/metrics"}}
    assert "/survivors" in protected and "/alerts/{alert_id}/ack" in protected
    for path, ops in protected.items():
        for method, op in ops.items():
            assert op["security"] == [{name: []}], (method, path)
    for path in ("/healthz", "/readyz", "/metrics"):
        assert "security" not in spec["paths"][path]["get"]
    assert "/docs" not in spec["paths"] and not any(p.startswith("/static") for p in spec["paths"])
    # what Swagger UI sends after Authorize is exactly what the routes accept; the errors stay the same
    assert httpx.get(server + "/survivors", headers=bearer(READER_TOKEN)).status_code == 200
    r = httpx.get(server + "/survivors")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert r.json()["detail"].startswith("missing Authorization header")


def test_docs_renders_the_routes_in_chromium_with_the_network_cut_off(server, tmp_path):
    exe, why = chromium()
    if exe is None:
        skip_unless_required("chromium", why)
    dom, log = dump_dom(server + "/docs", tmp_path / "profile")
    for path in ("/survivors", "/alerts/{alert_id}/ack", "/coverage", "/healthz"):
        assert f'data-path="{path}"' in dom, path  # Swagger UI ran and drew the operations from openapi.json
    assert "btn authorize" in dom  # the bearer scheme gives the Authorize button
    assert "Content Security Policy" not in log and "Refused to" not in log, log[-2000:]
