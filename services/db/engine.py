"""Opening the database: the engine, SQLite's durability settings, and migrations to the latest schema.

The URL is any SQLAlchemy URL: ``sqlite:///runs/dreus.sqlite`` (the default, one file, one host)
or ``postgresql+psycopg://user:pass@host/dreus`` for a multi-host ground station.

SQLite durability (argued in docs/ARCHITECTURE.md, "Database"): WAL journal with ``synchronous=FULL``.
The database acks a write to the sender's outbox only after its transaction commits, and the outbox
then forgets it: a committed-but-lost transaction is a lost sighting that nobody will resend. WAL
with ``NORMAL`` survives a killed process but may drop the last commits on power loss, so it is not
enough for data that has been acked. ``FULL`` costs one fsync per commit; the ingester commits a
batch of writes at a time, so that cost is paid per batch (hundreds of sightings), not per sighting.
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError
from sqlalchemy.orm import Session, sessionmaker

from services.common.config import ConfigError

HERE = Path(__file__).resolve().parent


def check_url(url: str) -> str:
    """``url`` if SQLAlchemy can parse it and it names a backend we support, else a ConfigError."""
    try:
        parsed = make_url(url)
    except ArgumentError:
        raise ConfigError(f"db: {url!r} is not a database URL (e.g. sqlite:///runs/dreus.sqlite)") from None
    if parsed.get_backend_name() not in ("sqlite", "postgresql"):
        raise ConfigError(f"db: backend {parsed.get_backend_name()!r} is not supported (sqlite or postgresql)")
    return url


def _sqlite_pragmas(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=FULL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA busy_timeout=10000")
    cur.execute("PRAGMA cache_size=-65536")  # 64 MiB of page cache: a mission's survivors stay in memory
    cur.close()


def make_engine(url: str) -> Engine:
    """An engine for ``url``; for SQLite, every connection in WAL + synchronous=FULL with foreign keys on."""
    check_url(url)
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        if parsed.database and parsed.database != ":memory:":
            Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 10.0})
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    return create_engine(url, pool_pre_ping=True)


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


def alembic_config(url: str):
    """Alembic's config for the packaged migrations, pointed at ``url``."""
    from alembic.config import Config

    cfg = Config(str(HERE / "alembic.ini"))
    cfg.set_main_option("script_location", str(HERE / "migrations"))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def migrate(engine: Engine, revision: str = "head") -> None:
    """Upgrade the database behind ``engine`` to ``revision`` (idempotent: a current schema is left alone)."""
    from alembic import command

    cfg = alembic_config(engine.url.render_as_string(hide_password=False))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)


def open_db(url: str) -> tuple[Engine, sessionmaker[Session]]:
    """Engine and session factory for ``url``, migrated to the latest schema."""
    engine = make_engine(url)
    migrate(engine)
    return engine, session_factory(engine)
