"""Property-based fuzzing of the whole REST API with schemathesis, against a real uvicorn and a
real SQLite file: for every operation, every role and no token, generated valid and invalid
requests never get a 5xx and every response conforms to the documented schema (all checks)."""

from __future__ import annotations

import pytest
import schemathesis
from db_fixtures import ADMIN_TOKEN, AUTH, READER_TOKEN, RESPONDER_TOKEN, bearer, populate, serve
from hypothesis import HealthCheck, settings
from schemathesis.core.parameters import ParameterLocation
from sqlalchemy.orm import sessionmaker

from services.db.api import create_app
from services.db.engine import open_db

ROLES = {"anonymous": {}, "reader": bearer(READER_TOKEN), "responder": bearer(RESPONDER_TOKEN),
         "admin": bearer(ADMIN_TOKEN)}


@pytest.fixture(scope="module")
def api_url(tmp_path_factory):
    _, sessions = open_db(f"sqlite:///{tmp_path_factory.mktemp('fuzz') / 'api.sqlite'}")
    populate(sessions, "m1", 200, 2000, seed=4)
    with serve(create_app(sessions, "m1", AUTH)) as url:
        yield url


# the document, from an app over an unbound session factory (it needs no database to describe itself);
# the requests go to the served app of ``api_url``, which has the same routes and data behind them.
# /events is an endless stream, which a request-response fuzzer would wait on forever: its auth, its
# refusals and its events are tested in test_db_console.py
schema = schemathesis.openapi.from_dict(create_app(sessionmaker(), "m1", AUTH).openapi()).exclude(path="/events")


@schema.parametrize()
@settings(max_examples=12, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_no_request_gets_a_5xx_and_every_answer_is_documented(case, api_url):
    if case.meta is not None and case.meta.is_negative_at(ParameterLocation.HEADER):
        # the headers are what this case breaks (Authorization left out or mangled): a role's token would
        # undo that and the check that invalid requests are refused would fail on a request made valid
        case.call_and_validate(base_url=api_url)
        return
    for headers in ROLES.values():  # the same request as every role, and with no token
        case.call_and_validate(base_url=api_url, headers=headers)
