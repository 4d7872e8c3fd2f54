"""What every service process shares: endpoint checks and a shutdown signal."""

from __future__ import annotations

import signal
import threading

from services.common.config import ConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def check_endpoint(endpoint: str) -> str:
    """``tcp/HOST:PORT`` (or udp / quic / tls), else a ConfigError naming the endpoint."""
    proto, _, rest = str(endpoint).partition("/")
    host, _, port = rest.rpartition(":")
    if proto not in ("tcp", "udp", "tls", "quic") or not host or not port.isdigit() or int(port) > 65535:
        raise ConfigError(f"endpoint: {endpoint!r} is not PROTO/HOST:PORT (e.g. {DEFAULT_ENDPOINT})")
    return endpoint


def shutdown_event() -> threading.Event:
    """An event set by SIGTERM or SIGINT (call from the main thread)."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop
