"""A seeded, deterministic link shaper in the publish path, for fault injection.

The fault harness (DESIGN.md "Faults") needs the cheapest possible way to drop, delay, stall and
cut messages per key, reproducibly. This shaper sits between a service's ``publish`` and the real
put: each message is matched against an ordered list of :class:`LinkRule`s (first match wins; no
match means sent at once) and is then sent, delayed, held or dropped.

Determinism: every (rule pattern, key) pair has its own random stream seeded from
``(seed, pattern, key)``, and each submission under a rule draws exactly two numbers from it
(drop, jitter) whatever the rule's settings. So the same seed and the same submissions on a key
give the same drops and delays, regardless of traffic on other keys (whose interleaving depends
on thread timing in a real service) or of rules added for other keys. The trade-off: two keys
under one wildcard rule are independent streams, not one shared link-wide loss process.

Ordering: delayed messages are released in due-time order (ties: submission order), so jitter can
reorder messages as on a lossy datagram link; ``keep_order=True`` models a TCP-like link instead
(never released before an earlier message of the same rule). A stall holds messages and releases
them in submission order when the stall is lifted.

Nothing here imports Zenoh: ``send`` is a callable, so the harness and tests run without a network.
"""

from __future__ import annotations

import hashlib
import heapq
import itertools
import logging
import math
import random
import re
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import lru_cache

log = logging.getLogger("dreus.shaper")

SendFn = Callable[[str, bytes], None]
NO_RULE = "<unmatched>"  # stats bucket for messages that matched no rule

_FORBIDDEN = set("#?")  # reserved by Zenoh key expressions


# ---------------------------------------------------------------------- key expressions
def check_pattern(pattern: str) -> tuple[str, ...]:
    """Split a key expression into chunks, raising ValueError naming ``pattern`` when it is invalid.

    Accepted, as in Zenoh: non-empty ``/``-separated chunks; ``*`` (exactly one chunk), ``**`` (any
    number of chunks, zero included) and ``$*`` inside a chunk (any run of characters in the chunk).
    A bare ``*`` inside a longer chunk (``ab*``) is not a wildcard in Zenoh and is refused.
    """
    if not isinstance(pattern, str) or not pattern:
        raise ValueError(f"pattern: must be a non-empty key expression, got {pattern!r}")
    chunks = tuple(pattern.split("/"))
    for c in chunks:
        if not c:
            raise ValueError(f"pattern: {pattern!r} has an empty chunk (leading, trailing or double '/')")
        if _FORBIDDEN & set(c):
            raise ValueError(f"pattern: {pattern!r} contains a reserved character (# or ?)")
        if c not in ("*", "**") and "*" in c.replace("$*", ""):
            raise ValueError(f"pattern: {pattern!r}: use '*' or '**' as a whole chunk, or '$*' inside one")
    return chunks


@lru_cache(maxsize=1024)
def _chunk_regex(chunk: str) -> re.Pattern[str]:
    return re.compile(".*".join(re.escape(part) for part in chunk.split("$*")), re.DOTALL)


def _chunk_matches(pat: str, chunk: str) -> bool:
    if pat == "*":
        return True
    if "$*" not in pat:
        return pat == chunk
    return _chunk_regex(pat).fullmatch(chunk) is not None


@lru_cache(maxsize=4096)
def key_matches(pattern: str, key: str) -> bool:
    """Whether the concrete ``key`` is included in the key expression ``pattern``.

    ``*`` is exactly one chunk, ``**`` any number of chunks (so ``a/**`` matches ``a``, ``a/b`` and
    ``a/b/c``, and ``a/*`` matches only ``a/b``). Invalid patterns raise ValueError.
    """
    pat = check_pattern(pattern)
    chunks = key.split("/")
    # reach[j]: the first i pattern chunks can match the first j key chunks (DP, ** = zero or more)
    reach = [True] + [False] * len(chunks)
    for p in pat:
        if p == "**":
            nxt, seen = [], False
            for r in reach:
                seen = seen or r
                nxt.append(seen)
        else:
            nxt = [False] + [reach[j] and _chunk_matches(p, chunks[j]) for j in range(len(chunks))]
        reach = nxt
    return reach[-1]


# ---------------------------------------------------------------------- rules
def _number(name: str, value: object, lo: float, hi: float = math.inf) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name}: must be a finite number, got {value!r}")
    if not lo <= value <= hi:
        bound = f"[{lo:g}, {hi:g}]" if math.isfinite(hi) else f">= {lo:g}"
        raise ValueError(f"{name}: must be {'in ' if math.isfinite(hi) else ''}{bound}, got {value!r}")


@dataclass(frozen=True)
class LinkRule:
    """What happens to messages on keys matching ``pattern``.

    Precedence inside one rule: ``cut`` (drop everything) > ``stall`` (hold everything until the
    rule is removed, then release in order) > ``drop`` (probability) then ``delay_ms`` +/-
    ``jitter_ms`` (uniform, floored at 0). A rule with all defaults passes messages unchanged, which
    is a way to exempt a key from a broader rule further down the list.
    """

    pattern: str
    drop: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    stall: bool = False
    cut: bool = False
    keep_order: bool = False

    def __post_init__(self) -> None:
        check_pattern(self.pattern)
        _number("drop", self.drop, 0.0, 1.0)
        _number("delay_ms", self.delay_ms, 0.0)
        _number("jitter_ms", self.jitter_ms, 0.0)
        for name in ("stall", "cut", "keep_order"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: must be true or false, got {getattr(self, name)!r}")

    @property
    def delays(self) -> bool:
        return self.delay_ms > 0 or self.jitter_ms > 0


@dataclass(order=True)
class _Queued:
    due: float
    seq: int
    key: str = field(compare=False)
    payload: bytes = field(compare=False)
    send: SendFn = field(compare=False)
    pattern: str = field(compare=False)  # the rule it was queued under, for stats


def _stream_seed(seed: int, pattern: str, key: str) -> int:
    digest = hashlib.sha256(f"{seed}\x00{pattern}\x00{key}".encode()).digest()
    return int.from_bytes(digest[:8], "big")


# ---------------------------------------------------------------------- shaper
class LinkShaper:
    """Apply :class:`LinkRule`s to published messages; thread-safe and deterministic given the seed.

    ``submit`` first releases whatever is already due (so calling it before each publish keeps
    delayed traffic flowing without a timer); a timer calling ``flush`` (see :meth:`next_due`)
    releases delayed messages on time when nothing else is published. Sends happen under the
    shaper's (re-entrant) lock to keep release order, so ``send`` must be quick: a Zenoh put.
    """

    def __init__(self, rules: Iterable[LinkRule] = (), seed: int = 0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.seed, self._clock = int(seed), clock
        self._lock = threading.RLock()
        self._rules: tuple[LinkRule, ...] = ()
        self._match: dict[str, LinkRule | None] = {}  # key -> first matching rule, reset on set_rules
        self._rngs: dict[tuple[str, str], random.Random] = {}  # (pattern, key) -> stream, kept across swaps
        self._delayed: list[_Queued] = []  # heap by (due, seq)
        self._held: list[_Queued] = []  # submission order
        self._last_due: dict[str, float] = {}  # pattern -> latest due time (keep_order)
        self._seq = itertools.count()
        self._stats: dict[str, dict[str, int]] = {}
        self.send_errors = 0
        self.set_rules(rules)

    @property
    def rules(self) -> tuple[LinkRule, ...]:
        return self._rules

    def rule_for(self, key: str) -> LinkRule | None:
        """The first rule whose pattern matches ``key`` (None: the key is not shaped)."""
        with self._lock:
            if key not in self._match:
                if len(self._match) > 65_536:  # keys are topics, so bounded; guard against misuse
                    self._match.clear()
                self._match[key] = next((r for r in self._rules if key_matches(r.pattern, key)), None)
            return self._match[key]

    # ------------------------------------------------------------------ publish path
    def submit(self, key: str, payload: bytes, send: SendFn) -> str:
        """Shape one message: returns "sent", "delayed", "held" or "dropped".

        An exception from ``send`` on the immediate path propagates, as it would without a shaper.
        Sends happen outside the shaper's lock: a put that blocks (a link down, Zenoh's BLOCK
        congestion control) must not stop other threads of the service from shaping, nor the
        reconnection callbacks that would unblock it (found by the fault harness: holding the lock
        there kept a UAV process off the bus for many seconds after a router restart).
        """
        with self._lock:
            now = self._clock()
            due = self._take_due(now)
            verdict = self._judge(key, payload, send, now)
        for item in due:
            self._release(item)
        if verdict == "send":
            send(key, payload)
            with self._lock:
                self._count(self._pattern_of(key), "sent")
            return "sent"
        return verdict

    def _pattern_of(self, key: str) -> str:
        rule = self.rule_for(key)
        return NO_RULE if rule is None else rule.pattern

    def _judge(self, key: str, payload: bytes, send: SendFn, now: float) -> str:
        """Under the lock: "send" (now, by the caller), or the message is dropped, held or delayed here."""
        rule = self.rule_for(key)
        if rule is None:
            return "send"
        rng = self._rngs.get((rule.pattern, key))
        if rng is None:
            rng = random.Random(_stream_seed(self.seed, rule.pattern, key))
            self._rngs[(rule.pattern, key)] = rng
        u_drop, u_jitter = rng.random(), rng.random()  # always two draws: settings never shift the stream
        if rule.cut or (not rule.stall and u_drop < rule.drop):
            self._count(rule.pattern, "dropped")
            return "dropped"
        item = _Queued(0.0, next(self._seq), key, bytes(payload), send, rule.pattern)
        if rule.stall:
            self._held.append(item)
            self._count(rule.pattern, "held")
            return "held"
        if not rule.delays:
            return "send"
        delay_s = max(0.0, rule.delay_ms + (2.0 * u_jitter - 1.0) * rule.jitter_ms) / 1000.0
        item.due = now + delay_s
        if rule.keep_order:
            item.due = max(item.due, self._last_due.get(rule.pattern, -math.inf))
            self._last_due[rule.pattern] = item.due
        heapq.heappush(self._delayed, item)
        self._count(rule.pattern, "delayed")
        return "delayed"

    def _take_due(self, now: float) -> list[_Queued]:
        out = []
        while self._delayed and self._delayed[0].due <= now:
            out.append(heapq.heappop(self._delayed))
        return out

    def flush(self, now: float | None = None) -> int:
        """Send every delayed message due at ``now``, in due-time order; return how many were sent.

        An exception from ``send`` here is logged and counted (``send_errors``) and the message is
        lost, like a failed put; the other messages are still released.
        """
        with self._lock:
            due = self._take_due(self._clock() if now is None else now)
        return sum(self._release(item) for item in due)

    def next_due(self) -> float | None:
        """When the next delayed message is due (on ``clock``), or None: how long a timer may sleep."""
        with self._lock:
            return self._delayed[0].due if self._delayed else None

    def queued(self) -> int:
        """Messages currently delayed or held."""
        with self._lock:
            return len(self._delayed) + len(self._held)

    # ------------------------------------------------------------------ schedules
    def set_rules(self, rules: Iterable[LinkRule]) -> None:
        """Replace the rules at run time; queued messages are re-judged against the new ones.

        A queued (held or delayed) message whose key now falls under a ``cut`` rule is dropped (a
        cut link delivers nothing, not even what was in flight); under a ``stall`` rule it is held;
        otherwise a held message is released now, in submission order, and a delayed one keeps its
        due time. Drop and delay are not re-drawn for queued messages.
        """
        rules = tuple(rules)
        for r in rules:
            if not isinstance(r, LinkRule):
                raise TypeError(f"rules: expected LinkRule, got {type(r).__name__}")
        with self._lock:
            self._rules, self._match = rules, {}
            release, still_held, kept = [], [], []
            # under the new rules: a cut drops what is queued, a stall holds it, anything else lets
            # held messages go now and delayed ones keep their due time
            for queue, free in ((self._held, release), (self._delayed, kept)):
                for item in queue:
                    rule = self.rule_for(item.key)
                    if rule is not None and rule.cut:
                        self._count(rule.pattern, "dropped")
                    elif rule is not None and rule.stall:
                        still_held.append(item)
                    else:
                        free.append(item)
            heapq.heapify(kept)
            still_held.sort(key=lambda q: q.seq)
            self._held, self._delayed = still_held, kept
        for item in release:  # outside the lock, like every send
            self._release(item)

    def stats(self) -> dict[str, dict[str, int]]:
        """Counters per rule pattern (``NO_RULE`` for unshaped keys): sent, dropped, delayed, held.

        A delayed or held message counts once there and once more under ``sent`` when released.
        """
        with self._lock:
            return {p: dict(c) for p, c in self._stats.items()}

    # ------------------------------------------------------------------ internals
    def _release(self, item: _Queued) -> int:
        """Send one queued message (outside the lock) and count it (inside)."""
        try:
            item.send(item.key, item.payload)
        except Exception as exc:  # noqa: BLE001 - one bad send must not stall the others
            with self._lock:
                self.send_errors += 1
            log.warning("shaper: releasing %s failed: %s: %s", item.key, type(exc).__name__, exc)
            return 0
        with self._lock:
            self._count(item.pattern, "sent")
        return 1

    def _count(self, pattern: str, what: str) -> None:
        c = self._stats.get(pattern)
        if c is None:
            c = self._stats[pattern] = {"sent": 0, "dropped": 0, "delayed": 0, "held": 0}
        c[what] += 1
