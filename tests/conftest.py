"""Shared test helpers: small worlds built from the real presets with a few fields changed."""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml

from services.env.config import load_scenario
from services.env.mobility import load_mobility_params
from services.env.world import World


@pytest.fixture(autouse=True)
def _one_torch_thread() -> Iterator[None]:
    """One torch intra-op thread per test worker. ``make test`` runs two workers on two cores, and torch's
    default (a thread per core) puts four spinning threads on them: under load a learning test then slows
    10-100x (a 3,000-step n-step test timed out at 300 s beside a training run; two training runs side by
    side fell from 5,500 to 400 agent-steps/s the same way). A test that wants more threads sets them."""
    torch = sys.modules.get("torch")  # only where the test module imported it: db tests stay torch-free
    if torch is not None:
        torch.set_num_threads(1)
    yield


def skip_unless_required(need: str, reason: str) -> None:
    """Skip with ``reason``; but fail where the run was told this machine has ``need``.

    ``.ci/run`` installs what the README's claims rest on (PostgreSQL, Chromium, iptables, wrk, a
    Docker engine) and lists in ``DREUS_REQUIRE`` what it then finds; a test that would skip for one of
    those fails instead, so a green CI cannot hide a claim that was never exercised."""
    import os

    if need in os.environ.get("DREUS_REQUIRE", "").split():
        pytest.fail(f"{reason}; but DREUS_REQUIRE says this machine has {need}", pytrace=False)
    pytest.skip(reason)


def make_world(preset: str = "tiny", seed: int = 0, **overrides) -> World:
    world = World(load_scenario(preset, **overrides), seed=seed)
    world.reset(seed)
    return world


def empty_world(**overrides) -> World:
    """A tiny world with nothing in it but the UAVs (and whatever the overrides add)."""
    fields = {"buildings": 0, "debris": 0, "survivors": 0, "uavs": 1, **overrides}
    return make_world("tiny", **fields)


@pytest.fixture
def trapped_params(tmp_path: Path) -> str:
    """A mobility parameter file in which every survivor is trapped (never moves)."""
    params = load_mobility_params()
    doc = {"provenance": "test: everyone trapped"}
    for kind, p in params.items():
        doc[kind] = {**p.__dict__, "trapped_share": 1.0}
    path = tmp_path / "trapped.yaml"
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def run_actions(world: World, actions: np.ndarray) -> list[tuple]:
    """Step through a list of action vectors, returning (obs, rewards, info) per step."""
    out = []
    for a in actions:
        obs, rewards, _, _, info = world.step(a)
        out.append((obs, rewards, info))
    return out


def wait_for(predicate, timeout: float = 5.0) -> bool:
    """Poll ``predicate`` until it holds or ``timeout`` seconds pass; its last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def subscribed(session, key: str, timeout: float = 10.0) -> bool:
    """Whether ``session`` learns (through the router) of a subscriber matching ``key`` within ``timeout``:
    the barrier before publishing to a subscription just declared, instead of a sleep."""
    publisher = session.declare_publisher(key)
    try:
        return wait_for(lambda: publisher.matching_status.matching, timeout)
    finally:
        publisher.undeclare()


def answered(session, key: str, timeout: float = 10.0) -> bool:
    """Whether ``session`` learns of a queryable matching ``key`` within ``timeout`` (see ``subscribed``)."""
    querier = session.declare_querier(key)
    try:
        return wait_for(lambda: querier.matching_status.matching, timeout)
    finally:
        querier.undeclare()


@contextlib.contextmanager
def running_router() -> Iterator[str]:
    """A real `dreus router` process on a free loopback port; yields its endpoint. On exit it gets
    SIGTERM and must exit with code 0 (how fast is a figure of the benchmarks, not an assert: a
    loaded CI machine once took over 10 s)."""
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", "tcp/127.0.0.1:0"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        yield json.loads(proc.stdout.readline())["endpoints"][0]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
        assert proc.returncode == 0


@pytest.fixture
def router() -> Iterator[str]:
    with running_router() as endpoint:
        yield endpoint


@pytest.fixture(scope="module")
def module_router() -> Iterator[str]:
    with running_router() as endpoint:
        yield endpoint


def _pg_bin() -> Path | None:
    import shutil

    found = shutil.which("initdb")
    if found:
        return Path(found).resolve().parent
    for cand in sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True):
        if (cand / "initdb").exists():
            return cand
    return None


@pytest.fixture(scope="session")
def postgres() -> Iterator[str]:
    """A real PostgreSQL server on a free loopback port for this test session (skipped where none is
    installed); yields a URL prefix ``postgresql+psycopg://dreus@127.0.0.1:PORT/`` to append a database to."""
    import os
    import shutil
    import socket
    import subprocess

    bindir = _pg_bin()
    if bindir is None:
        skip_unless_required("postgresql", "no PostgreSQL server binaries (initdb) on this machine")
    import tempfile

    data = Path(tempfile.mkdtemp(prefix="dreus-pg-"))  # not under pytest's 0700 tmp: the postgres user must reach it
    as_user: list[str] = []
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root
        if shutil.which("runuser") is None:
            skip_unless_required("postgresql", "running as root without runuser: cannot start PostgreSQL")
        shutil.chown(data, "postgres")
        as_user = ["runuser", "-u", "postgres", "--"]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    pgdata = data / "cluster"
    subprocess.run([*as_user, str(bindir / "initdb"), "-D", str(pgdata), "-U", "dreus", "--auth=trust", "-E", "UTF8"],
                   check=True, capture_output=True)
    subprocess.run([*as_user, str(bindir / "pg_ctl"), "-D", str(pgdata), "-w", "-l", str(data / "log.txt"), "-o",
                    f"-p {port} -k {data} -c listen_addresses=127.0.0.1 -c fsync=on", "start"],
                   check=True, capture_output=True)
    try:
        yield f"postgresql+psycopg://dreus@127.0.0.1:{port}/"
    finally:
        subprocess.run([*as_user, str(bindir / "pg_ctl"), "-D", str(pgdata), "-m", "fast", "-w", "stop"],
                       capture_output=True)
        shutil.rmtree(data, ignore_errors=True)


@pytest.fixture
def postgres_db(postgres) -> str:
    """A fresh, empty database on the session's PostgreSQL server; returns its SQLAlchemy URL."""
    import uuid

    from sqlalchemy import create_engine, text

    name = f"t_{uuid.uuid4().hex[:12]}"
    admin = create_engine(postgres + "postgres", isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f"CREATE DATABASE {name}"))
    admin.dispose()
    return postgres + name


@pytest.fixture
def browser(tmp_path):
    """A headless Chromium driven over chromedriver, offline; skips with the reason where either is missing."""
    from browser import WebDriver, chromedriver, chromium

    for found, why in (chromium(), chromedriver()):
        if found is None:
            skip_unless_required("chromium", why)
    with WebDriver(tmp_path / "profile") as wd:
        yield wd
