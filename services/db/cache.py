"""A short-lived cache of the REST API's list responses (micro-caching), as pure ASGI middleware.

Rescue teams' dashboards poll the same few views (the survivor list by priority, the alerts, the
coverage map) many times a second between them, while the data changes once per swarm tick. Serving
a list again within ``ttl_s`` from memory costs microseconds instead of a query, a count and a
serialisation (about 2-5 ms of one core each, 120 ms for the coverage PNG), so a ground station on a
small machine keeps its tail latency under load. The trade-off is staleness: a list may be up to
``ttl_s`` old (0.5 s by default: less than one tick of the swarm; 0 turns the cache off).

Rules that keep it safe:

- only ``GET`` of the list routes in ``paths`` (never ``/survivors/{id}``, which can carry a face
  encoding for an admin), keyed by path and query string, and only ``200`` responses are kept;
- a request is answered from the cache only when its bearer token is valid (checked here with the
  same constant-time store; every list route needs the lowest role, ``reader``), so the cache never
  turns a 401 into a 200; anything else goes through the app as usual;
- any successful ``POST`` / ``PUT`` (an alert acknowledged, a model uploaded) clears the cache, so a
  responder sees their own change at once.

Single flight: while one request for a key is being answered by the app, identical requests (same path
and query, a valid token) wait for its response instead of running the same query beside it. Fifty
consoles told of a change at the same moment then cost one export of every survivor, not fifty (the
thundering herd that made 50 consoles slow ingestion by 67 %, profiled in ``bench/db_bench.py``).
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from types import SimpleNamespace

from services.db.auth import AuthConfig

LIST_PATHS = frozenset({"/survivors", "/alerts", "/coverage", "/damage", "/uavs"})


class ResponseCache:
    """ASGI middleware: ``app = ResponseCache(app, auth, ttl_s)``."""

    def __init__(self, app: Callable, auth: AuthConfig, ttl_s: float = 0.5, paths: frozenset[str] = LIST_PATHS,
                 max_entries: int = 1024, clock: Callable[[], float] = time.monotonic,
                 stats: dict[str, int] | None = None) -> None:
        self.app, self.auth, self.ttl_s, self.paths = app, auth, ttl_s, paths
        self.max_entries, self.clock = max_entries, clock
        self._store: dict[tuple[str, bytes], tuple[float, list, bytes]] = {}
        self._lock = threading.Lock()
        self._inflight: dict[tuple[str, bytes], asyncio.Future] = {}  # keys being answered now (on the loop)
        self.stats = stats if stats is not None else {}
        self.stats.update(cache_hits=0, cache_misses=0, cache_joined=0)

    def clear(self) -> None:
        with self._lock:
            self._store.clear()

    def _token_ok(self, scope: dict) -> bool:
        for name, value in scope.get("headers", ()):
            if name == b"authorization":
                scheme, _, token = value.decode("latin-1").partition(" ")
                return scheme.lower() == "bearer" and self.auth.authenticate(token.strip()) is not None
        return False

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http" or self.ttl_s <= 0:
            await self.app(scope, receive, send)
            return
        method = scope["method"]
        if method in ("POST", "PUT", "PATCH", "DELETE"):
            await self._write_through(scope, receive, send)
            return
        if method != "GET" or scope["path"] not in self.paths:
            await self.app(scope, receive, send)
            return
        key = (scope["path"], scope.get("query_string", b""))
        now = self.clock()
        with self._lock:
            entry = self._store.get(key)
        if entry is not None and now - entry[0] < self.ttl_s and self._token_ok(scope):
            self.stats["cache_hits"] += 1
            await self._replay(scope, send, entry[1], entry[2])
            return
        running = self._inflight.get(key)
        if running is not None and self._token_ok(scope):  # the same request is being answered: share it
            got = await asyncio.shield(running)
            if got is not None:
                self.stats["cache_joined"] += 1
                await self._replay(scope, send, *got)
                return
        self.stats["cache_misses"] += 1
        if running is not None:
            await self._fill(key, now, scope, receive, send)
            return
        future: asyncio.Future = asyncio.get_running_loop().create_future()
        self._inflight[key] = future
        got = None
        try:
            got = await self._fill(key, now, scope, receive, send)
        finally:
            del self._inflight[key]
            future.set_result(got)  # None (not a 200, or it failed): the waiters ask the app themselves

    @staticmethod
    async def _replay(scope: dict, send: Callable, headers: list, body: bytes) -> None:
        scope["route"] = SimpleNamespace(path=scope["path"])  # the list paths are their own route templates
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    async def _fill(self, key: tuple[str, bytes], now: float, scope: dict, receive: Callable,
                    send: Callable) -> tuple[list, bytes] | None:
        """Answer through the app, keeping a 200 (its headers and body, also returned) for ``ttl_s``."""
        start: dict = {}
        chunks: list[bytes] = []
        kept: list[tuple[list, bytes]] = []

        async def capture(message: dict) -> None:
            if message["type"] == "http.response.start":
                start.update(message)
            elif message["type"] == "http.response.body":
                chunks.append(message.get("body", b""))
                if not message.get("more_body") and start.get("status") == 200:
                    kept.append((list(start.get("headers", [])), b"".join(chunks)))
                    with self._lock:
                        if len(self._store) >= self.max_entries:
                            self._store.clear()
                        self._store[key] = (now, *kept[0])
            await send(message)

        await self.app(scope, receive, capture)
        return kept[0] if kept else None

    async def _write_through(self, scope: dict, receive: Callable, send: Callable) -> None:
        async def watch(message: dict) -> None:
            if message["type"] == "http.response.start" and 200 <= message["status"] < 300:
                self.clear()
            await send(message)

        await self.app(scope, receive, watch)
