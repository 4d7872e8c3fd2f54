"""Prometheus text exposition (format 0.0.4) for the REST API, without a client library.

Two series are kept by the API itself: ``dreus_db_http_requests_total{method,route,status}`` and the
latency histogram ``dreus_db_http_request_duration_ms{route}``. ``route`` is the route *template*
(``/survivors/{survivor_id}``), never the raw path, so a client walking ids cannot grow the label set
without bound. Everything else (ingestion counters, queue depths) is handed to :meth:`Metrics.render`
by its owner as a flat mapping and exposed as ``dreus_db_<key>`` gauges: this module does not know
the ingestion side and does not need to.

One lock guards the counters; an observation is a dict lookup and a short loop, far below a request's
cost, so a lock-free design would buy nothing.
"""

from __future__ import annotations

import math
import numbers
import re
import threading
from collections.abc import Mapping

BUCKETS_MS = (1.0, 2.5, 5.0, 10.0, 25.0, 50.0, 100.0, 250.0, 500.0, 1000.0)
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
PREFIX = "dreus_db_"
_BAD = re.compile(r"[^a-zA-Z0-9_]")


def sanitize(key: str) -> str:
    """A metric name fragment: every character outside ``[a-zA-Z0-9_]`` becomes ``_``."""
    return _BAD.sub("_", str(key)) or "_"


def _label(value: str) -> str:
    return str(value).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


def _num(value: float) -> str:
    value = float(value)
    if math.isnan(value):
        return "NaN"
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    return repr(int(value)) if value.is_integer() and abs(value) < 2**53 else repr(value)


def _le(bound: float) -> str:
    return f"{bound:g}"


class Metrics:
    """Thread-safe request counters and latency histograms; :meth:`render` writes the exposition text."""

    def __init__(self, buckets_ms: tuple[float, ...] = BUCKETS_MS) -> None:
        if list(buckets_ms) != sorted(set(buckets_ms)):
            raise ValueError("histogram buckets must be strictly increasing")
        self.buckets_ms = tuple(float(b) for b in buckets_ms)
        self._lock = threading.Lock()
        self._requests: dict[tuple[str, str, int], int] = {}
        self._hist: dict[str, list[float]] = {}  # route -> per-bucket counts (non-cumulative), +Inf, sum

    def observe(self, method: str, route: str, status: int, duration_ms: float) -> None:
        """Count one finished request and its latency."""
        slot = len(self.buckets_ms)
        for i, bound in enumerate(self.buckets_ms):
            if duration_ms <= bound:
                slot = i
                break
        with self._lock:
            key = (method, route, int(status))
            self._requests[key] = self._requests.get(key, 0) + 1
            hist = self._hist.get(route)
            if hist is None:
                hist = self._hist[route] = [0.0] * (len(self.buckets_ms) + 2)
            hist[slot] += 1
            hist[-1] += duration_ms

    def render(self, extra: Mapping[str, float | int] | None = None) -> str:
        """The exposition text: request counters, latency histograms, then ``extra`` as gauges."""
        with self._lock:
            requests = sorted(self._requests.items())
            hists = {route: list(h) for route, h in sorted(self._hist.items())}
        name = PREFIX + "http_requests_total"
        lines = [f"# HELP {name} HTTP requests answered, by method, route template and status.",
                 f"# TYPE {name} counter"]
        for (method, route, status), n in requests:
            lines.append(f'{name}{{method="{_label(method)}",route="{_label(route)}",status="{status}"}} {n}')
        name = PREFIX + "http_request_duration_ms"
        lines += [f"# HELP {name} HTTP request latency in milliseconds, by route template.",
                  f"# TYPE {name} histogram"]
        for route, hist in hists.items():
            r = _label(route)
            cumulative = 0.0
            for bound, n in zip(self.buckets_ms, hist, strict=False):
                cumulative += n
                lines.append(f'{name}_bucket{{route="{r}",le="{_le(bound)}"}} {_num(cumulative)}')
            count = cumulative + hist[len(self.buckets_ms)]
            lines.append(f'{name}_bucket{{route="{r}",le="+Inf"}} {_num(count)}')
            lines.append(f'{name}_sum{{route="{r}"}} {_num(hist[-1])}')
            lines.append(f'{name}_count{{route="{r}"}} {_num(count)}')
        seen = {PREFIX + "http_requests_total", PREFIX + "http_request_duration_ms"}
        for key, value in (extra or {}).items():
            name = PREFIX + sanitize(key)
            if name in seen or not isinstance(value, numbers.Real):
                continue  # a clash after sanitizing, or not a number: skip rather than emit a broken text
            seen.add(name)
            lines += [f"# TYPE {name} gauge", f"{name} {_num(value)}"]
        return "\n".join(lines) + "\n"
