"""The database service (``dreus db serve``): bus ingestion and the REST API in one process.

Threads: Zenoh's callback threads only decode and queue each write (never touching SQL, so a slow
disk never stalls the bus); one writer thread takes the queue in batches (up to ``batch_max``
writes, waiting at most ``batch_wait_ms`` for a batch to fill), applies each batch in one
transaction (``ingest.Ingestor``) and then publishes the acks, one ``Ack`` per sender on
``dreus/{m}/acks/{role}/{id}``; uvicorn serves the REST API in the main thread and handles
SIGTERM / SIGINT. Two queryables answer the swarm from memory: ``dreus/{m}/db/map`` (the shared
ground reward map) and ``dreus/{m}/db/survivors`` (known survivors, highest priority first).

Backpressure: the queue is bounded (``queue_max``). A write that finds it full is dropped *without
an ack*, so its outbox sends it again later: nothing is lost, and the bus never blocks on the disk.
"""

from __future__ import annotations

import argparse
import functools
import json
import queue
import socket
import threading
import time
from dataclasses import dataclass, field

from services.common import codec
from services.common.bus import Bus, BusConfig
from services.common.config import ConfigError, add_field_option, check, config_from_args, setting
from services.common.logs import event, get_logger
from services.common.process import shutdown_event
from services.db import admit
from services.db.engine import check_url, open_db
from services.db.events import EventHub
from services.db.geo import Georef
from services.db.http_guard import ConnectionLimits
from services.db.identify import MatchConfig
from services.db.ingest import _STATUS, Ingestor, MissionInfo, Write
from services.db.retention import purge_faces
from services.db.webhooks import Dispatcher, Notifier, WebhookConfig, sqlite_path

ACK_CHUNK = 1000  # write ids per Ack message
FULL_EVERY_S = 30.0  # a survivors announcement tells every console to re-read all survivors this often
PUSH_MAX = 20_000  # survivors changed since the last announcement pushed at most; more: "full"
DEBRIS_MAX = 10_000  # debris cubes told to the consoles at most


@dataclass(frozen=True)
class DbServiceConfig:
    db: str = "sqlite:///runs/dreus.sqlite"
    scenario: str = "small"
    overrides: dict = field(default_factory=dict)
    host: str = "127.0.0.1"
    port: int = setting(8080, 0, 65535, doc="REST port (0: any free port, printed at start)")
    tokens: str = ""  # YAML file of API tokens; else DREUS_DB_TOKENS
    cors: tuple = ()  # allowed browser origins; none by default
    bus: bool = True  # False: serve REST from the database only (no ingestion)
    batch_max: int = setting(2000, 1, 1_000_000, doc="writes per transaction at most")
    batch_wait_ms: int = setting(50, 0, 60_000, doc="wait this long for a batch to fill")
    queue_max: int = setting(200_000, 1, 10_000_000, doc="queued writes before new ones are refused")
    refresh_s: float = setting(2.0, 0.05, 3600.0, doc="re-score priorities this often")
    announce_s: float = setting(1.0, 0.0, 60.0, doc="tell /events streams what changed at most this often")
    cache_ms: int = setting(500, 0, 60_000, doc="list responses may be this old (0: no cache)")
    face_retention_s: float = setting(0.0, 0.0, 1e10, doc="delete a face thumbnail this long after it was "
                                      "stored (faces are personal data; 0: keep them)")
    connections: ConnectionLimits = field(default_factory=ConnectionLimits)  # slow and greedy clients shed
    georef: Georef = field(default_factory=Georef)  # where the grid lies on Earth (the WGS84 exports)
    webhooks: WebhookConfig = field(default_factory=WebhookConfig)  # alert deliveries: timeout and retries

    def __post_init__(self) -> None:
        check(self)
        check_url(self.db)


class DbService:
    """Ingestion of one mission's writes into the database (the writer thread and the bus wiring)."""

    def __init__(self, cfg: DbServiceConfig) -> None:
        from services.env.config import load_scenario

        self.cfg = cfg
        self.world = load_scenario(cfg.scenario, **cfg.overrides)
        self.engine, self.sessions = open_db(cfg.db)
        self.queue: queue.Queue[Write] = queue.Queue(cfg.queue_max)
        self.log = get_logger("db.0")
        self.bus: Bus | None = None
        self.ingest: Ingestor | None = None
        self.world_time_s = 0.0
        self.refused = 0
        self.http_refused: dict[str, int] = {}  # connections shed by http_guard, by reason
        self._stop = threading.Event()
        self._writer: threading.Thread | None = None
        self._mission = ""
        self.events: EventHub | None = None  # the REST API's /events hub: told what the batches changed
        self._changed: set[str] = set()  # kinds changed since they were last announced
        self._uav_states: dict[int, codec.UavState] = {}  # the latest state of each UAV not yet announced
        self._announced_at = 0.0
        self._full_at: float | None = None  # when a survivors announcement last said "full"
        self.webhooks: Dispatcher | None = None  # sends the alert webhooks' deliveries (main() starts it)
        self._perception: tuple[float, codec.PerceptionStats] | None = None  # (when, the manager's last stats)
        self._debris: tuple[int, list[list[int]]] | None = None  # (tick, cells) from the latest Tick
        self._debris_told = -1  # the tick of the debris last announced
        self._alerts_raised = 0  # the ingester's alerts_raised when last looked at
        self.faces_purged = 0  # face thumbnails deleted by the retention rule

    def start(self, bus: Bus | None, mission: str) -> None:
        """With ``bus``: load the mission's state, start the writer, subscribe and serve the queryables.
        Without: nothing to ingest (a REST-only reader of the database)."""
        self.bus, self._mission = bus, mission
        if bus is None:
            return
        w = self.world
        # the scenario's cell size and reacquaintance interval: one value for the world and the database
        match_cfg = MatchConfig(cell_m=w.cell_m, reacquaintance_s=w.reacquaintance_s)
        self.ingest = Ingestor(self.sessions, MissionInfo(mission, w.size_x, w.size_y, scenario=w.name,
                                                          cell_m=w.cell_m, initial_cell_reward=w.initial_cell_reward),
                               match_cfg, limits=admit.Limits.of(w))
        self._writer = threading.Thread(target=self._write_loop, name="db-writer", daemon=True)
        self._writer.start()
        k = bus.keys
        for key, kind, typ in ((k.sightings(), "sighting", codec.Sighting), (k.cells(), "cells", codec.CoveredCells),
                               (k.damage(), "damage", codec.DamageAssessment)):
            bus.subscribe(key, typ, self._enqueue(kind))
        bus.subscribe(k.uav("*", "state"), codec.UavState,
                      lambda key, msg: self._offer(Write("state", ("uav", str(msg.uav_id)), msg)))
        bus.subscribe(k.tick, codec.Tick, self._on_tick)
        bus.subscribe(k.perception_stats, codec.PerceptionStats, self._on_perception)
        bus.queryable(k.db_map, lambda key: self.ingest.reward_map())
        bus.queryable(k.db_survivors, lambda key: self.ingest.known_survivors())

    @property
    def mission(self) -> str:
        return self._mission

    def _enqueue(self, kind: str):
        def handler(key: str, msg: object) -> None:
            try:
                sender = self.bus.keys.sender_of(key)
            except ValueError:
                self.bus.counts["dropped:no_sender"] += 1
                return
            self._offer(Write(kind, sender, msg))

        return handler

    def _offer(self, w: Write) -> None:
        try:
            self.queue.put_nowait(w)
        except queue.Full:
            self.refused += 1  # not acked: the sender's outbox resends it

    def _on_tick(self, key: str, msg: codec.Tick) -> None:
        reason = admit.tick_problem(msg, self._mission, self.ingest.limits, self.ingest.clock)
        if reason is not None:
            self.bus.counts[f"rejected_tick_{admit.tag(reason)}"] += 1
            self.bus.warn(f"tick:{admit.tag(reason)}", "refused a tick", key=key, reason=reason)
            return
        self.ingest.clock.advance(msg.tick, msg.episode, msg.world_time_s)
        self.world_time_s = max(self.world_time_s, msg.world_time_s)
        if msg.debris and (self._debris is None or msg.tick >= self._debris[0]):
            self._debris = (msg.tick, self._debris_cells(msg.debris))

    def _debris_cells(self, flat) -> list[list[int]]:
        """A Tick's debris as ``[x, y, z]`` cells, those inside the grid only, at most ``DEBRIS_MAX``."""
        w, d = self.world, list(flat)
        cells = [d[i:i + 3] for i in range(0, len(d) - 2, 3)]
        return [c for c in cells if c[0] < w.size_x and c[1] < w.size_y and c[2] < w.size_z][:DEBRIS_MAX]

    def _on_perception(self, key: str, msg: codec.PerceptionStats) -> None:
        """The perception manager's latest stats (queue depths, drops), for /metrics and the console."""
        self._perception = (time.monotonic(), msg)

    def perception_stats(self) -> dict[str, float | int]:
        """``perception_*`` gauges from the manager's last report (none before one came): frames in,
        sightings, bad frames, queue depth and drops summed over the stages and per stage, and the
        report's age in seconds."""
        if self._perception is None:
            return {}
        at, st = self._perception
        out: dict[str, float | int] = {"perception_age_s": round(time.monotonic() - at, 3),
                                       "perception_frames_in": st.frames_in, "perception_sightings": st.sightings,
                                       "perception_bad_frames": st.bad_frames,
                                       "perception_bad_face_crops": st.bad_face_crops,
                                       "perception_queue_depth": sum(g.depth for g in st.stages),
                                       "perception_dropped": sum(g.dropped for g in st.stages)}
        for g in st.stages:
            if g.stage.isidentifier():
                out.update({f"perception_{g.stage}_depth": g.depth, f"perception_{g.stage}_dropped": g.dropped,
                            f"perception_{g.stage}_replicas": g.replicas})
        return out

    def _write_loop(self) -> None:
        last_refresh = time.monotonic()
        while True:
            batch = self._take()
            if batch:
                try:
                    acks = self.ingest.apply(batch)
                except Exception as exc:  # noqa: BLE001 - not acked, so resent; the service keeps running
                    event(self.log, "batch failed (not acked; senders will resend)", size=len(batch),
                          error=f"{type(exc).__name__}: {exc}")
                    time.sleep(0.2)
                else:
                    self._ack(acks)
                    self._note_changes(batch)
            if time.monotonic() - last_refresh >= self.cfg.refresh_s:
                last_refresh = time.monotonic()
                try:
                    raised = self.ingest.refresh(self.world_time_s)
                except Exception as exc:  # noqa: BLE001
                    event(self.log, "priority refresh failed", error=f"{type(exc).__name__}: {exc}")
                else:
                    if len(self.ingest.survivors):
                        self._changed.add("survivors")  # priorities re-scored (time since last seen grew)
                    if raised:
                        self._changed.add("alerts")
                self._purge_faces()
            self._announce()
            if self._stop.is_set() and self.queue.empty():
                return

    def _purge_faces(self) -> None:
        if not self.cfg.face_retention_s:
            return
        try:
            n = purge_faces(self.sessions, self.cfg.face_retention_s)
        except Exception as exc:  # noqa: BLE001 - tried again at the next refresh
            event(self.log, "face retention purge failed", error=f"{type(exc).__name__}: {exc}")
            return
        if n:
            self.faces_purged += n
            event(self.log, "deleted face thumbnails past their retention", deleted=n,
                  retention_s=self.cfg.face_retention_s)

    def _note_changes(self, batch: list[Write]) -> None:
        """Remember what an applied batch changed, for the next announcement."""
        listening = self.events is not None and self.events.subscribers > 0
        if self.ingest is not None and self.ingest.survivors.track_changes != listening:
            self.ingest.survivors.track_changes = listening  # a console reads everything when it connects
            self.ingest.survivors.touched.clear()
        if not listening:
            return
        kinds = {w.kind for w in batch}
        if "sighting" in kinds:
            self._changed.add("survivors")
        raised = self.ingest.counts["alerts_raised"] if self.ingest is not None else 0
        if raised != self._alerts_raised:  # told only when alerts were raised: each tells fifty consoles to refetch
            self._alerts_raised = raised
            self._changed.add("alerts")
        self._changed |= {name for kind, name in (("cells", "coverage"), ("damage", "damage")) if kind in kinds}
        for w in batch:
            st = w.msg
            if w.kind == "state" and (st.uav_id not in self._uav_states or st.tick >= self._uav_states[st.uav_id].tick):
                self._uav_states[st.uav_id] = st

    def _announce(self, now: float | None = None) -> None:
        """Tell the open /events streams what changed, at most every ``announce_s``: fifty consoles then
        refetch once a second, not once a batch, and the list cache answers all but the first."""
        hub = self.events
        now = time.monotonic() if now is None else now
        debris = self._debris if self._debris is not None and self._debris[0] != self._debris_told else None
        if hub is None or not (self._changed or self._uav_states or debris) or \
                now - self._announced_at < self.cfg.announce_s:
            return
        self._announced_at = now
        if not hub.subscribers:  # nobody to tell
            self._changed.clear()
            self._uav_states.clear()
            return
        events: list[tuple[str, dict | None]] = [
            (kind, self._survivors_news(now) if kind == "survivors" else None)
            for kind in ("survivors", "alerts", "coverage", "damage") if kind in self._changed]
        if debris is not None:
            self._debris_told = debris[0]
            events.append(("debris", {"tick": debris[0], "debris": debris[1]}))
        if self._uav_states:
            events.append(("uavs", {"uavs": [{"uav_id": st.uav_id, "tick": st.tick, "x": st.x, "y": st.y, "z": st.z,
                                              "status": _STATUS.get(st.status, "unknown")}
                                             for st in sorted(self._uav_states.values(), key=lambda s: s.uav_id)]}))
        hub.publish_many(events)  # one hand-over to each stream for the whole announcement
        self._changed.clear()
        self._uav_states.clear()

    def _survivors_news(self, now: float) -> dict:
        """The survivors announcement: the survivors that sightings changed since the last one, pushed
        (``changed``: columns id, x, y, priority, emotion, last_seen_s, sightings, from memory, serialized
        once for every console), or ``full``: re-read every survivor, every ``FULL_EVERY_S`` (priorities
        are re-scored without sightings; statuses change with alerts) and when too many changed."""
        surv = self.ingest.survivors if self.ingest is not None else None
        rows = surv.take_changes() if surv is not None else None
        full = (self._full_at is None or now - self._full_at >= FULL_EVERY_S
                or (rows is not None and rows.size > PUSH_MAX))
        if full:
            self._full_at = now
            return {"full": True}
        return {"full": False, "changed": surv.changes(rows) if rows is not None and rows.size else {}}

    def _take(self) -> list[Write]:
        try:
            batch = [self.queue.get(timeout=0.1)]
        except queue.Empty:
            return []
        end = time.monotonic() + self.cfg.batch_wait_ms / 1000
        while len(batch) < self.cfg.batch_max:
            left = end - time.monotonic()
            try:
                batch.append(self.queue.get(timeout=left) if left > 0 else self.queue.get_nowait())
            except queue.Empty:
                break
        return batch

    def _ack(self, acks: dict[tuple[str, str], list[str]]) -> None:
        if self.bus is None:
            return
        for (role, ident), ids in acks.items():
            try:
                key = self.bus.keys.acks(role, ident)
            except ConfigError:
                continue
            for lo in range(0, len(ids), ACK_CHUNK):
                self.bus.publish(key, codec.Ack(write_ids=ids[lo:lo + ACK_CHUNK]))
            self.bus.counts["acked"] += len(ids)

    def stop(self, timeout: float = 10.0) -> None:
        """Apply what is queued, then stop the writer."""
        self._stop.set()
        if self._writer is not None:
            self._writer.join(timeout)

    def ready(self) -> tuple[bool, str]:
        if not self.cfg.bus:
            return True, "ok (REST only, no ingestion)"
        if self._writer is None or not self._writer.is_alive():
            return False, "the writer thread is not running"
        if self.bus is None or self.bus.session is None:
            return False, "not on the bus"
        return True, "ok"

    def stats(self) -> dict[str, float | int]:
        out: dict[str, float | int] = dict(self.ingest.stats()) if self.ingest else {}
        out.update(queue_depth=self.queue.qsize(), refused_queue_full=self.refused, faces_purged=self.faces_purged)
        out.update({f"http_refused_{k}": v for k, v in self.http_refused.items()})
        if self.webhooks is not None:
            out.update(self.webhooks.stats())
        out.update(self.perception_stats())
        if self.bus is not None:
            out.update({f"bus_{k}": v for k, v in self.bus.counts.items() if isinstance(v, int)})
        return out


def bind(host: str, port: int) -> socket.socket:
    """A listening socket (port 0: any free port), bound before uvicorn starts so the port is known."""
    try:
        sock = socket.create_server((host, port), reuse_port=False)
    except OSError as exc:
        raise ConfigError(f"port: cannot listen on {host}:{port} ({exc.strerror})") from None
    # asyncio sets TCP_NODELAY only on sockets made with proto=IPPROTO_TCP, and create_server's has proto 0:
    # without it, Nagle + delayed ACKs add ~40 ms to every keep-alive request. Accepted sockets inherit it.
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _server(config, hub: EventHub):  # uvicorn is imported lazily, so the class is made here
    """uvicorn's Server that ends the /events streams first when it shuts down (an open stream would
    hold the shutdown until ``timeout_graceful_shutdown``)."""
    import uvicorn

    class Server(uvicorn.Server):
        async def shutdown(self, sockets=None) -> None:
            hub.close()
            await super().shutdown(sockets)

    return Server(config)


def main(bus_cfg: BusConfig, cfg: DbServiceConfig) -> int:
    """Serve until SIGTERM / SIGINT (uvicorn's handlers), then drain the queue and close the bus."""
    import uvicorn

    from services.db.api import create_app
    from services.db.auth import AuthConfig

    auth = AuthConfig.load(cfg.tokens or None)  # no tokens: refuse to start (ConfigError, exit 2)
    service = DbService(cfg)
    service.events = hub = EventHub()
    sock = bind(cfg.host, cfg.port)
    bus = Bus(bus_cfg, "db", 0) if cfg.bus else None
    path = sqlite_path(cfg.db)
    notifier = Notifier(cfg.georef) if path is not None else None  # the webhook outbox is SQLite's
    dispatcher: Dispatcher | None = None
    try:
        if bus is not None:
            bus.open()
        service.start(bus, bus_cfg.mission)
        if notifier is not None:  # deliveries pending from before a crash are due at once
            dispatcher = Dispatcher(path, service.sessions, notifier, cfg.webhooks).start()
            service.webhooks = dispatcher
            if service.ingest is not None:
                service.ingest.survivors.notifier = notifier
        app = create_app(service.sessions, service.mission, auth, stats=service.stats, ready=service.ready,
                         cors_origins=tuple(cfg.cors), cache_s=cfg.cache_ms / 1000, georef=cfg.georef,
                         events=hub, webhooks=notifier)
        port = sock.getsockname()[1]
        print(json.dumps({"db": service.engine.url.render_as_string(hide_password=True),
                          "http": f"http://{cfg.host}:{port}", "mission": service.mission}), flush=True)
        limits = cfg.connections
        protocol = limits.protocol()
        service.http_refused = protocol.refused  # on /metrics as dreus_db_http_refused_<reason>
        server = _server(uvicorn.Config(app, log_level="warning", access_log=False, http=protocol,
                                        timeout_keep_alive=limits.keepalive_s, timeout_graceful_shutdown=5),
                         hub)
        # uvicorn handles SIGTERM / SIGINT while it serves, then re-raises the signal to the handler that was
        # there before: this one only records it, so the queue is drained and the process exits 0
        if not shutdown_event().is_set():  # a SIGTERM during start-up: stop without serving
            server.run(sockets=[sock])
    finally:
        service.stop()
        if dispatcher is not None:
            dispatcher.stop()
        if bus is not None:
            event(service.log, "db stopping", **service.stats())
            bus.close()
        sock.close()
    return 0


def cmd_migrate(args: argparse.Namespace) -> int:
    check_url(args.db)
    engine, _ = open_db(args.db)
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        print(json.dumps({"db": engine.url.render_as_string(hide_password=True),
                          "revision": MigrationContext.configure(conn).get_current_revision()}))
    return 0


def cmd_token(args: argparse.Namespace) -> int:
    import secrets

    print(secrets.token_urlsafe(32))
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("db", help="the shared swarm database: serve (bus ingestion + REST), migrate, token")
    dsub = p.add_subparsers(dest="db_command", required=True, parser_class=type(p))
    s = dsub.add_parser("serve", help="ingest the swarm's writes from the bus and serve the REST API")
    option = functools.partial(add_field_option, s, DbServiceConfig)
    option("db", metavar="URL", help="SQLAlchemy URL (sqlite:///FILE or postgresql+psycopg://...)")
    BusConfig.add_arguments(s)
    option("scenario", help="the mission's preset (its grid size)")
    option("host", help="REST address to listen on")
    option("port")
    option("tokens", metavar="FILE", help="API tokens (YAML); default: DREUS_DB_TOKENS")
    option("cors", nargs="+", type=str, metavar="ORIGIN", help="browser origins allowed (none by default)")
    s.add_argument("--no-bus", action="store_true", help="serve REST only, no ingestion")
    for name in ("batch_max", "batch_wait_ms", "queue_max", "refresh_s", "announce_s", "cache_ms", "face_retention_s"):
        option(name)
    limit = functools.partial(add_field_option, s, ConnectionLimits)
    limit("header_timeout_s", "--header-timeout", metavar="S",
          help="close a connection whose request headers are not complete after S seconds")
    limit("keepalive_s", "--keepalive", metavar="S", help="idle keep-alive limit")
    limit("max_connections")
    limit("max_per_client")
    place = functools.partial(add_field_option, s, Georef)
    place("origin_lat", metavar="DEG", help="georeference for the WGS84 exports")
    place("origin_lon", metavar="DEG")
    place("cell_m", "--geo-cell-m", metavar="M")
    place("rotation_deg", "--rotation", metavar="DEG")
    hook = functools.partial(add_field_option, s, WebhookConfig)
    hook("timeout_s", "--webhook-timeout-s", metavar="S", help="alert webhooks:")
    hook("retry_s", "--webhook-retry-s", metavar="S")
    hook("max_retry_s", "--webhook-max-retry-s", metavar="S")
    hook("attempts", "--webhook-attempts", metavar="N")
    s.set_defaults(func=lambda a: main(BusConfig.from_args(a), config_from_args(
        DbServiceConfig, a, cors=tuple(a.cors), bus=not a.no_bus, connections=config_from_args(ConnectionLimits, a),
        georef=config_from_args(Georef, a), webhooks=config_from_args(WebhookConfig, a))))
    mg = dsub.add_parser("migrate", help="create or upgrade the database schema to the latest revision")
    add_field_option(mg, DbServiceConfig, "db", metavar="URL", help="SQLAlchemy URL of the database to migrate")
    mg.set_defaults(func=cmd_migrate)
    tk = dsub.add_parser("token", help="print a new random API token (for the tokens file)")
    tk.set_defaults(func=cmd_token)
    from services.db import feed

    feed.add_cli(dsub)
