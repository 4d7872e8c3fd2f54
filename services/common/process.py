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


_STOP = threading.Event()
_installed = False


def shutdown_event() -> threading.Event:
    """The process's one stop event, set by SIGTERM or SIGINT (call from the main thread).

    ``dreus`` installs it before it imports a service (torch, ultralytics: seconds on a busy machine),
    so a service told to stop while it is still starting records the signal instead of dying by it,
    and exits 0 as soon as its loop first looks.
    """
    global _installed
    if not _installed and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: _STOP.set())
        _installed = True
    return _STOP
