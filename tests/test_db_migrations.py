"""The Alembic migrations build exactly the schema the models describe, on SQLite and PostgreSQL."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory

from services.db.engine import alembic_config, open_db
from services.db.models import Base


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'db.sqlite'}"
    return request.getfixturevalue("postgres_db")


def test_migrations_match_the_models_and_are_idempotent(url):
    engine, _ = open_db(url)
    open_db(url)  # a second open finds the schema current and changes nothing
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn)
        assert compare_metadata(ctx, Base.metadata) == []
        head = ScriptDirectory.from_config(alembic_config(url)).get_current_head()
        assert ctx.get_current_revision() == head
    engine.dispose()


def test_sqlite_runs_in_wal_with_full_synchronous(tmp_path):
    engine, _ = open_db(f"sqlite:///{tmp_path / 'db.sqlite'}")
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1


def test_dreus_db_migrate_reports_the_revision(tmp_path):
    out = subprocess.run([sys.executable, "-m", "services.cli", "db", "migrate", "--db",
                          f"sqlite:///{tmp_path / 'x.sqlite'}"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["revision"] == "0005"


def test_0003_moves_existing_face_encodings_into_their_own_table(tmp_path):
    from alembic import command
    from sqlalchemy import create_engine, text

    url = f"sqlite:///{tmp_path / 'old.sqlite'}"
    command.upgrade(alembic_config(url), "0002")
    engine = create_engine(url)
    blob = bytes(range(256)) * 2
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO missions (id, scenario, size_x, size_y, cell_m, initial_cell_reward, "
                          "last_tick, last_episode, last_time_s, created_at) "
                          "VALUES ('m1', '', 4, 4, 10, 10, 0, 0, 0, '2026-01-01')"))
        for sid, enc in ((1, blob), (2, None)):
            conn.execute(text(
                "INSERT INTO survivors (id, mission, first_seen_s, last_seen_s, last_reacq_s, x, y, first_x, first_y, "
                "max_disp, sightings, reacquaintances, emotion, priority, status, encoding, created_at) VALUES "
                "(:id, 'm1', 0, 0, 0, 1, 1, 1, 1, 0, 1, 0, 'unknown', 0, 'located', :enc, '2026-01-01')"),
                {"id": sid, "enc": enc})
    command.upgrade(alembic_config(url), "head")
    with engine.connect() as conn:
        assert conn.execute(text("SELECT id, has_encoding FROM survivors ORDER BY id")).all() == [(1, 1), (2, 0)]
        assert conn.execute(text("SELECT survivor_id, encoding FROM survivor_encodings")).all() == [(1, blob)]
    command.downgrade(alembic_config(url), "0002")
    with engine.connect() as conn:
        assert conn.execute(text("SELECT encoding FROM survivors WHERE id = 1")).scalar() == blob
    engine.dispose()


def test_0005_adds_and_removes_the_survivor_faces_table(tmp_path):
    from alembic import command
    from sqlalchemy import create_engine, inspect, text

    url = f"sqlite:///{tmp_path / 'faces.sqlite'}"
    command.upgrade(alembic_config(url), "0004")
    engine = create_engine(url)
    assert "survivor_faces" not in inspect(engine).get_table_names()
    command.upgrade(alembic_config(url), "0005")
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO missions (id, scenario, size_x, size_y, cell_m, initial_cell_reward, "
                          "last_tick, last_episode, last_time_s, created_at) "
                          "VALUES ('m1', '', 4, 4, 10, 10, 0, 0, 0, '2026-01-01')"))
        conn.execute(text(
            "INSERT INTO survivors (id, mission, first_seen_s, last_seen_s, last_reacq_s, x, y, first_x, first_y, "
            "max_disp, sightings, reacquaintances, emotion, priority, status, has_encoding, created_at) VALUES "
            "(1, 'm1', 0, 0, 0, 1, 1, 1, 1, 0, 1, 0, 'unknown', 0, 'located', 0, '2026-01-01')"))
        conn.execute(text("INSERT INTO survivor_faces (survivor_id, jpeg, width, height, time_s, uav_id, write_id, "
                          "updated_at) VALUES (1, :jpeg, 64, 64, 3.0, 2, 'w1', '2026-01-01')"), {"jpeg": b"\xff\xd8"})
    cols = {c["name"] for c in inspect(engine).get_columns("survivor_faces")}
    assert cols == {"survivor_id", "jpeg", "width", "height", "time_s", "uav_id", "write_id", "updated_at"}
    command.downgrade(alembic_config(url), "0004")
    assert "survivor_faces" not in inspect(engine).get_table_names()
    with engine.connect() as conn:  # the rest of the data is untouched
        assert conn.execute(text("SELECT count(*) FROM survivors")).scalar() == 1
    command.upgrade(alembic_config(url), "head")
    assert "survivor_faces" in inspect(engine).get_table_names()
    engine.dispose()
