"""A userspace TCP proxy between a service and its router, for faults the kernel here cannot make.

``tc netem`` is not available on the project's machines, and the in-process link shaper
(``services/common/shaper.py``) acts on messages, above Zenoh. This proxy acts below Zenoh, on the
byte stream of its TCP link, so Zenoh's own machinery (keep-alives, the lease, reconnection,
re-declaring subscriptions) is what gets tested. A client points its ``--router`` at
:attr:`TcpProxy.endpoint` instead of the router; no root is needed.

What a :class:`ProxyState` does:

- ``delay_ms`` +/- ``jitter_ms``: every chunk read is held until its due time, in each direction. A
  chunk is never released before an earlier chunk of the same direction of the same connection (a
  TCP stream cannot reorder), so jitter shows up as bunching, not reordering. The trade-off: the
  delay applies per ``read()`` chunk, not per IP packet, which is what a TCP client sees anyway.
- ``blackhole``: connections stay open and are read, but nothing is forwarded (a stalled route).
  Zenoh notices only through its lease. The bytes dropped leave a hole in the stream, so a
  connection that lost bytes is reset when the blackhole is lifted (rather than letting Zenoh parse
  the middle of a frame); the client then reconnects as it would after a real outage.
- ``cut``: every live connection is reset at once, and new ones are accepted and reset at once
  (counted as ``refused``) until the state changes. The listening socket stays bound, so a
  restored proxy is on the same port for sure (no other process can take it in between); the
  client sees a reset instead of ECONNREFUSED, which Zenoh treats the same way (retry later).

Jitter is seeded per connection and direction (from ``seed``, the connection's number and the
direction), and one number is drawn per chunk whatever the settings, in the style of the shaper.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import math
import random
import socket
import struct
import threading
from collections import Counter
from dataclasses import dataclass, field

from services.common.process import check_endpoint

CHUNK = 65_536  # bytes per read: one chunk is the unit of delay
QUEUE_CHUNKS = 1024  # per direction; a full queue stops reading (back-pressure, like a full TCP window)
STAT_KEYS = ("accepted", "refused", "upstream_errors", "open", "bytes_up", "bytes_down", "delayed", "blackholed",
             "reset")


@dataclass(frozen=True)
class ProxyState:
    """The link's condition; replace it whole with :meth:`TcpProxy.set` (frozen: a state is a value)."""

    delay_ms: float = 0.0  # added to every chunk, each direction
    jitter_ms: float = 0.0  # +- uniform, seeded; chunks of one connection stay in order (TCP)
    blackhole: bool = False  # accept and read, forward nothing (a stalled link: Zenoh's lease then declares it dead)
    cut: bool = False  # close every connection and refuse new ones until restored

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
        for name in ("blackhole", "cut"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: must be true or false, got {getattr(self, name)!r}")


def parse_target(target: str) -> tuple[str, int]:
    """``tcp/HOST:PORT`` -> (host, port); anything else is a ValueError naming ``target``."""
    check_endpoint(target)
    proto, _, rest = target.partition("/")
    if proto != "tcp":
        raise ValueError(f"target: the proxy forwards TCP only, got {target!r}")
    host, _, port = rest.rpartition(":")
    return host.strip("[]"), int(port)


def _stream_seed(seed: int, conn: int, direction: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}\x00{conn}\x00{direction}".encode()).digest()[:8], "big")


def _reset(writer: asyncio.StreamWriter) -> None:
    """Close abortively (RST, SO_LINGER 0): the peer notices at once, as after a cut cable it would not."""
    sock = writer.get_extra_info("socket")
    with contextlib.suppress(OSError, AttributeError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    writer.transport.abort()


@dataclass(eq=False)
class _Conn:
    """One proxied connection: a client stream and its upstream twin, and their pump tasks."""

    number: int
    client: asyncio.StreamWriter
    upstream: asyncio.StreamWriter
    tasks: list[asyncio.Task] = field(default_factory=list)
    lost_bytes: bool = False  # the blackhole dropped some of its bytes: its stream has a hole

    def reset(self) -> None:
        for w in (self.client, self.upstream):
            _reset(w)
        for t in self.tasks:
            t.cancel()


class TcpProxy:
    """Listens on ``listen_host``:<port> (loopback by default; the host side of a network namespace's veth for
    services inside one) and forwards to a target endpoint; its state can change at run time."""

    def __init__(self, target: str, listen_port: int = 0, seed: int = 0, listen_host: str = "127.0.0.1") -> None:
        self.target, self.listen_host = target, listen_host
        self._host, self._port = parse_target(target)
        if isinstance(listen_port, bool) or not isinstance(listen_port, int) or not 0 <= listen_port <= 65535:
            raise ValueError(f"listen_port: must be an integer in [0, 65535], got {listen_port!r}")
        self.listen_port, self.seed = listen_port, int(seed)
        self._state = ProxyState()
        self._counts: Counter[str] = Counter()
        self._lock = threading.Lock()  # guards _counts (read from other threads)
        self._conns: set[_Conn] = set()
        self._numbers = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.Server | None = None
        self._thread: threading.Thread | None = None
        self._port_bound: int | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> TcpProxy:
        """Bind and serve from a daemon thread (its own asyncio loop); returns once listening."""
        if self._thread is not None:
            return self
        ready: dict[str, object] = {}
        started = threading.Event()

        def run() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                self._server = loop.run_until_complete(
                    asyncio.start_server(self._accept, self.listen_host, self.listen_port, reuse_address=True))
                self._port_bound = self._server.sockets[0].getsockname()[1]
            except OSError as exc:
                ready["error"] = exc
                started.set()
                loop.close()
                return
            started.set()
            try:
                loop.run_forever()
            finally:
                loop.run_until_complete(self._shutdown())
                loop.close()

        self._thread = threading.Thread(target=run, daemon=True, name=f"tcp-proxy-{self.target}")
        self._thread.start()
        started.wait()
        if "error" in ready:
            self._thread.join()
            self._thread = None
            raise OSError(f"listen_port: cannot listen on {self.listen_host}:{self.listen_port}: {ready['error']}")
        return self

    def close(self) -> None:
        """Reset every connection, stop listening and end the thread; safe to call twice."""
        if self._thread is None:
            return
        loop, thread = self._loop, self._thread
        self._thread = None
        if loop is not None and loop.is_running():
            loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=5.0)

    def __enter__(self) -> TcpProxy:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def endpoint(self) -> str:
        """``tcp/<listen_host>:<real port>``, for a client's ``--router``."""
        if self._port_bound is None:
            raise RuntimeError("endpoint: the proxy is not started")
        return f"tcp/{self.listen_host}:{self._port_bound}"

    @property
    def state(self) -> ProxyState:
        return self._state

    def set(self, state: ProxyState) -> None:
        """Change the link's condition; thread-safe. Returns after a cut has reset the live connections
        (and after lifting a blackhole has reset the connections it damaged), so a caller can rely on it."""
        if not isinstance(state, ProxyState):
            raise TypeError(f"state: expected ProxyState, got {type(state).__name__}")
        old, self._state = self._state, state
        if self._loop is None or self._thread is None:
            return
        reset_all = state.cut
        reset_damaged = old.blackhole and not state.blackhole
        if reset_all or reset_damaged:
            fut = asyncio.run_coroutine_threadsafe(self._reset_conns(damaged_only=not reset_all), self._loop)
            fut.result(timeout=5.0)

    def stats(self) -> dict[str, int]:
        """Connections accepted, refused (while cut), reset by the proxy, open now, upstream connect errors;
        bytes forwarded up (client -> target) and down; chunks delayed; chunks dropped by the blackhole
        (``blackholed``, which also counts a chunk read in the instant of a cut)."""
        with self._lock:
            out = {k: self._counts[k] for k in STAT_KEYS}
        out["open"] = len(self._conns)
        return out

    # ------------------------------------------------------------------ the loop's side
    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self._counts[key] += n

    async def _reset_conns(self, damaged_only: bool) -> None:
        for conn in list(self._conns):
            if not damaged_only or conn.lost_bytes:
                self._conns.discard(conn)
                conn.reset()
                self._count("reset")

    async def _shutdown(self) -> None:
        if self._server is not None:
            self._server.close()
        for conn in list(self._conns):
            conn.reset()
        self._conns.clear()
        pending = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for t in pending:
            t.cancel()
        await asyncio.gather(*pending, return_exceptions=True)

    async def _accept(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        if self._state.cut:
            self._count("refused")
            _reset(c_writer)
            return
        try:
            u_reader, u_writer = await asyncio.open_connection(self._host, self._port)
        except OSError:
            self._count("upstream_errors")
            _reset(c_writer)
            return
        if self._state.cut:  # cut while connecting
            self._count("refused")
            _reset(c_writer)
            _reset(u_writer)
            return
        self._numbers += 1
        conn = _Conn(self._numbers, c_writer, u_writer)
        self._conns.add(conn)
        self._count("accepted")
        conn.tasks = [asyncio.ensure_future(self._direction(conn, c_reader, u_writer, "up")),
                      asyncio.ensure_future(self._direction(conn, u_reader, c_writer, "down"))]

    async def _direction(self, conn: _Conn, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                         direction: str) -> None:
        """Pump one direction: read chunks, stamp each with its due time, write it when due, in order.

        Reading and writing are separate tasks joined by a bounded queue, so a long delay does not stop
        reading (the bytes in flight are the queue) and a slow peer stops it (back-pressure)."""
        rng = random.Random(_stream_seed(self.seed, conn.number, direction))
        queue: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue(QUEUE_CHUNKS)
        loop = asyncio.get_running_loop()
        last_due = -math.inf

        async def read() -> None:
            nonlocal last_due
            try:
                while chunk := await reader.read(CHUNK):
                    u = rng.random()  # one draw per chunk, whatever the state: settings never shift the stream
                    state = self._state
                    if state.blackhole or state.cut:
                        conn.lost_bytes = True
                        self._count("blackholed")
                        continue
                    delay_s = max(0.0, state.delay_ms + (2.0 * u - 1.0) * state.jitter_ms) / 1000.0
                    due = max(loop.time() + delay_s, last_due)  # never before an earlier chunk: TCP order
                    last_due = due
                    if delay_s > 0:
                        self._count("delayed")
                    await queue.put((due, chunk))
            except (ConnectionError, OSError):
                pass
            await queue.put(None)  # end of stream (or error): the writer closes the connection

        reading = asyncio.ensure_future(read())
        try:
            while (item := await queue.get()) is not None:
                due, chunk = item
                wait = due - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                if self._state.blackhole or self._state.cut:  # in flight when the link stalled
                    conn.lost_bytes = True
                    self._count("blackholed")
                    continue
                self._count("bytes_up" if direction == "up" else "bytes_down", len(chunk))  # before the peer can see it
                writer.write(chunk)
                await writer.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            reading.cancel()
            if conn in self._conns:  # one side ended: so does the connection, both ways
                self._conns.discard(conn)
                for w in (conn.client, conn.upstream):
                    with contextlib.suppress(Exception):
                        w.close()
                for t in conn.tasks:
                    if t is not asyncio.current_task():
                        t.cancel()
