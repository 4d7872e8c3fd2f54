"""The swarm built and run by a real Docker engine, from the repository's deploy/Dockerfile and docker-compose.yml.

`make test-containers` (.ci/run runs it after the other suites, deploy/docker/engine.sh first); skipped,
with the reason, only where no engine answers. One mission on the small preset with the real perception
chain (env --camera, no simulated sightings), shortened to a few episodes by an override file:
- every service comes up healthy with `--scale uav=4`: two replicas lease the two blocks of 5 UAV ids (every
  UAV of the preset flown once), two stand by as spares;
- the REST API on the host's port answers /survivors with survivors that perception found in camera frames;
- mid-mission, the process of one UAV container and of the database container is SIGKILLed (a crash: Docker
  treats `docker kill` as a manual stop and its restart policy ignores it); the restart policy brings both
  back, a spare (or the restarted replica) leases the freed block, and the mission completes;
- the ledgers on the volume hold `dreus chaos`'s invariants: 0 writes lost, none applied twice, outboxes empty;
- `docker compose down -v` leaves no container, network or volume of the project behind.
Figures (build, start, mission, kills) are printed and written to runs/containers/figures.json.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest
import yaml
from conftest import skip_unless_required, wait_for

from services.chaos.invariants import writes
from services.common.bus import Bus, BusConfig
from services.uav.lease import ROLE

pytestmark = [pytest.mark.containers, pytest.mark.timeout(2400)]

ROOT = Path(__file__).resolve().parents[1]
PROJECT = "dreus-ci"
EPISODES = int(os.environ.get("DREUS_CI_EPISODES", "4"))
REPLICAS = 4  # UAV replicas: 2 fly the small preset's 2 blocks of 5, 2 are spares
FIGURES = ROOT / "runs" / "containers" / "figures.json"


def run(*argv: str, timeout: float = 120, check: bool = True, env: dict | None = None) -> subprocess.CompletedProcess:
    result = subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                            env={**os.environ, **(env or {})})
    if check and result.returncode != 0:
        pytest.fail(f"{' '.join(argv[:4])}... exit {result.returncode}: {(result.stderr or result.stdout)[-3000:]}")
    return result


def engine_or_skip() -> None:
    if shutil.which("docker") is None:
        skip_unless_required("docker", "no docker CLI (deploy/docker/engine.sh installs Debian's docker.io as root)")
    for argv, what in ((["docker", "info"], "no Docker engine answers"),
                       (["docker", "compose", "version"], "no docker compose plugin")):
        result = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        if result.returncode != 0:
            reason = (result.stderr.strip().splitlines() or [""])[-1]
            skip_unless_required("docker", f"{what} (run deploy/docker/engine.sh as root): {reason}")


def base_image() -> tuple[str, float | None]:
    """$DREUS_BASE, else python:3.11-slim if here or pullable, else the local Debian base (made if missing)."""
    if os.environ.get("DREUS_BASE"):
        return os.environ["DREUS_BASE"], None
    if run("docker", "image", "inspect", "python:3.11-slim", check=False).returncode == 0 or \
            run("docker", "pull", "-q", "python:3.11-slim", check=False, timeout=300).returncode == 0:
        return "python:3.11-slim", None
    start = time.monotonic()
    made = run("bash", "deploy/docker/base.sh", "dreus-base:bookworm", timeout=900).stdout
    return "dreus-base:bookworm", None if " exists " in made else time.monotonic() - start


class Stack:
    """`docker compose -p dreus-ci -f docker-compose.yml -f <override>` with the test's tokens and base."""

    def __init__(self, tmp: Path, base: str) -> None:
        spec = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
        env_cmd = [str(a) for a in spec["services"]["env"]["command"]]
        env_cmd[env_cmd.index("--episodes") + 1] = str(EPISODES)
        self.override = tmp / "override.yml"
        self.override.write_text(yaml.safe_dump({"services": {"env": {"command": env_cmd}}}))
        self.reader = secrets.token_urlsafe(32)
        self.env = {"DREUS_BASE": base, "DREUS_TAG": "local",
                    "DREUS_DB_TOKENS": f"ops:admin:{secrets.token_urlsafe(32)},team:reader:{self.reader}"}

    def __call__(self, *args: str, timeout: float = 120, check: bool = True) -> subprocess.CompletedProcess:
        return run("docker", "compose", "-p", PROJECT, "-f", "docker-compose.yml", "-f", str(self.override), *args,
                   timeout=timeout, check=check, env=self.env)

    def container(self, service: str, index: int = 1) -> str:
        return f"{PROJECT}-{service}-{index}"

    def get(self, path: str) -> tuple[int, object]:
        req = urllib.request.Request(f"http://127.0.0.1:8080{path}", headers={"Authorization": f"Bearer {self.reader}"})
        try:
            with urllib.request.urlopen(req, timeout=5) as resp:
                return resp.status, json.loads(resp.read() or b"null")
        except OSError:
            return 0, None

    def leftovers(self) -> dict[str, list[str]]:
        label = f"label=com.docker.compose.project={PROJECT}"
        out = {}
        for what, argv in (("containers", ["docker", "ps", "-aq"]), ("networks", ["docker", "network", "ls", "-q"]),
                           ("volumes", ["docker", "volume", "ls", "-q"])):
            out[what] = run(*argv, "--filter", label).stdout.split()
        return out


def build(stack: Stack) -> None:
    """`docker compose build`. A cold pip layer needs ~10 GB beside the previous image (7.3 GB): where the disk
    runs out, the images of this Dockerfile (label org.dreus.image) and the build cache go, and it builds once
    more. After a build, the image the tag moved from is dropped (dangling, this Dockerfile's only)."""
    result = stack("build", timeout=1800, check=False)
    if result.returncode != 0 and "no space left on device" in (result.stdout + result.stderr).lower():
        old = set(run("docker", "image", "ls", "-q", "--filter", "label=org.dreus.image=1").stdout.split())
        if old:
            run("docker", "image", "rm", "-f", *sorted(old), check=False)
        run("docker", "builder", "prune", "-af", check=False, timeout=600)
        result = stack("build", timeout=1800, check=False)
    if result.returncode != 0:
        pytest.fail(f"docker compose build: exit {result.returncode}: {(result.stderr or result.stdout)[-3000:]}")
    run("docker", "image", "prune", "-f", "--filter", "label=org.dreus.image=1", check=False)


def state(name: str) -> tuple[str, int, str]:
    """(status, restarts, health) of a container."""
    fmt = "{{.State.Status}} {{.RestartCount}} {{if .State.Health}}{{.State.Health.Status}}{{else}}none{{end}}"
    status, restarts, health = run("docker", "inspect", "-f", fmt, name).stdout.split()
    return status, int(restarts), health


def crash(name: str) -> None:
    """SIGKILL every process of the container but its init: the service dies as in a crash or an OOM kill."""
    run("docker", "exec", name, "sh", "-c", "kill -KILL -1", check=False)


def flown(stack: Stack) -> list[str]:
    """What each UAV replica's ready file says: the ids it flies, or ``spare`` ('' while it has none)."""
    return [run("docker", "exec", stack.container("uav", i), "cat", "/tmp/uav.ready", check=False).stdout.strip()
            for i in range(1, REPLICAS + 1)]


def every_uav_once(stack: Stack) -> bool:
    """Two replicas fly the blocks 0-4 and 5-9, the others stand by; the bus shows 10 UAVs and 2 leases."""
    states = flown(stack)
    if sorted(states) != ["0-4", "5-9"] + ["spare"] * (REPLICAS - 2):
        return False
    with Bus(BusConfig(connect=("tcp/127.0.0.1:7447",), mission="m1", wait_s=30), "probe", "ci") as bus:
        return bus.alive("uav") == {str(i) for i in range(10)} and len(bus.alive(ROLE)) == 2


def episodes_done(stack: Stack) -> list[dict]:
    logs = stack("logs", "--no-log-prefix", "env", check=False).stdout
    return [json.loads(ln) for ln in logs.splitlines() if ln.startswith('{"episode"')]


def test_the_swarm_in_containers(tmp_path):
    engine_or_skip()
    figures: dict[str, object] = {"episodes": EPISODES}
    base, base_s = base_image()
    figures["base_s"] = base_s and round(base_s, 1)  # None: the base was here already
    figures["base"] = base
    stack = Stack(tmp_path, base)
    stack("down", "-v", "--remove-orphans", check=False)  # what a killed earlier run may have left
    figures["uav_replicas"] = REPLICAS
    try:
        start = time.monotonic()
        build(stack)
        figures["build_s"] = round(time.monotonic() - start, 1)
        size = run("docker", "image", "inspect", "-f", "{{.Size}}", "dreus:local").stdout.strip()
        figures["image_gb"] = round(int(size) / 1e9, 2)
        start = time.monotonic()
        stack("up", "-d", "--wait", "--wait-timeout", "600", "--scale", f"uav={REPLICAS}", timeout=700)
        figures["up_s"] = round(time.monotonic() - start, 1)
        mission_start = time.monotonic()

        assert wait_for(lambda: every_uav_once(stack), timeout=60), flown(stack)

        # survivors on the host's port, found by the perception chain in camera frames
        def survivors() -> list:
            status, body = stack.get("/survivors")
            return body["items"] if status == 200 and body else []

        assert wait_for(lambda: len(survivors()) > 0, timeout=900), "no survivor on GET /survivors"
        figures["first_survivor_s"] = round(time.monotonic() - mission_start, 1)

        # mid-mission (an episode done, more to come): crash a UAV replica and the database
        assert wait_for(lambda: len(episodes_done(stack)) >= 1, timeout=900)
        assert len(episodes_done(stack)) < EPISODES, "the mission ended before the crashes"
        figures["before_crash"] = flown(stack)
        victim = next(i for i, s in enumerate(figures["before_crash"], 1) if s != "spare")
        figures["crashed"] = [f"uav-{victim}", "db"]
        uav, db = stack.container("uav", victim), stack.container("db")
        crash(uav)
        crash(db)
        start = time.monotonic()
        for name in (uav, db):
            assert wait_for(lambda n=name: state(n)[1] >= 1 and state(n)[::2] == ("running", "healthy"),
                            timeout=300), f"{name} not back: {state(name)}"
        figures["back_healthy_s"] = round(time.monotonic() - start, 1)
        assert wait_for(lambda: every_uav_once(stack), timeout=60), flown(stack)  # the freed block is flown again
        figures["after_crash"] = flown(stack)

        # the mission completes
        code = run("docker", "wait", stack.container("env"), timeout=1800).stdout.strip()
        figures["mission_s"] = round(time.monotonic() - mission_start, 1)
        rows = episodes_done(stack)
        assert code == "0" and [r["episode"] for r in rows] == list(range(EPISODES)), (code, rows)
        figures["coverage_pct"] = [round(r["coverage_pct"], 1) for r in rows]
        status, body = stack.get("/survivors")
        figures["survivors"] = len(body["items"]) if status == 200 else None

        # the ledgers, read from the volume once every writer has stopped (perception first: it drains)
        stack("stop", "perception", timeout=120)
        logs = stack("logs", "--no-log-prefix", "perception", check=False).stdout.splitlines()
        last = [json.loads(ln) for ln in logs if ln.startswith('{"perception"')][-1:]
        figures["perception"] = last[0]["perception"] if last else None  # frames done and dropped per stage
        stack("stop", timeout=300)
        data = tmp_path / "data"
        data.mkdir()
        run("docker", "cp", f"{db}:/data/.", str(data))
        written, pending = writes(data)
        figures["writes"], figures["outbox_pending"] = written, pending
        for kind, w in written.items():
            assert w["lost"] == 0 and w["duplicates"] == 0, (kind, w)
        assert pending == 0
        assert written["sightings"]["produced"] > 0 and written["cells"]["produced"] > 0
        env_sightings = writes_of(data / "env-outbox.sqlite", "sightings")
        assert env_sightings == 0  # every sighting came from the perception chain
    finally:
        start = time.monotonic()
        stack("down", "-v", "--remove-orphans", timeout=300, check=False)
        figures["down_s"] = round(time.monotonic() - start, 1)
        FIGURES.parent.mkdir(parents=True, exist_ok=True)
        FIGURES.write_text(json.dumps(figures, indent=1) + "\n")
        print(json.dumps({"containers": figures}))
    assert stack.leftovers() == {"containers": [], "networks": [], "volumes": []}


def writes_of(outbox: Path, what: str) -> int:
    """How many ``what`` writes (sightings, cells, damage) an outbox's ledger holds."""
    import sqlite3

    if not outbox.exists():
        return 0
    with sqlite3.connect(f"file:{outbox}?mode=ro", uri=True) as conn:
        return sum(1 for (key,) in conn.execute("SELECT key FROM ledger") if key.split("/")[2:3] == [what])
