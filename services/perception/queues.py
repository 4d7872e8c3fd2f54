"""The perception chain's queue discipline: bounded per-UAV queues and least-loaded dispatch (pure, no I/O).

The swarm must never wait for perception. Cameras produce frames at the tick rate whatever the
detectors manage, so between two stages every UAV has its own bounded queue, and when it is full
the *oldest* frame of that UAV is dropped (the newest view of a place is the useful one) and
counted. A global bound caps memory when many UAVs report at once: then the oldest frame without
detections anywhere goes first. Work leaves in this order:

1. items marked ``urgent`` (frames in which the previous stage found people) before the others;
2. within a class, round-robin over the UAVs (one busy UAV cannot starve the rest), and
3. oldest first within a UAV.

``Dispatcher`` shares the work among the N replicas of a stage by credits: a replica announces how
many items it can hold (its credits) and gets one back each time it reports one done; the next
item goes to the replica with the most free credits (least loaded; ties to the lowest id), and to
none when all are full, so a slow replica never gets a backlog of its own. Latency (queued to
dispatched) and drops are measured here; the bus shell publishes them.
"""

from __future__ import annotations

import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Item:
    source: Hashable  # the UAV
    payload: Any
    urgent: bool = False
    queued_at: float = 0.0
    seq: int = 0


@dataclass
class StageQueue:
    """Bounded per-source queues with drop-oldest backpressure and urgent-first, fair dequeueing."""

    per_source: int = 4
    total: int = 256
    clock: Callable[[], float] = time.monotonic
    drops: Counter = field(default_factory=Counter)  # reason -> count
    _q: dict[bool, OrderedDict] = field(default_factory=lambda: {True: OrderedDict(), False: OrderedDict()})
    _size: int = 0
    _seq: int = 0

    def __post_init__(self) -> None:
        if self.per_source < 1 or self.total < 1:
            raise ValueError(f"per_source and total must be >= 1, got {self.per_source}, {self.total}")

    def __len__(self) -> int:
        return self._size

    def depth(self, source: Hashable) -> int:
        return sum(len(q[source]) for q in self._q.values() if source in q)

    def offer(self, source: Hashable, payload: Any, urgent: bool = False) -> list[Item]:
        """Queue one item; return the items dropped to make room (oldest of the source, else globally)."""
        self._seq += 1
        item = Item(source, payload, urgent, self.clock(), self._seq)
        dropped = []
        if self.depth(source) >= self.per_source:
            dropped.append(self._pop_oldest(source=source, reason="source_full"))
        elif self._size >= self.total:
            dropped.append(self._pop_oldest(source=None, reason="queue_full"))
        self._q[urgent].setdefault(source, deque()).append(item)
        self._size += 1
        return dropped

    def take(self) -> Item | None:
        """The next item: urgent first, round-robin over sources, oldest first within a source."""
        for urgent in (True, False):
            q = self._q[urgent]
            if q:
                source, items = next(iter(q.items()))
                item = items.popleft()
                q.move_to_end(source)  # round-robin: this source goes behind the others
                if not items:
                    del q[source]
                self._size -= 1
                return item
        return None

    def _pop_oldest(self, source: Hashable | None, reason: str) -> Item:
        # the oldest non-urgent item (of the source, or anywhere); urgent ones only when there is nothing else
        for urgent in (False, True):
            q = self._q[urgent]
            keys = [source] if source is not None else list(q)
            best = min((q[k][0] for k in keys if k in q and q[k]), key=lambda it: it.seq, default=None)
            if best is not None:
                items = q[best.source]
                items.popleft()
                if not items:
                    del q[best.source]
                self._size -= 1
                self.drops[reason] += 1
                return best
        raise AssertionError("_pop_oldest on an empty queue")


@dataclass
class Dispatcher:
    """Least-loaded dispatch to a stage's replicas by credits."""

    capacity: dict[Hashable, int] = field(default_factory=dict)  # replica -> credits announced
    in_flight: Counter = field(default_factory=Counter)

    def announce(self, replica: Hashable, credits: int) -> None:
        """A replica is up (or changed its capacity); ``credits <= 0`` removes it."""
        if credits <= 0:
            self.capacity.pop(replica, None)
            self.in_flight.pop(replica, None)
        else:
            self.capacity[replica] = credits

    def pick(self) -> Hashable | None:
        """The replica with the most free credits (ties: the lowest id), or None when all are full."""
        free = [(self.capacity[r] - self.in_flight[r], r) for r in sorted(self.capacity, key=str)]
        best = max(free, key=lambda f: f[0], default=(0, None))
        if best[0] <= 0:
            return None
        self.in_flight[best[1]] += 1
        return best[1]

    def done(self, replica: Hashable, n: int = 1) -> None:
        if replica in self.in_flight:
            self.in_flight[replica] = max(0, self.in_flight[replica] - n)


@dataclass
class LatencyStats:
    """Queue-to-dispatch latencies of the last ``window`` items, in ms."""

    window: int = 1000
    _ms: deque = field(default_factory=deque)

    def add(self, ms: float) -> None:
        self._ms.append(ms)
        if len(self._ms) > self.window:
            self._ms.popleft()

    def summary(self) -> dict[str, float]:
        if not self._ms:
            return {"n": 0, "p50_ms": 0.0, "p99_ms": 0.0}
        a = np.fromiter(self._ms, float)
        return {"n": len(a), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}
