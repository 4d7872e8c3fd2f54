"""Shedding abusive HTTP clients: a header deadline, and caps on connections in all and per client.

uvicorn bounds idle keep-alive connections (``timeout_keep_alive``) but not a connection that never
finishes its request headers, and it accepts connections until the process runs out of file
handles: a few thousand slow clients ("slowloris") stop ``/healthz`` from answering. This protocol
(uvicorn's httptools one, which the service uses anyway) closes a connection whose headers are not
complete ``header_timeout_s`` after it opened or after its request began, and refuses a connection
beyond ``max_connections`` in all or ``max_per_client`` from one address by closing it at once, so
one client cannot take the handles that everyone else needs. Trade-off: a legitimate client on a
very slow link that needs more than the deadline to send its headers is cut off too.
"""

from __future__ import annotations

import asyncio
from collections import Counter
from dataclasses import dataclass

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from services.common.config import check, setting


@dataclass(frozen=True)
class ConnectionLimits:
    header_timeout_s: float = setting(10.0, 0.1, 3600.0, doc="a request's headers must be complete by then")
    keepalive_s: float = setting(5.0, 0.1, 3600.0, doc="an idle keep-alive connection is closed after this")
    max_connections: int = setting(1000, 1, 1_000_000, doc="open connections in all")
    max_per_client: int = setting(64, 1, 1_000_000, doc="open connections from one address")

    def __post_init__(self) -> None:
        check(self)

    def protocol(self) -> type[asyncio.Protocol]:
        """uvicorn's ``http`` protocol class, bound to these limits (each server its own counts)."""
        return type("GuardedHttp", (_GuardedHttp,), {"limits": self, "per_client": Counter(), "refused": Counter()})


class _GuardedHttp(HttpToolsProtocol):
    limits: ConnectionLimits
    per_client: Counter  # open connections by address, shared by the server's connections
    refused: Counter  # connections closed by a cap or the deadline, by reason (for /metrics)

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._deadline: asyncio.TimerHandle | None = None
        self._ip = self.client[0] if self.client else ""
        self.per_client[self._ip] += 1
        if len(self.connections) > self.limits.max_connections:
            self._refuse("max_connections")
        elif self.per_client[self._ip] > self.limits.max_per_client:
            self._refuse("max_per_client")
        else:
            self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        self.per_client[self._ip] -= 1
        if self.per_client[self._ip] <= 0:
            del self.per_client[self._ip]
        super().connection_lost(exc)

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._arm()  # the next request on a keep-alive connection has its own deadline

    def on_headers_complete(self) -> None:
        self._disarm()
        super().on_headers_complete()

    def _arm(self) -> None:
        self._disarm()
        self._deadline = self.loop.call_later(self.limits.header_timeout_s, self._refuse, "header_timeout")

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _refuse(self, reason: str) -> None:
        self.refused[reason] += 1
        self._disarm()
        if not self.transport.is_closing():
            self.transport.close()
