"""A service's Zenoh session: configuration, typed and counted pub/sub, liveliness, shutdown.

Every DREUS process is a Zenoh *client* of a router with an explicit endpoint (multicast and gossip
scouting off: the topology is configured, not discovered, so a partition is a partition). This
module is the only place that touches the Zenoh API:

- ``BusConfig`` (from CLI flags or ``DREUS_ROUTER`` / ``DREUS_MISSION``) and ``zenoh_config``;
- ``Bus.open()`` waits for an unreachable router with a visible message, then fails clearly;
- ``publish`` encodes a protobuf message (the Zenoh encoding names its type) and goes through the
  seeded link shaper when one is set (fault injection);
- ``subscribe`` decodes and validates every sample; one that does not parse is dropped, counted and
  logged (rate-limited) and never reaches the handler; a handler that raises is counted and logged;
  the service keeps running either way;
- a liveliness token ``dreus/{m}/alive/{role}/{id}`` for as long as the session is open;
- under the fault harness (``DREUS_CHAOS=1`` in the environment, set by ``dreus chaos``) every
  session gets a seeded link shaper and follows the rules for its role published on
  ``dreus/{m}/chaos/links``, so faults reach every service without any of them knowing;
- services end on ``process.shutdown_event()`` (SIGTERM / SIGINT); their ``with Bus`` closes the
  session (a Zenoh process that does not close its session never exits).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import zenoh

from services.common import codec
from services.common.config import ConfigError, check, setting
from services.common.keys import Keys, check_name
from services.common.logs import Throttle, event, get_logger
from services.common.process import DEFAULT_ENDPOINT, check_endpoint
from services.common.shaper import LinkRule, LinkShaper


@dataclass(frozen=True)
class BusConfig:
    mission: str = "m1"
    connect: tuple = (DEFAULT_ENDPOINT,)
    mode: str = setting("client", choices=("client", "peer", "router"))
    listen: tuple = ()
    wait_s: float = setting(30.0, 0.0, 86_400.0, doc="how long to wait for the router at start")
    lease_ms: int = setting(3000, 100, 600_000, doc="a silent link is declared dead after this")
    # credentials for a router started with --credentials (Zenoh user/password authentication)
    user: str = ""
    password: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        check(self)
        check_name("mission", self.mission)
        for ep in (*self.connect, *self.listen):
            check_endpoint(ep)
        if self.mode == "client" and not self.connect:
            raise ConfigError("connect: a client needs at least one router endpoint")
        if bool(self.user) != bool(self.password):
            raise ConfigError("password: user and password go together")

    @property
    def keys(self) -> Keys:
        return Keys(self.mission)

    @classmethod
    def from_env(cls, **overrides: Any) -> BusConfig:
        """``DREUS_ROUTER`` (comma-separated endpoints), ``DREUS_MISSION``, ``DREUS_USER`` and
        ``DREUS_PASSWORD``, then overrides."""
        env: dict[str, Any] = {}
        for var, name in (("DREUS_USER", "user"), ("DREUS_PASSWORD", "password")):
            if os.environ.get(var):
                env[name] = os.environ[var]
        if os.environ.get("DREUS_ROUTER"):
            env["connect"] = tuple(e.strip() for e in os.environ["DREUS_ROUTER"].split(",") if e.strip())
        if os.environ.get("DREUS_MISSION"):
            env["mission"] = os.environ["DREUS_MISSION"]
        env.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**env)

    @staticmethod
    def add_arguments(parser: Any) -> None:
        """``--mission`` and ``--router``, the two options every bus service shares (``from_args``
        fills in what they leave out from the environment, then the defaults)."""
        parser.add_argument("--mission", default=None,
                            help="the mission id, a key prefix (default $DREUS_MISSION or m1)")
        parser.add_argument("--router", nargs="+", metavar="ENDPOINT",
                            help=f"router endpoints to connect to (default $DREUS_ROUTER or {DEFAULT_ENDPOINT})")

    @classmethod
    def from_args(cls, args: Any) -> BusConfig:
        """The configuration of a command whose parser had ``add_arguments``."""
        return cls.from_env(mission=args.mission, connect=tuple(args.router) if args.router else None)


def zenoh_config(cfg: BusConfig, connect_timeout_ms: int = 1000) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
        conf.insert_json5("connect/timeout_ms", str(connect_timeout_ms))
        # after a lost router, try again every 0.2 s growing to 1 s at most (Zenoh's default backoff grows
        # further, which left some clients off the bus for tens of seconds after a router restart)
        conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 200, "period_max_ms": 1000,
                                                       "period_increase_factor": 1.5}))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", str(cfg.lease_ms))
    conf.insert_json5("adminspace/enabled", "true")
    if cfg.user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(cfg.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(cfg.password))
    return conf


class Bus:
    """One service's session on the bus, as role/ident (e.g. ``uav``/``3``, ``env``/``0``)."""

    def __init__(self, cfg: BusConfig, role: str, ident: int | str = 0, shaper: LinkShaper | None = None,
                 log: logging.Logger | None = None) -> None:
        self.cfg, self.keys = cfg, cfg.keys
        self.role, self.ident = check_name("role", role), check_name("id", ident)
        self.shaper = shaper
        self.log = log or get_logger(f"{role}.{ident}")
        self.counts: Counter[str] = Counter()
        self._warned = Throttle(1.0)
        self._publishers: dict[str, Any] = {}
        self._declared: list[Any] = []
        self._resync_stops: list[threading.Event] = []
        self.session: zenoh.Session | None = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> Bus:
        """Connect, waiting up to ``wait_s`` for the router with a visible message."""
        deadline = time.monotonic() + self.cfg.wait_s
        warned = False
        while True:
            try:
                self.session = zenoh.open(zenoh_config(self.cfg))
                break
            except zenoh.ZError as exc:
                if time.monotonic() >= deadline:
                    raise ConfigError(f"router: {', '.join(self.cfg.connect)} unreachable after "
                                      f"{self.cfg.wait_s:g} s ({str(exc).split(' at ')[0]})") from None
                if not warned:
                    event(self.log, "waiting for the router", level=logging.WARNING,
                          router=list(self.cfg.connect), wait_s=self.cfg.wait_s)
                    warned = True
                time.sleep(0.2)
        self._declared.append(self.session.liveliness().declare_token(self.keys.alive(self.role, self.ident)))
        if os.environ.get("DREUS_CHAOS") == "1":
            self._follow_chaos(int(os.environ.get("DREUS_CHAOS_SEED", "0")))
        event(self.log, "on the bus", mission=self.cfg.mission, router=list(self.cfg.connect))
        return self

    def _follow_chaos(self, seed: int) -> None:
        """A link shaper driven by the harness's ``LinkRules`` (the newest version wins), and a thread that
        releases delayed messages when they are due even if this service publishes nothing more."""
        if self.shaper is None:
            self.shaper = LinkShaper(seed=seed)
        shaper, version = self.shaper, [0]

        def on_rules(key: str, msg: codec.LinkRules) -> None:
            if msg.version <= version[0]:
                return
            version[0] = msg.version
            shaper.set_rules([LinkRule(r.pattern, r.drop, r.delay_ms, r.jitter_ms, r.stall, r.cut, r.keep_order)
                              for r in msg.rules if r.role in (self.role, "*")])
            self.counts["chaos_rules"] = msg.version

        self.subscribe(self.keys.chaos_links, codec.LinkRules, on_rules)
        stop = threading.Event()

        def flusher() -> None:
            while not stop.wait(0.01):
                with contextlib.suppress(Exception):  # the session may be closing
                    shaper.flush()

        threading.Thread(target=flusher, daemon=True, name="chaos-flush").start()
        self._stop_flusher = stop

    def close(self) -> None:
        if self.session is None:
            return
        if getattr(self, "_stop_flusher", None) is not None:
            self._stop_flusher.set()
        for stop in self._resync_stops:
            stop.set()
        for entity in reversed(self._declared):
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()
        self.session.close()
        self.session = None

    def __enter__(self) -> Bus:
        return self.open() if self.session is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ pub/sub
    def publish(self, key: str, msg: Any, drop_when_congested: bool = False) -> str:
        """Encode and put ``msg`` on ``key`` (through the link shaper if there is one).

        By default a full send queue blocks the publisher (Zenoh's BLOCK congestion control): a
        lockstep tick must not lose an observation or an action to a momentary burst (with Zenoh's
        default, DROP, 4-5% of a 150-UAV tick's observations were lost and each loss cost a whole
        deadline). Streams where the newest sample is all that matters (camera frames) pass
        ``drop_when_congested=True``. Loss on purpose is the link shaper's job.
        """
        payload, encoding = codec.encode(msg), codec.encoding_of(msg)
        self.counts["published"] += 1
        if self.shaper is None:
            self._put(key, payload, encoding, drop_when_congested)
            return "sent"
        self.shaper.flush()
        return self.shaper.submit(key, payload, lambda k, p: self._put(k, p, encoding, drop_when_congested))

    def outbox_sender(self, msg_type: type | Mapping[str, type]) -> Callable[[str, str, bytes], None]:
        """The ``send`` of an :class:`~services.common.outbox.Outbox` whose payloads are encoded
        ``msg_type`` messages (or ``{key: type}`` for an outbox that carries several kinds): puts
        them on the bus as they are (through the shaper, if any)."""
        types = msg_type if isinstance(msg_type, Mapping) else None
        fixed = None if types is not None else codec.encoding_of(msg_type)

        def send(write_id: str, key: str, payload: bytes) -> None:
            encoding = fixed or codec.encoding_of(types[key])
            self.counts["outbox_sent"] += 1
            if self.shaper is None:
                self._put(key, payload, encoding, False)
            else:
                self.shaper.submit(key, payload, lambda k, p: self._put(k, p, encoding, False))

        return send

    def _put(self, key: str, payload: bytes, encoding: str, drop: bool) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            cc = zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK
            pub = self._publishers[key] = self.session.declare_publisher(key, encoding=encoding, congestion_control=cc)
            self._declared.append(pub)
        pub.put(payload)

    def subscribe(self, key: str, msg_type: type, handler: Callable[[str, Any], None]) -> None:
        """Call ``handler(key, message)`` for every valid ``msg_type`` sample on ``key``."""

        def on_sample(sample: zenoh.Sample) -> None:
            k = str(sample.key_expr)
            try:
                msg = codec.decode(sample.payload.to_bytes(), msg_type, str(sample.encoding))
                self.counts["received"] += 1
                handler(k, msg)
            except (codec.DecodeError, codec.ValidationError) as exc:  # the codec, or a handler checking content
                self.counts[f"dropped:{key}"] += 1
                self.counts["dropped"] += 1
                self.warn(key, "dropped a malformed message", key=k, reason=str(exc))
            except Exception as exc:  # noqa: BLE001 - a handler bug must not kill the service
                self.counts["handler_errors"] += 1
                self.warn(f"handler:{key}", "handler failed", key=k, error=f"{type(exc).__name__}: {exc}")

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    # ------------------------------------------------------------------ queries
    def queryable(self, key: str, handler: Callable[[str], Any]) -> None:
        """Answer ``get``s on ``key`` with the protobuf message ``handler(selector_key)`` returns
        (None: no answer); a handler that raises is counted and logged, and the query gets no reply."""

        def on_query(query: zenoh.Query) -> None:
            try:
                msg = handler(str(query.key_expr))
            except Exception as exc:  # noqa: BLE001 - a handler bug must not kill the service
                self.counts["handler_errors"] += 1
                self.warn(f"queryable:{key}", "queryable failed", key=key, error=f"{type(exc).__name__}: {exc}")
                return
            if msg is not None:
                query.reply(key, codec.encode(msg), encoding=codec.encoding_of(msg))

        self._declared.append(self.session.declare_queryable(key, on_query))

    def query(self, key: str, msg_type: type, timeout: float = 2.0) -> list[Any]:
        """``get`` on ``key``: every valid ``msg_type`` reply (malformed ones are dropped and counted)."""
        out = []
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                out.append(codec.decode(reply.ok.payload.to_bytes(), msg_type, str(reply.ok.encoding)))
            except codec.DecodeError as exc:
                self.counts["dropped"] += 1
                self.warn(f"query:{key}", "dropped a malformed reply", key=key, reason=str(exc))
        return out

    def warn(self, topic: str, msg: str, **fields: object) -> None:
        """A warning logged at most once a second per ``topic`` (the counts say how many there were)."""
        if self._warned.due(topic):
            event(self.log, msg, level=logging.WARNING, count=self.counts["dropped"], **fields)

    # ------------------------------------------------------------------ liveliness
    def declare_alive(self, role: str, ident: int | str) -> None:
        """One more liveliness token for this session (a UAV process announces each UAV it flies)."""
        self._declared.append(self.session.liveliness().declare_token(self.keys.alive(role, ident)))

    def alive(self, role: str) -> set[str]:
        """Ids of the ``role`` processes whose liveliness token is visible now."""
        replies = self.session.liveliness().get(self.keys.alive(role), timeout=1.0)
        return {self.keys.last_chunk(r.ok.key_expr) for r in replies if r.ok is not None}

    def watch_alive(self, role: str, callback: Callable[[str, bool], None], resync_s: float = 1.0) -> None:
        """``callback(id, is_alive)`` whenever a ``role`` process appears or disappears.

        Besides the liveliness subscriber, a thread asks who is alive every ``resync_s`` and reports
        the differences: after a router restart the re-declared subscriber is not sent the tokens that
        came back before it (found by the fault harness: the env went on with no UAV), so events alone
        are not enough. ``callback`` may therefore see an id reported alive twice; it must be idempotent."""
        known: set[str] = set()
        lock = threading.Lock()

        def report(ident: str, up: bool) -> None:
            with lock:
                if (ident in known) == up:
                    return
                (known.add if up else known.discard)(ident)
            callback(ident, up)

        def on_token(sample: zenoh.Sample) -> None:
            report(self.keys.last_chunk(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._declared.append(self.session.liveliness().declare_subscriber(
            self.keys.alive(role), on_token, history=True))
        stop = threading.Event()
        self._resync_stops.append(stop)

        def resync() -> None:
            missing: set[str] = set()  # gone only when missing from two answers running (an answer can race
            while not stop.wait(resync_s):  # with a token that has just come)
                try:
                    now = self.alive(role)
                except Exception:  # noqa: BLE001 - no router right now: try again next time
                    continue
                with lock:
                    gone, new = known - now, now - known
                for ident in new:
                    report(ident, True)
                for ident in gone & missing:
                    report(ident, False)
                missing = gone

        threading.Thread(target=resync, daemon=True, name=f"alive-{role}").start()

    def stats(self) -> dict[str, int]:
        out = dict(self.counts)
        if self.shaper is not None:
            out["shaper"] = self.shaper.stats()
        return out
