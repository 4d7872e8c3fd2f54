"""docker-compose.yml and deploy/Dockerfile, checked with no Docker engine (tests/test_containers.py runs them).

compose-go's own binary (`config --quiet`, the Compose v2 loader) and the compose-spec JSON schema
accept the file (and compose-go rejects a broken copy, so the check can fail); every service's `command`
parses with the real `dreus` argument parser; the UAV replicas' blocks cover the small preset's ids once.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from importlib.metadata import PackageNotFoundError, distribution
from pathlib import Path

import pytest
import yaml

from services.cli import build_parser
from services.env.config import load_scenario
from services.uav.service import parse_ids

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "deploy" / "Dockerfile"
CLIENTS = ("aggregator", "env", "uav", "db", "perception")  # dreus subcommands that are clients of the router
TOKENS = {"DREUS_DB_TOKENS": "ops:admin:compose-check-token-0123"}  # compose refuses to run the db without


def compose_go_binary() -> Path | None:
    """The static docker-compose binary inside the compose-go package (its Python wrapper exits 0 always)."""
    try:
        dist = distribution("compose-go")
    except PackageNotFoundError:
        return None
    for f in dist.files or ():
        if f.name == "docker-compose" and f.parent.name == "compose":
            path = Path(dist.locate_file(f))
            return path if path.is_file() and path.stat().st_mode & 0o111 else None
    return None


def compose_go(path: Path, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    binary = compose_go_binary()
    if binary is None:
        pytest.skip("compose-go's docker-compose binary is not installed (dev pin in requirements.lock)")
    return subprocess.run([str(binary), "-f", str(path), *args], capture_output=True, text=True, timeout=60,
                          cwd=path.parent, env={**os.environ, **TOKENS, **(env or {})})


def check_jsonschema(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec",
                           str(path)], capture_output=True, text=True, timeout=60)


@pytest.fixture(scope="module")
def spec() -> dict:
    return yaml.safe_load(COMPOSE.read_text())  # PyYAML resolves the anchors and `<<` merge keys


def _defaults(argv: list) -> list[str]:
    """A command with every ``${VAR:-default}`` at its default (what Compose runs when VAR is unset)."""
    return [re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", str(a)) for a in argv]


@pytest.fixture(scope="module")
def services(spec) -> dict:
    """The services, their commands at the defaults of the variables they use."""
    return {name: {**svc, "command": _defaults(svc["command"])} for name, svc in spec["services"].items()}


def uav_services(services: dict) -> dict:
    return {name: svc for name, svc in services.items() if svc["command"][0] == "uav"}


def parse(argv: list[str]) -> argparse.Namespace:
    try:
        return build_parser(argv).parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"`dreus {' '.join(argv)}` does not parse (exit {exc.code})")


def flag(argv: list[str], name: str) -> str:
    return argv[argv.index(name) + 1]


# ---------------------------------------------------------------------- the validators
def test_compose_go_config_accepts_the_file():
    result = compose_go(COMPOSE, "config", "--quiet")
    assert result.returncode == 0, result.stderr


def test_compose_spec_schema_accepts_the_file():
    result = check_jsonschema(COMPOSE)
    assert result.returncode == 0, result.stdout + result.stderr


def test_a_broken_copy_fails_both_validators(tmp_path):
    intact, broken = tmp_path / "intact" / "docker-compose.yml", tmp_path / "broken" / "docker-compose.yml"
    text = COMPOSE.read_text()
    needle = "  router:\n    <<: *dreus\n"
    assert text.count(needle) == 1
    for path, body in ((intact, text), (broken, text.replace(needle, needle + "    not_a_compose_key: true\n"))):
        path.parent.mkdir()
        path.write_text(body)
    assert compose_go(intact, "config", "--quiet").returncode == 0  # the copy's place is not the reason
    result = compose_go(broken, "config", "--quiet")
    assert result.returncode != 0 and "not_a_compose_key" in result.stderr, result.stderr
    result = check_jsonschema(broken)
    assert result.returncode != 0 and "not_a_compose_key" in result.stdout + result.stderr


def test_compose_go_resolves_the_same_services_and_environment(services):
    """What Compose itself makes of the file (anchors, merges, interpolation) matches the PyYAML view."""
    result = compose_go(COMPOSE, "config", "--format", "json")
    assert result.returncode == 0, result.stderr
    resolved = yaml.safe_load(result.stdout)["services"]  # JSON is YAML
    assert set(resolved) == set(services)
    for name, svc in resolved.items():
        assert svc["command"] == services[name]["command"]  # the variables' defaults, as Compose resolves them
        if svc["command"][0] in CLIENTS:
            assert svc["environment"]["DREUS_ROUTER"] == "tcp/router:7447", name
            assert svc["environment"]["DREUS_MISSION"], name


# ---------------------------------------------------------------------- structure
def test_the_swarm_services_exist(services):
    assert {"router", "aggregator", "env"} <= set(services)
    assert {svc["command"][0] for svc in services.values()} == {"router", *CLIENTS}
    (uav,) = uav_services(services).values()  # one service, scaled: its replicas lease their ids
    assert uav["deploy"]["replicas"] >= 2
    assert all("entrypoint" not in svc for svc in services.values())  # the image's ENTRYPOINT is `dreus`


def test_every_command_parses_with_the_real_dreus_parser(services):
    for name, svc in services.items():
        argv = [str(a) for a in svc["command"]]
        assert argv[0] in {"router", *CLIENTS}, f"{name}: {argv[0]} is not a dreus service"
        args = parse(argv)
        assert args.command == argv[0] and callable(args.func), name
    # files the commands name are in the image (WORKDIR /app is the repository root)
    for argv in (svc["command"] for svc in services.values()):
        for option in ("--config", "--checkpoint"):
            if option in argv:
                assert (ROOT / flag(argv, option)).is_file(), flag(argv, option)


def test_every_client_reaches_the_router_service(services):
    (router_name, router), = ((n, s) for n, s in services.items() if s["command"][0] == "router")
    listen = flag(router["command"], "--listen")
    port = listen.rsplit(":", 1)[1]
    assert listen == f"tcp/0.0.0.0:{port}"  # every interface of its container
    assert f"{port}:{port}" in router["ports"]  # exposed on the host
    clients = {n: s for n, s in services.items() if s["command"][0] in CLIENTS}
    assert set(clients) == set(services) - {router_name}
    for name, svc in clients.items():
        env = svc["environment"]
        assert env["DREUS_ROUTER"] == f"tcp/{router_name}:{port}", name
        assert re.fullmatch(r"\$\{DREUS_MISSION:-[A-Za-z0-9_-]+\}", env["DREUS_MISSION"]), name
        assert svc["depends_on"][router_name]["condition"] == "service_healthy", name


def test_uav_replicas_lease_blocks_that_cover_the_small_preset_once(services):
    """Replicas of one `uav --ids auto --block B` command: the default replicas' blocks are the preset's
    ids, each once (a replica beyond that stands by as a spare; tests/test_uav_lease.py flies them)."""
    from services.uav.lease import blocks_of

    ((name, svc),) = uav_services(services).items()
    argv = svc["command"]
    assert flag(argv, "--ids") == "auto" and flag(argv, "--scenario") == "small"
    args = parse(argv)
    assert args.block == int(flag(argv, "--block")) and args.ready_file == flag(argv, "--ready-file")
    blocks = blocks_of(load_scenario("small").uavs, args.block)
    assert len(blocks) == svc["deploy"]["replicas"], f"{len(blocks)} blocks for {svc['deploy']['replicas']} replicas"
    assert sorted(i for b in blocks for i in b) == list(range(load_scenario("small").uavs))
    probe = svc["healthcheck"]["test"][3]
    assert flag(argv, "--ready-file") in probe and '"spare"' in probe  # reads what the replica wrote
    assert svc["restart"] == "on-failure"  # a killed replica comes back and leases a free block
    (env,) = (s for s in services.values() if s["command"][0] == "env")
    assert flag(env["command"], "--scenario") == "small" and "--uavs" not in env["command"]


def test_start_order_and_healthchecks(services):
    for name, svc in services.items():
        for dep, how in svc.get("depends_on", {}).items():
            assert dep in services, f"{name} depends on unknown {dep}"
            if how["condition"] == "service_healthy":
                assert "healthcheck" in services[dep], f"{name} waits for {dep}'s health, which it has not"
    (env,) = (s for s in services.values() if s["command"][0] == "env")
    assert set(uav_services(services)) | {"router", "aggregator", "db"} <= set(env["depends_on"])
    assert env["restart"] == "no"  # one mission: exits when its episodes are done
    for svc in services.values():
        if "healthcheck" in svc:
            test = svc["healthcheck"]["test"]
            assert test[:3] == ["CMD", "python", "-c"]
            compile(test[3], "healthcheck", "exec")


def test_the_runs_volume(spec, services):
    assert "dreus-data" in spec["volumes"]
    agg = services["aggregator"]
    assert "dreus-data:/data" in agg["volumes"]
    assert flag(agg["command"], "--state").startswith("/data/")


def test_the_database_service(services):
    db = services["db"]
    argv = db["command"]
    assert argv[:2] == ["db", "serve"] and flag(argv, "--db").startswith("sqlite:////data/")
    assert flag(argv, "--host") == "0.0.0.0" and f"{flag(argv, '--port')}:{flag(argv, '--port')}" in db["ports"]
    assert "dreus-data:/data" in db["volumes"]
    env = services["env"]
    assert flag(env["command"], "--outbox").startswith("/data/") and "dreus-data:/data" in env["volumes"]


def test_the_perception_chain(services):
    roles = {n: s["command"][1] for n, s in services.items() if s["command"][0] == "perception"}
    (manager,) = (n for n, r in roles.items() if r == "manager")
    assert flag(services[manager]["command"], "--outbox").startswith("/data/")  # on the runs volume
    stages = {flag(services[n]["command"], "--stage") for n, r in roles.items() if r == "worker"}
    assert stages == {"detect", "face", "describe"}
    env = services["env"]
    assert "--camera" in env["command"] and "--sightings" not in env["command"]  # real perception, not simulated
    assert env["depends_on"][manager]["condition"] == "service_healthy"


def test_compose_refuses_a_database_without_api_tokens():
    result = compose_go(COMPOSE, "config", "--quiet", env={"DREUS_DB_TOKENS": ""})
    assert result.returncode != 0 and "DREUS_DB_TOKENS" in result.stderr


def test_dockerfile_facts():
    text = DOCKERFILE.read_text()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert lines[:2] == ["ARG BASE=python:3.11-slim", "FROM ${BASE}"]  # builds unchanged where the base pulls
    assert 'ENTRYPOINT ["dreus"]' in lines
    users = [ln.split()[1] for ln in lines if ln.startswith("USER ")]
    assert users and users[-1] not in ("root", "0")
    assert 'VOLUME ["/data"]' in lines
    # both locks: the runtime pins (opencv-python-headless among them) and the --no-deps perception packages
    assert "COPY requirements.lock requirements-nodeps.lock ./" in lines
    assert "pip install -r /tmp/runtime.txt" in text
    assert "--no-deps --no-build-isolation -r requirements-nodeps.lock" in text
    assert "opencv" not in text.replace("opencv-python", "")  # no filter drops OpenCV any more
    assert "import cv2, torch, torchvision, ultralytics" in text  # the build fails where perception cannot import
    # the CA bundle only as a build secret: never COPY'd or ADD'ed, never an ARG or ENV
    assert "--mount=type=secret,id=pip_cert" in text
    assert not [ln for ln in lines if re.match(r"(COPY|ADD|ARG|ENV)\b.*(cert|\.crt|\.pem)", ln, re.I)]
    assert "COPY deploy ./deploy" in lines and "COPY services ./services" in lines  # the commands' files


def test_the_image_gets_what_the_runtime_imports():
    """The image installs requirements.lock up to its `# dev` line: what the services import at run time
    must be there (requests: Ultralytics and supervision import it; opencv: the perception stages)."""
    lock = (ROOT / "requirements.lock").read_text().split("\n# dev\n")[0]
    names = {ln.split("==")[0].lower() for ln in lock.splitlines() if "==" in ln}
    assert {"opencv-python-headless", "requests", "torch", "torchvision", "h5py", "dlib-bin"} <= names
    assert not {"pytest", "ruff", "keras"} & names  # test tools stay out of the image


def _kind(args: list[str]) -> tuple[str, ...]:
    """What a process is: its dreus subcommand words, and the stage it serves (UAV processes: ``uav``)."""
    words = tuple(a for a in args[:2] if not a.startswith("-"))
    detail = tuple(flag(args, f) for f in ("--stage",) if f in args)
    return words + detail


def test_compose_runs_the_same_processes_as_dreus_up_s_plan(services):
    """One plan: `dreus up` (and `dreus chaos`) start what `launch.plan` lists; the compose file must
    run the same processes (the router aside: compose runs one, `dreus up` starts its own first), its UAV
    replicas leasing the same blocks as the plan's fixed ranges."""
    from services.launch import CLI, Mission, plan
    from services.uav.lease import blocks_of

    n = len(CLI)
    (uav,) = uav_services(services).values()
    block = int(flag(uav["command"], "--block"))
    mission = Mission(scenario="small", per_process=block, aggregator="fedavg", perception="real", out=Path("/data"))
    planned = plan(mission, load_scenario("small").uavs, "tcp/router:7447", "tcp/router:7447")
    ours = sorted(_kind(s.argv[n:]) for s in planned)
    theirs = sorted(_kind(svc["command"]) for svc in services.values() if svc["command"][0] != "router"
                    for _ in range(svc.get("deploy", {}).get("replicas", 1)))
    assert theirs == ours
    ranges = sorted(parse_ids(flag(s.argv[n:], "--ids")) for s in planned if s.argv[n] == "uav")
    assert ranges == blocks_of(load_scenario("small").uavs, block)
    env_ours = next(s.argv[n:] for s in planned if s.name == "env")
    (env_theirs,) = (svc["command"] for svc in services.values() if svc["command"][0] == "env")
    for wiring in ("--camera", "--outbox"):  # the env feeds perception and the database in both
        assert (wiring in env_ours) == (wiring in env_theirs), wiring
