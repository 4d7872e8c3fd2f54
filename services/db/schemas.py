"""Pydantic models of what the REST API answers and accepts.

They are separate from the tables (``models.py``) on purpose: a table may grow a column that no rescue
team should see, and a response must not pick it up by accident. The face encoding is the case in point:
:class:`SurvivorOut` says whether one exists (``has_encoding``) and carries it only when the API fills it
in, which it does for an admin who asks, never in a list.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Generic, TypeVar

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

T = TypeVar("T")

#: the largest id or offset a client may send: SQLite's INTEGER is 64-bit signed
MAX_ROW_ID = 2**63 - 1


def _encodable(text: str | None) -> str | None:
    """Refuse text that UTF-8 cannot hold (a lone surrogate, valid as a JSON escape): stored, it
    would fail in the database driver instead of in validation."""
    if text is not None:
        try:
            text.encode("utf-8")
        except UnicodeEncodeError as exc:
            raise ValueError(f"not valid Unicode text at character {exc.start}") from None
    return text

def _utc(value: datetime | None) -> datetime | None:
    """SQLite hands timestamps back without their zone; every timestamp the database writes is UTC."""
    return value.replace(tzinfo=UTC) if value is not None and value.tzinfo is None else value


Timestamp = Annotated[datetime | None, AfterValidator(_utc)]


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class SurvivorOut(_Out):
    id: int
    mission: str
    first_seen_s: float = Field(description="world time of the first sighting, s")
    last_seen_s: float = Field(description="world time of the latest sighting, s")
    last_reacq_s: float = Field(description="world time position/emotion were last updated, s")
    x: float = Field(description="last known position, cells")
    y: float
    first_x: float
    first_y: float
    max_disp: float = Field(description="farthest distance from the first position, cells")
    sightings: int
    reacquaintances: int
    emotion: str = Field(description="dominant emotion, or 'unknown'")
    emotion_scores: list[float] | None = None
    priority: float = Field(description="rescue priority in [0, 1], higher first")
    status: str
    has_encoding: bool = Field(description="whether a face encoding is stored")
    encoding: list[float] | None = Field(None, description="128 floats; admin only, on request")
    created_at: Timestamp = None


class SurvivorDetailOut(SurvivorOut):
    priority_terms: dict[str, float] | None = Field(
        None, description="the four weighted terms the priority sums (distress, unseen, immobile, near_severe), "
                          "at the mission's latest world time")


class SightingOut(_Out):
    write_id: str
    mission: str
    survivor_id: int
    uav_id: int
    tick: int
    time_s: float
    x: float
    y: float
    confidence: float
    emotion_scores: list[float] | None = None
    track_id: int
    matched_by: str = Field(description="new, track, face or position")
    face_distance: float | None = None
    reacquainted: bool
    received_at: Timestamp = None


class AlertOut(_Out):
    id: int
    mission: str
    survivor_id: int
    priority: float = Field(description="the survivor's priority when the alert was raised")
    state: str
    raised_at: Timestamp = None
    acknowledged_by: str | None = None
    acknowledged_at: Timestamp = None
    resolved_by: str | None = None
    resolved_at: Timestamp = None
    note: str = ""


class BuildingOut(_Out):
    mission: str
    building_id: int
    x: int
    y: int
    severity: str
    assessed_tick: int


class UavOut(_Out):
    mission: str
    uav_id: int
    tick: int
    episode: int
    x: int
    y: int
    z: int
    status: str
    collisions: int
    reward: float
    updated_at: Timestamp = None


class CoverageOut(BaseModel):
    mission: str
    episode: int
    tick: int = Field(description="the tick the map is computed at")
    size_x: int
    size_y: int
    covered: int = Field(description="cells covered at least once in the episode")
    cells_total: int
    coverage_pct: float
    map: list[list[float]] = Field(description="reward per cell: size_x rows of size_y values")


class ModelOut(_Out):
    name: str
    version: int
    sha256: str
    size: int
    created_at: Timestamp = None
    created_by: str


class MeOut(BaseModel):
    name: str = Field(description="the token's name (recorded on acknowledgements)")
    role: str = Field(description="reader, responder or admin")


class ErrorOut(BaseModel):
    """Every error's body: a reason a person can read, or (422) the list of what failed validation."""

    detail: str | list[dict] = Field(description="why the request failed")


def errors(*codes: int) -> dict[int, dict]:
    """OpenAPI ``responses`` for these error statuses, each with the one error body."""
    text = {400: "the request cannot be answered as asked, or its body cannot be parsed (the reason says which)",
            401: "no token, or an unknown one (WWW-Authenticate: Bearer)", 403: "the token's role is too low",
            404: "no such row in this mission", 409: "the row's state forbids it (retry or read it first)",
            413: "the body is over the size limit", 422: "a parameter or the body is invalid",
            503: "the database is unavailable (Retry-After)"}
    return {c: {"model": ErrorOut, "description": text[c]} for c in codes}


class Page(BaseModel, Generic[T]):
    items: list[T]
    total: int = Field(description="rows matching the filters, over all pages")
    limit: int
    offset: int


class _NoteBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    note: Annotated[str | None, AfterValidator(_encodable)] = Field(
        None, max_length=500, description="free text kept on the alert")


class AckBody(_NoteBody):
    pass


class ResolveBody(_NoteBody):
    pass
