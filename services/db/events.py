"""Pushed updates: one server-sent-events stream, ``GET /events``, filtered by the token's role.

What is pushed is *what changed*: the changed survivors, UAV positions and debris come with their
events (serialized once for every stream); for the rest a console refetches the list it shows when
told (``/survivors``, ``/alerts`` ... are micro-cached with single flight, so fifty consoles refetching
after one announcement cost the database one query, not fifty). Events (``event:`` name, JSON ``data:``):

- ``hello`` ``{name, role}`` first, on every connection;
- ``survivors`` ``{full: true}`` (re-read every survivor: the first announcement, then every 30 s) or
  ``{full: false, changed: {id: [...], x, y, priority, emotion, last_seen_s, sightings}}``: the survivors
  that sightings changed since the last announcement, column by column, from the writer's memory;
- ``alerts`` ``{}``: alerts may have been raised; ``alert`` ``{id, state, by}``: one was acknowledged or
  resolved through the REST API;
- ``coverage`` ``{}``, ``damage`` ``{}``: cells covered, buildings assessed;
- ``uavs`` ``{uavs: [{uav_id, tick, x, y, z, status}]}``: the batch's latest state of each UAV;
- ``debris`` ``{tick, debris: [[x, y, z], ...]}``: where the moving debris is (from the env's Ticks);
- ``model`` ``{name, version}``: a model was uploaded, **admins only** (the role filter);
- ``resync`` ``{}``: this stream fell behind and events were dropped: refetch everything.

The ingestion announces at most once every ``announce_s`` (1 s; ``dreus db serve --announce-s``) what
the batches since the last announcement changed, so a stream of batches costs the consoles one
refetch a second, not one a batch, and the list cache answers all of them but the first.

Threads: the ingestion's writer thread calls :meth:`EventHub.publish`; each subscriber is an
``asyncio.Queue`` on the server's event loop, filled with ``call_soon_threadsafe``, so publishing
never blocks the writer on a slow console. A subscriber's queue is bounded: when it is full the
oldest events go and the stream says ``resync``. Every 15 s of silence a comment line keeps proxies
from closing the stream. At most ``max_subscribers`` streams are open (beyond: 503, retry later).
The browser's ``EventSource`` cannot send an ``Authorization`` header, and the token must never be
in a URL, so the console reads this stream with ``fetch`` (same format, same parser).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import threading
from collections import Counter
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import StreamingResponse

from services.db.auth import ROLES, Principal
from services.db.routes_data import Reader
from services.db.schemas import errors

KEEPALIVE_S = 15.0


@dataclass(eq=False)
class _Subscriber:
    principal: Principal
    loop: asyncio.AbstractEventLoop
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(256))
    dropped: int = 0

    def offer(self, item: tuple[int, str, str] | None) -> None:
        """On the loop's thread: queue ``item`` (None: the hub closed), dropping the oldest when full."""
        while self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(item)

    def offer_many(self, items: list[tuple[int, str, str]]) -> None:
        """On the loop's thread: queue ``items`` in order (see :meth:`offer`)."""
        for item in items:
            self.offer(item)


class EventHub:
    """Fan-out of change events to the open ``/events`` streams; :meth:`publish` may be called from any thread."""

    def __init__(self, max_subscribers: int = 200, queue_max: int = 256) -> None:
        self.max_subscribers, self.queue_max = max_subscribers, queue_max
        self._subs: set[_Subscriber] = set()
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._closed = False
        self.counts: Counter[str] = Counter()

    @property
    def subscribers(self) -> int:
        return len(self._subs)

    def subscribe(self, principal: Principal) -> _Subscriber:
        """A new stream's queue (on the running loop); HTTPException 503 when the hub is full or closed."""
        sub = _Subscriber(principal, asyncio.get_running_loop(), asyncio.Queue(self.queue_max))
        with self._lock:
            if self._closed:
                raise HTTPException(503, detail="the service is shutting down", headers={"Retry-After": "1"})
            if len(self._subs) >= self.max_subscribers:
                self.counts["refused"] += 1
                raise HTTPException(503, detail=f"{self.max_subscribers} event streams already open; retry later",
                                    headers={"Retry-After": "5"})
            self._subs.add(sub)
        return sub

    def unsubscribe(self, sub: _Subscriber) -> None:
        with self._lock:
            self._subs.discard(sub)

    def publish(self, kind: str, data: dict | None = None, role: str = "reader") -> None:
        """Send ``kind`` with ``data`` to every stream whose token has at least ``role``."""
        self.publish_many([(kind, data)], role)

    def publish_many(self, events: list[tuple[str, dict | None]], role: str = "reader") -> None:
        """Send several events (in order) to every stream whose token has at least ``role``: each is
        serialized once, and each stream is handed them all at once (one wake-up of the loop a stream,
        not one an event)."""
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}")
        if not events:
            return
        items = [(next(self._ids), kind, json.dumps(data or {}, separators=(",", ":"))) for kind, data in events]
        with self._lock:
            subs = [s for s in self._subs if s.principal.can(role)]
        self.counts["published"] += len(items)
        for sub in subs:
            try:
                sub.loop.call_soon_threadsafe(sub.offer_many, items)
            except RuntimeError:  # that stream's loop is closed: it is going away
                self.unsubscribe(sub)

    def close(self) -> None:
        """End every stream (at shutdown: an open stream would otherwise hold the server up)."""
        with self._lock:
            self._closed = True
            subs = list(self._subs)
        for sub in subs:
            with contextlib.suppress(RuntimeError):  # that stream's loop is already closed
                sub.loop.call_soon_threadsafe(sub.offer, None)

    def stats(self) -> dict[str, int]:
        return {"events_subscribers": self.subscribers, "events_published": self.counts["published"],
                "events_refused": self.counts["refused"]}


def _frame(event_id: int | None, kind: str, data: str) -> bytes:
    head = f"id: {event_id}\n" if event_id is not None else ""
    return f"{head}event: {kind}\ndata: {data}\n\n".encode()


router = APIRouter(responses=errors(401, 403, 422, 503))


@router.get("/events", tags=["events"], response_class=StreamingResponse,
            summary="Server-sent events: what changed (survivors, alerts, coverage, UAVs), filtered by role",
            responses={200: {"content": {"text/event-stream": {}},
                             "description": "an endless text/event-stream (see services/db/events.py)"}})
async def events(request: Request, principal: Reader) -> StreamingResponse:
    hub: EventHub = request.app.state.events
    sub = hub.subscribe(principal)

    async def stream() -> AsyncIterator[bytes]:
        try:
            yield b"retry: 2000\n" + _frame(None, "hello", json.dumps({"name": principal.name, "role": principal.role}))
            while True:
                try:
                    item = await asyncio.wait_for(sub.queue.get(), KEEPALIVE_S)
                except TimeoutError:
                    yield b": keepalive\n\n"
                    continue
                if item is None:
                    return
                chunk = []
                while item is not None:  # what is queued goes out in one write
                    if sub.dropped:
                        sub.dropped = 0
                        chunk.append(_frame(None, "resync", "{}"))
                    chunk.append(_frame(*item))
                    if sub.queue.empty():
                        break
                    item = sub.queue.get_nowait()
                yield b"".join(chunk)
                if item is None:  # the hub closed behind these
                    return
        finally:
            hub.unsubscribe(sub)

    return StreamingResponse(stream(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})
