"""``dreus up``: the whole swarm as separate OS processes on this machine.

Starts a router (unless one is given), the swarm database (REST API, tokens in ``OUT/tokens.yaml``
unless ``DREUS_DB_TOKENS`` is set; the env reports covered cells and damage to it through an
outbox), the perception chain (``--perception real``: the env renders every UAV's camera, a queue
manager and one worker per stage, ``--detectors`` of them for detection, turn the frames into
sightings; ``sim``: the env's simulated sightings; ``off``), the aggregator, the UAV processes
(``--per-process`` UAVs each) and the env, then follows the mission: a progress bar fed by the
env's one-line-per-episode output, the federated rounds seen on the bus and the perception
manager's stats; a UAV, aggregator, database or perception process that dies is restarted (up to
``--restarts`` times each; a UAV process from a warm spare that has its imports done,
``services/spare.py``), and at the mission's end every process is stopped with SIGTERM. Exits 0
when the mission completed, 1 naming the service that died
and could not be restarted, 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from services.common.config import ConfigError, add_field_option, check, config_from_args, setting
from services.spare import Spare, SparePool

CLI = [sys.executable, "-m", "services.cli"]
PERCEPTION = ("real", "sim", "off")


@dataclass
class Service:
    name: str
    argv: list[str]
    restartable: bool
    proc: subprocess.Popen | None = None
    restarts: int = 0
    log: Path | None = None
    env: dict | None = None
    on_line: Callable[[str], None] | None = None  # each stdout line, read on a thread (survives restarts)
    alive: tuple[str, str] | None = None  # (role, id) of its liveliness token, for whoever watches it come back
    spare: tuple[str, ...] = ()  # modules a warm spare preloads to restart it fast (services/spare.py)
    warm: bool = False  # its running process was a warm spare

    def start(self, stdout: int | None = None, spare: Spare | None = None) -> None:
        """Start it (again); with a ready ``spare``, the spare becomes it (its imports already paid) when
        its command line is a plain ``dreus`` one (not wrapped, e.g. into a network namespace)."""
        if spare is not None and self.argv[:len(CLI)] == CLI and self.env is None and stdout is None:
            self.proc, self.warm = spare.become(self.argv[len(CLI):], self.log, self.on_line), True
            return
        self.warm = False
        err = open(self.log, "ab") if self.log else subprocess.DEVNULL  # noqa: SIM115 - lives with the process
        if self.on_line is not None:
            stdout = subprocess.PIPE
        self.proc = subprocess.Popen(self.argv, stdout=stdout if stdout is not None else subprocess.DEVNULL,
                                     stderr=err, text=stdout is not None, env=self.env)
        if self.on_line is not None:
            out, sink = self.proc.stdout, self.on_line
            threading.Thread(target=lambda: [sink(line) for line in out], daemon=True).start()

    def stop(self, timeout: float = 5.0) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@dataclass
class Mission:
    """What ``dreus up`` flies; checked when made (a bad value exits 2 before anything starts)."""

    scenario: str = setting("small", doc="preset name (tiny, small, paper) or YAML path")
    uavs: int | None = None  # swarm size; None: the scenario's
    episodes: int = setting(3, 1, 10_000_000, doc="episodes of the mission")
    per_process: int = setting(5, 1, 100_000, doc="UAVs hosted by one UAV process")
    aggregator: str = setting("fedavg", choices=("none", "fedavg", "fedsgd", "fedma"),
                              doc="federated aggregation of the UAVs' networks")
    k: int = setting(1, 0, 1_000_000, doc="a federated round every K episodes (0: never)")
    mission: str = setting("m1", doc="the mission id (the bus keys' prefix)")
    seed: int = setting(0, 0, 2**32 - 1, doc="seeds the worlds and the learners")
    deadline_ms: int = setting(500, 1, 600_000, doc="the env waits this long for actions each tick")
    checkpoint: str = setting("", doc="start the UAVs from a trained model.pt")
    router: str = setting("", doc="use this router instead of starting one")
    restarts: int = setting(2, 0, 1000, doc="restarts of each service that dies before the mission fails")
    db: bool = True  # False: fly without the swarm database
    db_port: int = setting(0, 0, 65535, doc="REST port of the database (0: any free port)")
    perception: str = ""  # real, sim or off; "" = real with the database, off without
    detectors: int = setting(1, 1, 64, doc="detector worker replicas (--perception real)")
    camera_every: int = setting(1, 1, 1_000_000, doc="render the cameras every N ticks")
    out: Path = field(default_factory=lambda: Path("runs/up"))

    def __post_init__(self) -> None:
        from services.common.keys import check_name
        from services.common.process import check_endpoint

        check(self)
        check_name("mission", self.mission)
        if self.router:
            check_endpoint(self.router)
        self.perception = self.perception or ("real" if self.db else "off")
        if self.perception not in PERCEPTION:
            raise ConfigError(f"perception: {self.perception!r} is not one of {', '.join(PERCEPTION)}")
        if self.perception != "off" and not self.db:
            raise ConfigError(f"perception: {self.perception} sends sightings to the database (drop --no-db)")


class Rounds:
    """The newest federated round, from the global models the aggregator publishes on the bus."""

    def __init__(self) -> None:
        self.round = 0

    def on_global(self, key: str, msg: object) -> None:
        self.round = max(self.round, int(msg.round))


def start_router(logs: Path) -> tuple[Service, str]:
    """A router on a free loopback port; restartable on that same port (the clients reconnect by themselves)."""
    svc = Service("router", [*CLI, "router", "--listen", "tcp/127.0.0.1:0"], restartable=True, log=logs / "router.log")
    svc.start(stdout=subprocess.PIPE)
    line = svc.proc.stdout.readline()
    if not line:
        raise RuntimeError("router: did not start (see its log)")
    endpoint = json.loads(line)["endpoints"][0]
    svc.argv[svc.argv.index("--listen") + 1] = endpoint
    return svc, endpoint


def db_tokens(out: Path) -> dict[str, str]:
    """API tokens for this run's database: ``DREUS_DB_TOKENS`` if set, else fresh ones written to
    ``out/tokens.yaml`` (mode 0600) in the format ``dreus db serve --tokens`` reads, so the same
    file serves a later ``db serve --no-bus`` over this run's database. Returns what to add to the
    db process's environment."""
    import os
    import secrets

    import yaml

    if os.environ.get("DREUS_DB_TOKENS"):
        return {}
    tokens = {role: secrets.token_urlsafe(24) for role in ("admin", "responder", "reader")}
    path = out / "tokens.yaml"
    path.touch(mode=0o600)
    path.write_text(yaml.safe_dump({"tokens": [{"name": role, "role": role, "token": tok}
                                               for role, tok in tokens.items()]}, sort_keys=False))
    return {"DREUS_DB_TOKENS": ",".join(f"{role}:{role}:{tok}" for role, tok in tokens.items())}


def start_db(svc: Service, out: Path) -> str:
    """Start the planned database (tokens in its environment) and return its URL; a restart listens
    on the port it got."""
    import os

    svc.env = {**os.environ, **db_tokens(out)}
    svc.start(stdout=subprocess.PIPE)
    line = svc.proc.stdout.readline()
    if not line:
        raise RuntimeError(f"db: did not start (see {svc.log})")
    url = json.loads(line)["http"]
    svc.argv[svc.argv.index("--port") + 1] = url.rsplit(":", 1)[1]
    return url


def db_counts(url: str) -> str:
    """``survivors N  alerts M`` from the database's /metrics (empty if it does not answer)."""
    import urllib.request

    try:
        text = urllib.request.urlopen(f"{url}/metrics", timeout=0.5).read().decode()
    except OSError:
        return ""
    found = dict(line.rsplit(" ", 1) for line in text.splitlines() if line.startswith(("dreus_db_survivors ",
                                                                                        "dreus_db_alerts_raised ")))
    return (f"  survivors {int(float(found.get('dreus_db_survivors', 0)))}"
            f"  alerts {int(float(found.get('dreus_db_alerts_raised', 0)))}")


class PerceptionProgress:
    """The perception manager's stats lines, turned into the progress bar's ``perception ... fps`` text."""

    def __init__(self) -> None:
        self.last: dict = {}
        self._rate: tuple[float, int] | None = None  # (time, detect done) at the previous text
        self.fps = 0.0

    def line(self, text: str) -> None:
        with contextlib.suppress(ValueError, AttributeError):  # a stray non-JSON line: keep the last stats
            self.last = json.loads(text).get("perception", self.last)

    def ready(self) -> bool:
        """Every stage has a replica on the manager's books."""
        stages = self.last.get("stages", [])
        return bool(stages) and all(st["replicas"] > 0 for st in stages)

    def wait_ready(self, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while not self.ready() and time.monotonic() < end:
            time.sleep(0.2)
        return self.ready()

    def text(self) -> str:
        stages = {st["stage"]: st for st in self.last.get("stages", [])}
        if not stages:
            return ""
        done, now = stages["detect"]["done"], time.monotonic()
        if self._rate is not None and now - self._rate[0] >= 2.0:
            self.fps = max(0.0, (done - self._rate[1]) / (now - self._rate[0]))
            self._rate = (now, done)
        elif self._rate is None:
            self._rate = (now, done)
        dropped = sum(st["dropped"] for st in stages.values())
        return (f"  perception {self.fps:.1f} fps, frames {done} detected, dropped {dropped},"
                f" sightings {self.last.get('sightings', 0)}")


def perception_services(m: Mission, bus: list[str], sink: Callable[[str], None]) -> list[Service]:
    """The queue manager and one worker per stage (``m.detectors`` detectors), one torch thread each: the
    machine also runs the swarm."""
    manager = Service("perception manager", [*CLI, "perception", "manager", *bus, "--outbox",
                                             str(m.out / "perception-outbox.sqlite"), "--stats-s", "1"],
                      True, log=m.out / "perception.log", on_line=sink, alive=("perception", "0"))
    stages = [("detect", r) for r in range(m.detectors)] + [("face", 0), ("describe", 0)]
    return [manager, *(Service(f"perception {st} {r}", [*CLI, "perception", "worker", *bus, "--stage", st,
                                                        "--replica", str(r), "--threads", "1"],
                               True, log=m.out / f"perception-{st}-{r}.log", alive=(f"perception-{st}", str(r)))
                       for st, r in stages)]


def plan(m: Mission, uavs: int, router: str, ground: str, sink: Callable[[str], None] | None = None
         ) -> list[Service]:
    """Every process of the mission but the router, in start order, the env last; nothing started.

    ``router`` is the endpoint the swarm connects to and ``ground`` the one the ground station (the
    database and the aggregator) uses, which the fault harness may put a proxy in front of; ``sink``
    gets the perception manager's stats lines. The compose file's check runs the same plan
    (``tests/test_compose.py``), so a service added here and not there, or the other way, fails it.
    """
    bus, to_ground = ["--router", router, "--mission", m.mission], ["--router", ground, "--mission", m.mission]
    scen = ["--scenario", m.scenario, *(["--uavs", str(m.uavs)] if m.uavs else [])]
    out, env_extra, services = m.out, [], []
    if m.db:  # first, so that the env's outbox finds its receiver
        services.append(Service("db", [*CLI, "db", "serve", *to_ground, "--scenario", scen[1], "--db",
                                       f"sqlite:///{(out / 'dreus.sqlite').resolve()}", "--port", str(m.db_port)],
                                True, log=out / "db.log", alive=("db", "0")))
        env_extra = ["--outbox", str(out / "env-outbox.sqlite")]
    if m.perception == "sim":
        env_extra.append("--sightings")
    elif m.perception == "real":
        env_extra += ["--camera", "--camera-every", str(m.camera_every)]
        services += perception_services(m, bus, sink or (lambda line: None))
    if m.aggregator != "none":
        services.append(Service("aggregator", [*CLI, "aggregator", *to_ground, "--aggregator", m.aggregator,
                                               "--state", str(out / "aggregator.pt")], True,
                                log=out / "aggregator.log", alive=("aggregator", "0")))
    for lo in range(0, uavs, m.per_process):
        ids = f"{lo}-{min(lo + m.per_process, uavs) - 1}"
        extra = ["--checkpoint", m.checkpoint] if m.checkpoint else []
        if m.aggregator == "fedsgd":  # FedSGD's UAVs send gradients at the global model, not networks
            extra += ["--submit", "gradients"]
        services.append(Service(f"uav {ids}", [*CLI, "uav", "--ids", ids, *bus, *scen, "--k", str(m.k),
                                               "--seed", str(m.seed), *extra], True, log=out / f"uav-{ids}.log",
                                alive=("uavproc", ids), spare=("services.uav.service",)))
    services.append(Service("env", [*CLI, "env", *bus, *scen, "--episodes", str(m.episodes), "--seed", str(m.seed),
                                    "--deadline-ms", str(m.deadline_ms), *env_extra], False, log=out / "env.log",
                            alive=("env", "0")))
    return services


class LaunchHook:
    """What the fault harness (``dreus chaos``) plugs into a mission; every method is a no-op here.

    ``router_started`` may return another endpoint for the ground station (the database and the
    aggregator), e.g. a proxy in front of the router that can cut them off; ``started`` gets the
    services by name (and the database's URL) once they run; ``step`` is called about five times a
    second while the mission runs, from the launcher's own loop (which restarts what dies);
    ``finished`` before everything is stopped, ``closed`` after."""

    def router_started(self, endpoint: str) -> str:
        return endpoint

    def command(self, name: str, argv: list[str]) -> list[str]:
        """The command line a service is started (and restarted) with: e.g. wrapped into a network namespace."""
        return argv

    def started(self, services: dict[str, Service], db_url: str) -> None:
        pass

    def step(self) -> None:
        pass

    def finished(self) -> None:
        pass

    def closed(self) -> None:
        """Every service has stopped."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be, so that the same clean-up stops every service."""


@contextlib.contextmanager
def _sigterm_stops_the_mission():
    """While the mission runs, SIGTERM (what ``kill``, systemd and ``docker stop`` send) raises
    ``Terminated`` in the main thread instead of ending the launcher at once: otherwise the
    router, the database and every UAV process it started would be left running."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_term(signum: int, frame: object) -> None:
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def up(m: Mission, console: Console | None = None, hook: LaunchHook | None = None) -> int:
    """Run a mission to its end (exit code 0), or stop every process it started on a failure (1),
    Ctrl-C (130) or SIGTERM (143)."""
    services: list[Service] = []
    closers: list[Callable[[], None]] = []  # the spares and the bus session, once made
    with _sigterm_stops_the_mission():
        try:
            return _up(m, console or Console(), hook, services, closers)
        except KeyboardInterrupt as stop:  # during start-up; later ones are handled by _up itself
            for close in [*reversed(closers), *(s.stop for s in reversed(services))]:
                close()
            return 143 if isinstance(stop, Terminated) else 130


def _up(m: Mission, console: Console, hook: LaunchHook | None, services: list[Service],
        closers: list[Callable[[], None]]) -> int:
    from services.env.config import load_scenario

    world = load_scenario(m.scenario, **({"uavs": m.uavs} if m.uavs else {}))
    m.out.mkdir(parents=True, exist_ok=True)
    if not m.router:
        router_svc, m.router = start_router(m.out)
        services.append(router_svc)
    seen = PerceptionProgress()
    *planned, env = plan(m, world.uavs, m.router, hook.router_started(m.router) if hook else m.router, seen.line)
    if hook:
        for s in [*planned, env]:
            s.argv = hook.command(s.name, s.argv)
    db_url = ""
    for s in planned:
        services.append(s)  # before it starts: an interrupt from here on stops it
        if s.name == "db":
            db_url = start_db(s, m.out)
            console.print(f"swarm database: {db_url}/docs (tokens in {m.out / 'tokens.yaml'} unless DREUS_DB_TOKENS)")
        else:
            s.start()
    spares = SparePool(m.out / "spares.log")
    closers.append(spares.close)
    for s in services:
        spares.prime(s.spare)
    from services.common import codec
    from services.common.bus import Bus, BusConfig

    # the mission as the swarm sees it: rounds from the bus, episodes from the env's stdout
    rounds, watch = Rounds(), Bus(BusConfig(mission=m.mission, connect=(m.router,)), "launcher", "0").open()
    closers.append(watch.close)
    watch.subscribe(watch.keys.fl_global, codec.GlobalModel, rounds.on_global)
    if hook:
        hook.started({s.name: s for s in [*services, env]}, db_url)
    # the spares import beside the UAV processes, which the env waits for anyway: a restart from the
    # first second on is then warm
    with console.status("warm spares: importing"):
        if not spares.wait_ready(timeout_s=120.0):
            console.print("warm spares: not ready after 120 s; a restart before they are starts cold")
    if m.perception == "real":  # frames sent before the models are loaded would only be dropped
        with console.status("perception: loading the models"):
            if not seen.wait_ready(timeout_s=120.0):
                console.print("perception: not every stage is up after 120 s; starting the mission anyway")
    services.append(env)
    env.start(stdout=subprocess.PIPE)
    rows: list[dict] = []

    def read_rows() -> None:
        # done at the last episode's row, not at EOF: a process the env started may hold the pipe open
        for line in env.proc.stdout:
            rows.append(json.loads(line))
            if len(rows) >= m.episodes:
                return

    reader = threading.Thread(target=read_rows, daemon=True)
    reader.start()
    failed = None
    try:
        # a bar needs a terminal wide enough for its text; otherwise one plain line per episode
        plain = not console.is_terminal or console.width < 120
        bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                       TextColumn("{task.fields[last]}"), TimeElapsedColumn(), console=console)
        with contextlib.nullcontext(None) if plain else bar as progress:
            title = f"mission {m.mission}: {world.uavs} UAVs on {world.name}"
            task = progress.add_task(title, total=m.episodes, last="starting") if progress else None
            shown = 0  # episodes already printed as plain lines
            next_text = 0.0  # the text asks the database over HTTP: once a second is plenty

            def text(r: dict) -> str:
                return (f"tick {r['tick']}  coverage {r['coverage_pct']:.1f}%"
                        f"  found {r['survivors_found_pct']:.1f}%"
                        f"  UAVs up {r['uavs_alive']}  round {rounds.round}"
                        f"{db_counts(db_url) if db_url else ''}{seen.text()}")

            def print_new() -> int:
                for i in range(shown, len(rows)):  # every episode gets its line, even two in one second
                    print(f"{title}: episode {i + 1}/{m.episodes}  {text(rows[i])}", flush=True)
                return len(rows)

            while env.proc.poll() is None and failed is None:
                time.sleep(0.2)
                if hook:
                    hook.step()
                if rows and time.monotonic() >= next_text and (progress or len(rows) > shown):
                    next_text = time.monotonic() + 1.0
                    if progress:
                        progress.update(task, completed=len(rows), last=text(rows[-1]))
                    else:
                        shown = print_new()
                for s in services[:-1]:
                    if s.proc.poll() is not None:
                        if s.restartable and s.restarts < m.restarts:
                            s.restarts += 1
                            s.start(spare=spares.take(s.spare) if s.spare else None)
                        else:
                            failed = f"{s.name} died (exit code {s.proc.returncode})"
            reader.join(timeout=30)  # the env has exited; its last rows may still be on their way (a busy machine)
            if progress:
                progress.update(task, completed=len(rows))
            elif failed is None:
                shown = print_new()  # the episodes that ended after the last look (the env may exit within a second)
    except KeyboardInterrupt as stop:
        failed = "terminated" if isinstance(stop, Terminated) else "interrupted"
    finally:
        if hook:
            hook.finished()
        # what the database and perception hold at the end (printed whatever happened), before they stop
        final_counts = (db_counts(db_url) if db_url else "") + seen.text()
        spares.close()
        watch.close()
        for s in reversed(services):
            s.stop()
        if hook:
            hook.closed()
    (m.out / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    if failed in ("interrupted", "terminated"):
        return 130 if failed == "interrupted" else 143
    if failed or env.proc.returncode != 0 or len(rows) < m.episodes:
        print(f"dreus up: {failed or f'env exited with code {env.proc.returncode}'} (logs in {m.out}){final_counts}",
              flush=True)
        return 1
    print(f"mission {m.mission} complete: {len(rows)} episodes; last coverage {rows[-1]['coverage_pct']:.1f}%,"
          f" found {rows[-1]['survivors_found_pct']:.1f}%{final_counts} (logs and episodes.jsonl in {m.out})",
          flush=True)
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("up", help="start the whole swarm as separate processes and follow the mission")
    option = functools.partial(add_field_option, p, Mission)
    option("scenario")
    p.add_argument("--uavs", type=int, help="swarm size (default: the scenario's)")
    for name in ("episodes", "per_process", "aggregator", "k", "mission", "seed", "deadline_ms"):
        option(name)
    option("checkpoint", metavar="FILE")
    option("router", metavar="ENDPOINT")
    option("restarts")
    option("out", metavar="DIR", help="logs, the database, outboxes and tokens go here")
    p.add_argument("--no-db", action="store_true", help="fly without the swarm database")
    option("db_port")
    option("perception", choices=PERCEPTION,
           help="real: rendered cameras through the perception workers (default with the database); "
                "sim: the env's simulated sightings; off (default without it)")
    option("detectors")
    option("camera_every")
    p.set_defaults(func=lambda a: up(config_from_args(Mission, a, db=not a.no_db)))
