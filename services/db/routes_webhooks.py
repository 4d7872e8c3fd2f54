"""REST routes for alert webhooks (admin only): register, list, read one with its delivery state, delete.

A hook's secret is made here (``secrets.token_urlsafe(32)``), returned once by the ``POST`` that registers
it and never again: keep it on the receiver, which checks each delivery's ``X-Dreus-Signature-256``
(``services/db/webhooks.py`` says how). A URL must be ``http`` or ``https`` with a host, no user
name or password in it (the list shows URLs to every admin) and no fragment; anything else is a 422
with the reason.
"""

from __future__ import annotations

import secrets
from datetime import datetime
from typing import Annotated
from urllib.parse import urlsplit

from fastapi import APIRouter, HTTPException, Request, Response
from pydantic import AfterValidator, BaseModel, ConfigDict, Field
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from services.db.models import Webhook, WebhookFailed, WebhookLedger, WebhookOutbox
from services.db.routes_data import Admin, Db, RowId
from services.db.schemas import errors
from services.db.webhooks import hook_key

MAX_HOOKS = 50
#: what the OpenAPI document promises is accepted (every match passes ``_check_url``; the check itself gives the
#: reasons, so the pattern is documented, not enforced): http(s), a host name or IPv4 address, a port 1-65535
_PORT = r"(6553[0-5]|655[0-2][0-9]|65[0-4][0-9]{2}|6[0-4][0-9]{3}|[1-5][0-9]{4}|[1-9][0-9]{0,3})"
URL_PATTERN = rf"^https?://[A-Za-z0-9][A-Za-z0-9.-]{{0,252}}(:{_PORT})?(/[!-\"$-~]*)?$"

router = APIRouter(tags=["webhooks"], responses=errors(401, 403, 422, 503))


def _check_url(url: str) -> str:
    if any(ord(c) < 33 or ord(c) == 127 for c in url):
        raise ValueError("the URL has a space or a control character")
    try:
        parts = urlsplit(url)
        port = parts.port  # a port that is not a number in range raises here
    except ValueError as exc:
        raise ValueError(f"not a URL: {exc}") from None
    if parts.scheme not in ("http", "https"):
        raise ValueError(f"the scheme must be http or https, not {parts.scheme or 'none'!r}")
    if not parts.hostname:
        raise ValueError("the URL has no host")
    if parts.username is not None or parts.password is not None:
        raise ValueError("no user name or password in the URL (every admin can list it): use the signature")
    if parts.fragment:
        raise ValueError("a fragment (#...) is never sent to the server: leave it out")
    if port == 0:
        raise ValueError("port 0 cannot be connected to")
    return url


class WebhookIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    url: Annotated[str, AfterValidator(_check_url)] = Field(max_length=2048, description="http(s) URL to POST to",
                                                            json_schema_extra={"pattern": URL_PATTERN})
    description: str = Field("", max_length=200, description="what the hook is for (free text)")


class WebhookOut(BaseModel):
    id: int
    url: str
    description: str
    created_by: str
    created_at: datetime
    pending: int = Field(description="deliveries queued or being retried")
    delivered: int = Field(description="deliveries the receiver answered with a 2xx")
    failed: int = Field(description="deliveries given up after the last retry")
    last_delivered_at: datetime | None
    last_error: str | None = Field(description="the most recent failed send's reason")
    last_error_at: datetime | None


class WebhookCreated(WebhookOut):
    secret: str = Field(description="HMAC-SHA256 key of the signatures: shown this once, keep it on the receiver")


def _out(session: Session, hook: Webhook) -> WebhookOut:
    key = hook_key(hook.id)
    pending = session.scalar(select(func.count()).select_from(WebhookOutbox).where(WebhookOutbox.key == key)) or 0
    failed = session.scalar(select(func.count()).select_from(WebhookFailed).where(WebhookFailed.key == key)) or 0
    ever = session.scalar(select(func.count()).select_from(WebhookLedger).where(WebhookLedger.key == key)) or 0
    return WebhookOut(id=hook.id, url=hook.url, description=hook.description, created_by=hook.created_by,
                      created_at=hook.created_at, pending=pending, failed=failed,
                      delivered=max(0, ever - pending - failed), last_delivered_at=hook.last_delivered_at,
                      last_error=hook.last_error, last_error_at=hook.last_error_at)


@router.post("/webhooks", status_code=201, response_model=WebhookCreated, responses=errors(400, 409, 413),
             summary="Register a URL told of every new, acknowledged and resolved alert (admin)")
def create_webhook(body: WebhookIn, principal: Admin, session: Db, request: Request) -> WebhookCreated:
    if request.app.state.webhooks is None:
        raise HTTPException(409, detail="webhooks need the SQLite database (this service has no dispatcher)")
    if (session.scalar(select(func.count()).select_from(Webhook)) or 0) >= MAX_HOOKS:
        raise HTTPException(409, detail=f"{MAX_HOOKS} webhooks already registered: delete one first")
    if session.scalar(select(Webhook.id).where(Webhook.url == body.url)) is not None:
        raise HTTPException(409, detail=f"{body.url} is already registered")
    hook = Webhook(url=body.url, description=body.description, secret=secrets.token_urlsafe(32),
                   created_by=principal.name)
    session.add(hook)
    session.commit()
    return WebhookCreated(**_out(session, hook).model_dump(), secret=hook.secret)


@router.get("/webhooks", response_model=list[WebhookOut],
            summary="Registered webhooks and their delivery state (admin)")
def list_webhooks(principal: Admin, session: Db) -> list[WebhookOut]:
    return [_out(session, h) for h in session.scalars(select(Webhook).order_by(Webhook.id))]


@router.get("/webhooks/{hook_id}", response_model=WebhookOut, responses=errors(404),
            summary="One webhook: pending, delivered and failed deliveries, the last error (admin)")
def get_webhook(hook_id: RowId, principal: Admin, session: Db) -> WebhookOut:
    hook = session.get(Webhook, hook_id)
    if hook is None:
        raise HTTPException(404, detail=f"no webhook {hook_id}")
    return _out(session, hook)


@router.delete("/webhooks/{hook_id}", status_code=204, response_class=Response, responses=errors(404),
               summary="Delete a webhook and its queued deliveries (admin)")
def delete_webhook(hook_id: RowId, principal: Admin, session: Db) -> Response:
    hook = session.get(Webhook, hook_id)
    if hook is None:
        raise HTTPException(404, detail=f"no webhook {hook_id}")
    key = hook_key(hook_id)
    for table in (WebhookOutbox, WebhookLedger, WebhookFailed):
        session.execute(delete(table).where(table.key == key))
    session.delete(hook)
    session.commit()
    return Response(status_code=204)
