"""The shared swarm database's tables (SQLAlchemy 2.x declarative); migrations are in ``migrations/``.

One database may hold several missions; every row names its mission. The tables and why they exist:

- ``missions``: the grid a mission's cell indices refer to, and how far its world clock has got;
- ``uavs``: each UAV's last reported state (last write wins, by tick);
- ``cells``: per mission and episode, every ground cell some camera covered: first / last tick and
  visits. The *current* reward of a cell changes every tick, so it is computed on read from
  ``last_tick`` (see ``coverage.py``), never stored stale;
- ``buildings`` + ``damage_assessments``: what was assessed, the latest severity on the building;
- ``survivors`` + ``sightings``: identified people and every sighting that identified them. The
  face encoding (512 bytes of float32) lives in ``survivor_encodings``, never in a reader's response;
- ``survivor_faces``: the latest face thumbnail of each survivor (a JPEG of at most 64 px a side and
  16 KiB, from a sighting's ``face_jpeg``): one row per survivor, replaced by a later sighting's, so it is
  bounded by the survivors, not the sightings. Personal data, served to responders and admins only;
- ``alerts``: survivors whose priority crossed the threshold, and who acknowledged / resolved them;
- ``models``: versioned blobs (face, emotion, DRL models) the ground station shares with the swarm;
- ``applied_writes``: every outbox ``write_id`` applied, so a resend is acked but not applied twice;
- ``dead_letters``: writes that valid on the bus still could not be applied (a constraint the
  sender could not know), kept with the reason and the payload instead of being lost or retried forever;
- ``webhooks``: URLs an admin registered to be told of alert transitions, with their signing secret;
- ``webhook_outbox`` (+ ``_ledger``, ``_failed``): the durable queue of webhook deliveries, in the exact
  layout of ``services.common.outbox.Outbox`` (which sends them), enqueued in the same transaction as
  the alert transition they announce (see ``webhooks.py``).
"""

from __future__ import annotations

from datetime import UTC, datetime

from sqlalchemy import JSON, Boolean, DateTime, Float, ForeignKey, Index, Integer, LargeBinary, String, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

SURVIVOR_STATUSES = ("located", "alerted", "responding", "resolved")
ALERT_STATES = ("open", "acknowledged", "resolved")
SEVERITIES = ("minor", "moderate", "severe")


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


class Mission(Base):
    __tablename__ = "missions"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    scenario: Mapped[str] = mapped_column(String(64), default="")
    size_x: Mapped[int] = mapped_column(Integer)
    size_y: Mapped[int] = mapped_column(Integer)
    cell_m: Mapped[float] = mapped_column(Float, default=10.0)
    initial_cell_reward: Mapped[float] = mapped_column(Float, default=10.0)
    last_tick: Mapped[int] = mapped_column(Integer, default=0)
    last_episode: Mapped[int] = mapped_column(Integer, default=0)
    last_time_s: Mapped[float] = mapped_column(Float, default=0.0)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Uav(Base):
    __tablename__ = "uavs"
    mission: Mapped[str] = mapped_column(ForeignKey("missions.id"), primary_key=True)
    uav_id: Mapped[int] = mapped_column(Integer, primary_key=True)
    tick: Mapped[int] = mapped_column(Integer)
    episode: Mapped[int] = mapped_column(Integer)
    x: Mapped[int] = mapped_column(Integer)
    y: Mapped[int] = mapped_column(Integer)
    z: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16))
    collisions: Mapped[int] = mapped_column(Integer, default=0)  # refused moves so far (sum over reports)
    reward: Mapped[float] = mapped_column(Float, default=0.0)  # of the last reported step
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Cell(Base):
    __tablename__ = "cells"
    mission: Mapped[str] = mapped_column(ForeignKey("missions.id"), primary_key=True)
    episode: Mapped[int] = mapped_column(Integer, primary_key=True)
    cell: Mapped[int] = mapped_column(Integer, primary_key=True)  # x * size_y + y
    first_tick: Mapped[int] = mapped_column(Integer)
    last_tick: Mapped[int] = mapped_column(Integer)
    visits: Mapped[int] = mapped_column(Integer, default=1)


class Building(Base):
    __tablename__ = "buildings"
    mission: Mapped[str] = mapped_column(ForeignKey("missions.id"), primary_key=True)
    building_id: Mapped[int] = mapped_column(Integer, primary_key=True)
    x: Mapped[int] = mapped_column(Integer)
    y: Mapped[int] = mapped_column(Integer)
    severity: Mapped[str] = mapped_column(String(16))
    assessed_tick: Mapped[int] = mapped_column(Integer)


class DamageAssessment(Base):
    __tablename__ = "damage_assessments"
    write_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    mission: Mapped[str] = mapped_column(String(64), index=True)
    building_id: Mapped[int] = mapped_column(Integer)
    severity: Mapped[str] = mapped_column(String(16))
    uav_id: Mapped[int] = mapped_column(Integer)
    tick: Mapped[int] = mapped_column(Integer)
    x: Mapped[int] = mapped_column(Integer)
    y: Mapped[int] = mapped_column(Integer)
    received_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Survivor(Base):
    __tablename__ = "survivors"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    mission: Mapped[str] = mapped_column(ForeignKey("missions.id"))
    first_seen_s: Mapped[float] = mapped_column(Float)
    last_seen_s: Mapped[float] = mapped_column(Float)
    last_reacq_s: Mapped[float] = mapped_column(Float)
    x: Mapped[float] = mapped_column(Float)
    y: Mapped[float] = mapped_column(Float)
    first_x: Mapped[float] = mapped_column(Float)
    first_y: Mapped[float] = mapped_column(Float)
    max_disp: Mapped[float] = mapped_column(Float, default=0.0)  # farthest from the first position, cells
    sightings: Mapped[int] = mapped_column(Integer, default=1)
    reacquaintances: Mapped[int] = mapped_column(Integer, default=0)
    emotion: Mapped[str] = mapped_column(String(16), default="unknown")  # dominant of emotion_scores
    emotion_scores: Mapped[list | None] = mapped_column(JSON, nullable=True)  # 7 smoothed probabilities
    priority: Mapped[float] = mapped_column(Float, default=0.0)
    status: Mapped[str] = mapped_column(String(16), default="located")
    has_encoding: Mapped[bool] = mapped_column(Boolean, default=False)  # the blob is in survivor_encodings
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    __table_args__ = (Index("survivors_mission_priority", "mission", "priority"),
                      Index("survivors_mission_last_seen", "mission", "last_seen_s"),
                      Index("survivors_mission_emotion", "mission", "emotion"),
                      Index("survivors_mission_status", "mission", "status"))


class SurvivorEncoding(Base):
    """A survivor's face encoding (128 float32, little-endian), in its own table: biometric data kept
    out of the rows that every list and count scans (5,000 survivors: 0.7 MB instead of 3.3 MB)."""

    __tablename__ = "survivor_encodings"
    survivor_id: Mapped[int] = mapped_column(ForeignKey("survivors.id"), primary_key=True)
    encoding: Mapped[bytes] = mapped_column(LargeBinary)


class SurvivorFace(Base):
    """A survivor's latest face thumbnail (JPEG), in its own table like the encoding: lists never touch it, and
    one row per survivor (the newest by world time wins) keeps it bounded (5,000 survivors: ~10 MB at ~2 KB)."""

    __tablename__ = "survivor_faces"
    survivor_id: Mapped[int] = mapped_column(ForeignKey("survivors.id"), primary_key=True)
    jpeg: Mapped[bytes] = mapped_column(LargeBinary)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    time_s: Mapped[float] = mapped_column(Float)  # world time of the sighting it came with
    uav_id: Mapped[int] = mapped_column(Integer)
    write_id: Mapped[str] = mapped_column(String(64))  # that sighting
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Sighting(Base):
    __tablename__ = "sightings"
    write_id: Mapped[str] = mapped_column(String(64), primary_key=True)  # the sender's unique id
    mission: Mapped[str] = mapped_column(String(64))
    survivor_id: Mapped[int] = mapped_column(ForeignKey("survivors.id"))
    uav_id: Mapped[int] = mapped_column(Integer)
    tick: Mapped[int] = mapped_column(Integer)
    time_s: Mapped[float] = mapped_column(Float)
    x: Mapped[float] = mapped_column(Float)
    y: Mapped[float] = mapped_column(Float)
    confidence: Mapped[float] = mapped_column(Float)
    emotion_scores: Mapped[list | None] = mapped_column(JSON, nullable=True)
    track_id: Mapped[int] = mapped_column(Integer, default=0)
    matched_by: Mapped[str] = mapped_column(String(16))  # new, track, face or position
    face_distance: Mapped[float | None] = mapped_column(Float, nullable=True)
    reacquainted: Mapped[bool] = mapped_column(Boolean, default=False)
    received_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    __table_args__ = (Index("sightings_survivor_time", "survivor_id", "time_s"),)


class Alert(Base):
    __tablename__ = "alerts"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    mission: Mapped[str] = mapped_column(String(64))
    survivor_id: Mapped[int] = mapped_column(ForeignKey("survivors.id"), index=True)
    priority: Mapped[float] = mapped_column(Float)  # when raised
    state: Mapped[str] = mapped_column(String(16), default="open")
    raised_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    acknowledged_by: Mapped[str | None] = mapped_column(String(64), nullable=True)
    acknowledged_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    resolved_by: Mapped[str | None] = mapped_column(String(64), nullable=True)
    resolved_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    note: Mapped[str] = mapped_column(String(500), default="")

    __table_args__ = (Index("alerts_mission_state", "mission", "state"),)


class Model(Base):
    __tablename__ = "models"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(64))
    version: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64))
    size: Mapped[int] = mapped_column(Integer)
    content: Mapped[bytes] = mapped_column(LargeBinary)
    created_by: Mapped[str] = mapped_column(String(64), default="")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)

    __table_args__ = (UniqueConstraint("name", "version", name="models_name_version"),)


class AppliedWrite(Base):
    __tablename__ = "applied_writes"
    write_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))  # sighting, cells or damage
    applied_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class DeadLetter(Base):
    __tablename__ = "dead_letters"
    write_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    sender: Mapped[str] = mapped_column(String(130))
    reason: Mapped[str] = mapped_column(String(1000))
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    received_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Webhook(Base):
    """A URL told of every new, acknowledged and resolved alert (``webhooks.py``). The secret signs each
    delivery (HMAC-SHA256), so it is kept as it is: shown once at registration, never in a response after."""

    __tablename__ = "webhooks"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    url: Mapped[str] = mapped_column(String(2048))
    secret: Mapped[str] = mapped_column(String(128))
    description: Mapped[str] = mapped_column(String(200), default="")
    created_by: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    last_delivered_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    last_error: Mapped[str | None] = mapped_column(String(1000), nullable=True)
    last_error_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class WebhookOutbox(Base):
    """Deliveries not yet acknowledged by their receiver: ``Outbox``'s queue table, named ``webhook_outbox``."""

    __tablename__ = "webhook_outbox"
    write_id: Mapped[str] = mapped_column(String(128), primary_key=True)  # "<hook>-<alert>-<event>"
    key: Mapped[str] = mapped_column(String(64))  # "hook/<id>"
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    created: Mapped[float] = mapped_column(Float)  # wall clock
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    next_try: Mapped[float] = mapped_column(Float)  # on the monotonic clock (every entry is due again on open)

    __table_args__ = (Index("webhook_outbox_next_try", "next_try"),)


class WebhookLedger(Base):
    """Every delivery ever enqueued (id and hook, no payload): delivered = ledger - pending - failed."""

    __tablename__ = "webhook_outbox_ledger"
    write_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    key: Mapped[str] = mapped_column(String(64))
    created: Mapped[float] = mapped_column(Float)

    __table_args__ = (Index("webhook_outbox_ledger_key", "key"), {"sqlite_with_rowid": False})


class WebhookFailed(Base):
    """Deliveries given up after the last retry, with the last error."""

    __tablename__ = "webhook_outbox_failed"
    write_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    key: Mapped[str] = mapped_column(String(64))
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    attempts: Mapped[int] = mapped_column(Integer)
    error: Mapped[str] = mapped_column(String(1000))
    failed: Mapped[float] = mapped_column(Float)
