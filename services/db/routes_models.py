"""REST routes for versioned model blobs (admin only): upload, latest metadata, download.

A model is uploaded as the raw request body, not as multipart or JSON: it is one opaque blob (face,
emotion or DRL weights), and base64 would cost a third more bytes on a link the swarm shares. The body
is streamed to a spooled temporary file with a hard cap (:data:`MAX_MODEL_BYTES`); the API's middleware
also refuses an oversized ``Content-Length`` before a byte is read. Versions are ``previous max + 1`` per name; two
uploads racing for the same version meet the ``(name, version)`` unique constraint and the loser retries.
"""

from __future__ import annotations

import hashlib
import tempfile
from dataclasses import dataclass
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Path, Request, Response
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import load_only

from services.common.memory import release_freed_memory
from services.db.auth import Principal
from services.db.models import Model
from services.db.routes_data import Admin, Db
from services.db.schemas import MAX_ROW_ID, ModelOut, errors

MAX_MODEL_BYTES = 256 * 1024 * 1024
NAME_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
_RETRIES = 5

router = APIRouter(tags=["models"], responses=errors(401, 403, 422, 503))
ModelName = Annotated[str, Path(pattern=NAME_PATTERN, description="1-64 of A-Z a-z 0-9 _ . -")]
_META = load_only(Model.name, Model.version, Model.sha256, Model.size, Model.created_at, Model.created_by)


@dataclass(frozen=True)
class _Upload:
    content: bytes
    sha256: str


async def _model_body(request: Request) -> _Upload:
    """The raw request body, at most MAX_MODEL_BYTES (else 413), non-empty (else 422).

    Streamed into a spooled temporary file (memory up to 1 MB, then disk) and hashed as it arrives,
    so a refused upload (chunked, with no Content-Length to refuse it early) never sits in memory;
    after an upload the freed heap is handed back to the system.
    """
    digest, size = hashlib.sha256(), 0
    with tempfile.SpooledTemporaryFile(max_size=1 << 20) as spool:
        async for chunk in request.stream():
            size += len(chunk)
            if size > MAX_MODEL_BYTES:
                raise HTTPException(413, detail=f"model larger than {MAX_MODEL_BYTES} bytes")
            digest.update(chunk)
            spool.write(chunk)
        if size == 0:
            raise HTTPException(422, detail="empty model: send the model's bytes as the request body")
        spool.seek(0)
        return _Upload(spool.read(), digest.hexdigest())


_BODY_DOC = {"requestBody": {"required": True, "description": "the model's bytes",
                             "content": {"application/octet-stream": {"schema": {"type": "string",
                                                                                   "format": "binary",
                                                                                   "minLength": 1}}}}}


@router.put("/models/{name}", status_code=201, response_model=ModelOut, openapi_extra=_BODY_DOC,
            responses=errors(409, 413),
            summary="Upload a new version of a model (admin)")
def put_model(name: ModelName, principal: Admin, upload: Annotated[_Upload, Depends(_model_body)],
              session: Db, request: Request) -> ModelOut:
    try:
        out = _store(name, principal, upload, session)
        request.app.state.events.publish("model", {"name": out.name, "version": out.version}, role="admin")
        return out
    finally:
        del upload
        release_freed_memory()


def _store(name: str, principal: Principal, upload: _Upload, session) -> ModelOut:
    content, digest = upload.content, upload.sha256
    for _ in range(_RETRIES):
        latest = session.scalar(select(func.max(Model.version)).where(Model.name == name)) or 0
        row = Model(name=name, version=latest + 1, sha256=digest, size=len(content), content=content,
                    created_by=principal.name)
        session.add(row)
        try:
            session.commit()
        except IntegrityError:  # a concurrent upload took this version: read the max again
            session.rollback()
            continue
        return ModelOut.model_validate(row)
    raise HTTPException(409, detail=f"model {name!r}: concurrent uploads kept taking the next version; retry")


@router.get("/models/{name}/latest", response_model=ModelOut, summary="Latest version's metadata (admin)",
            responses=errors(404))
def latest_model(name: ModelName, principal: Admin, session: Db) -> ModelOut:
    row = session.scalars(select(Model).options(_META).where(Model.name == name)
                          .order_by(Model.version.desc()).limit(1)).first()
    if row is None:
        raise HTTPException(404, detail=f"no model named {name!r}")
    return ModelOut.model_validate(row)


@router.get("/models/{name}/{version}/content", response_class=Response, summary="A version's bytes (admin)",
            responses={**errors(404), 200: {"content": {"application/octet-stream": {}},
                             "headers": {"X-Content-SHA256": {"description": "hex SHA-256 of the body"}}}})
def model_content(name: ModelName, version: Annotated[int, Path(ge=1, le=MAX_ROW_ID)], principal: Admin,
                  session: Db) -> Response:
    row = session.scalars(select(Model).where(Model.name == name, Model.version == version)).first()
    if row is None:
        raise HTTPException(404, detail=f"no model {name!r} version {version}")
    return Response(row.content, media_type="application/octet-stream", headers={"X-Content-SHA256": row.sha256})
