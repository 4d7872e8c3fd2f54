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


@contextlib.contextmanager
def running_router() -> Iterator[str]:
    """A real `dreus router` process on a free loopback port; yields its endpoint. On exit it gets
    SIGTERM and must be gone within 5 s with exit code 0."""
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", "tcp/127.0.0.1:0"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        yield json.loads(proc.stdout.readline())["endpoints"][0]
    finally:
        proc.send_signal(signal.SIGTERM)
        start = time.monotonic()
        proc.wait(timeout=10)
        assert time.monotonic() - start < 5.0, "the router must exit within 5 s of SIGTERM"
        assert proc.returncode == 0


@pytest.fixture
def router() -> Iterator[str]:
    with running_router() as endpoint:
        yield endpoint


@pytest.fixture(scope="module")
def module_router() -> Iterator[str]:
    with running_router() as endpoint:
        yield endpoint
