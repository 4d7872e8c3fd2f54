"""A durable outbox for writes that must not be lost, and the receiver-side idempotency helper.

Sightings, covered cells and damage assessments are produced on a UAV (or a perception service)
and must reach the database even if the link drops, the router restarts or either process crashes.
The pattern is the classic transactional outbox:

- the producer ``put``s each write into a local SQLite queue *before* it is sent, with a unique
  ``write_id``; the row is committed (fsynced) before ``put`` returns, so a crash afterwards
  loses nothing;
- ``pump`` sends every due row through a caller-supplied ``send`` callable and reschedules it
  with capped exponential backoff; a row stays until the receiver acks its ``write_id``
  (at-least-once delivery: a lost ack means a resend);
- the receiver applies each ``write_id`` once (:class:`IdempotentReceiver`), acks duplicates
  too, and so the pair gives *effectively once* application.

Neither class knows about Zenoh: ``send`` and the ack path are plain callables and method calls,
so the behaviour is tested without a network and the bus layer wires them to keys.

The ``ledger`` table keeps every write id the outbox ever accepted, with its key and no payload
(tens of bytes a write): an audit of what a node produced, which the fault harness compares with
the database's applied writes to prove that nothing acked was lost and nothing applied twice.

Durability choice: WAL journal with ``synchronous=FULL``. WAL with ``NORMAL`` survives a process
crash but may lose the last commits on power loss or kernel panic, which on a UAV (battery
cut, hard landing) is a real failure mode, and a lost ``put`` or a lost receiver record after an ack
is exactly the loss this module exists to prevent. The price is one fsync per commit (about a
millisecond on SSD); writes here are sparse (a few per second per UAV), so we pay it.
"""

from __future__ import annotations

import logging
import math
import random
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger("dreus.outbox")

SendFn = Callable[[str, str, bytes], None]

def _schema(table: str) -> str:
    """The queue ``table``, its ledger and its failed entries (``outbox`` keeps the original names:
    ``outbox``, ``ledger``; another table, e.g. the database's ``webhook_outbox``, prefixes them)."""
    ledger = _ledger_table(table)
    return f"""
CREATE TABLE IF NOT EXISTS {table} (
    write_id TEXT PRIMARY KEY,
    key      TEXT NOT NULL,
    payload  BLOB NOT NULL,
    created  REAL NOT NULL,
    attempts INT  NOT NULL DEFAULT 0,
    next_try REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS {table}_next_try ON {table}(next_try);
CREATE TABLE IF NOT EXISTS {ledger} (
    write_id TEXT PRIMARY KEY,
    key      TEXT NOT NULL,
    created  REAL NOT NULL
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS {table}_failed (
    write_id TEXT PRIMARY KEY,
    key      TEXT NOT NULL,
    payload  BLOB NOT NULL,
    attempts INT  NOT NULL,
    error    TEXT NOT NULL,
    failed   REAL NOT NULL
);
"""


def _ledger_table(table: str) -> str:
    return "ledger" if table == "outbox" else f"{table}_ledger"


def _open_db(path: str | Path) -> sqlite3.Connection:
    """A WAL + synchronous=FULL connection usable from several threads (callers hold a lock), which
    waits up to 10 s for a lock another connection to the file holds (e.g. a reader of the ledger).

    ``isolation_level=None`` turns off the sqlite3 module's implicit transactions so that every
    transaction here is explicit (``BEGIN IMMEDIATE`` ... ``COMMIT``) and short.
    """
    if str(path) != ":memory:":
        Path(path).parent.mkdir(parents=True, exist_ok=True)  # `--outbox runs/x.sqlite` in a fresh folder
    conn = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None, timeout=10.0)
    mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
    if str(mode).lower() != "wal":  # e.g. a filesystem without shared memory: still durable, slower
        log.warning("sqlite %s: journal_mode is %s, not wal", path, mode)
    conn.execute("PRAGMA synchronous=FULL")
    return conn


@contextmanager
def _tx(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """One explicit write transaction: committed on success, rolled back on any exception."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield conn
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    conn.execute("COMMIT")


@dataclass(frozen=True)
class RetryPolicy:
    """Capped exponential backoff with downward jitter.

    The n-th resend waits ``base_delay * 2**n`` seconds (n = attempts so far, so the first retry
    comes after ``base_delay``), capped at ``max_delay``. Jitter only *shortens* the wait, by up
    to ``jitter`` of it, so the cap is a hard bound while a swarm reconnecting after a partition
    still spreads its resends instead of hammering the router in lockstep.
    """

    base_delay: float = 0.2
    max_delay: float = 10.0
    jitter: float = 0.1

    def __post_init__(self) -> None:
        for name in ("base_delay", "max_delay", "jitter"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name}: must be a finite number, got {v!r}")
        if self.base_delay <= 0:
            raise ValueError(f"base_delay: must be > 0, got {self.base_delay!r}")
        if self.max_delay < self.base_delay:
            raise ValueError(f"max_delay: must be >= base_delay ({self.base_delay}), got {self.max_delay!r}")
        if not 0 <= self.jitter < 1:
            raise ValueError(f"jitter: must be in [0, 1), got {self.jitter!r}")

    def delay(self, attempts: int, u: float = 0.0) -> float:
        """Seconds to wait after a send that was attempt number ``attempts`` (0-based); ``u`` in [0, 1)."""
        raw = min(self.max_delay, self.base_delay * 2.0 ** min(attempts, 64))  # min: no float overflow
        return raw * (1.0 - self.jitter * u)


class Outbox:
    """A durable, thread-safe at-least-once queue of ``(write_id, key, payload)`` writes.

    ``send(write_id, key, payload)`` is called by :meth:`pump` for each due entry; it should be
    quick and non-blocking (a Zenoh put): it is called outside the lock, one entry after another.
    An exception from ``send`` is counted and logged, and the entry is retried after its backoff.
    Acks (typically delivered on a bus callback thread) go to :meth:`ack`.

    Scheduling uses ``clock`` (monotonic by default), which does not survive a reboot; so on open
    every stored entry is made due at once. That costs one burst resend of the backlog after a
    restart (``pump(limit=...)`` can spread it) and buys never waiting on a stale timestamp.

    ``table`` names the queue (default ``outbox``), so several outboxes can share one SQLite file
    (the database's webhook deliveries live in its own file, beside its data, and are enqueued in
    the same transaction as the change they announce). ``max_attempts`` (default: retry forever)
    gives an entry up after that many failed sends: it moves to ``<table>_failed`` with the last
    error, where :meth:`failed` counts it.
    """

    def __init__(self, path: str | Path, send: SendFn, *, clock: Callable[[], float] = time.monotonic,
                 base_delay: float = 0.2, max_delay: float = 10.0, jitter_seed: int = 0,
                 jitter: float = 0.1, table: str = "outbox", max_attempts: int | None = None) -> None:
        if not table.isidentifier() or not table.isascii():
            raise ValueError(f"table: must be a plain identifier, got {table!r}")
        if max_attempts is not None and (isinstance(max_attempts, bool) or not isinstance(max_attempts, int)
                                         or max_attempts < 1):
            raise ValueError(f"max_attempts: must be a positive integer or None, got {max_attempts!r}")
        self.path = Path(path)
        self.table, self.max_attempts = table, max_attempts
        self._ledger = _ledger_table(table)
        self.policy = RetryPolicy(base_delay, max_delay, jitter)
        self._send, self._clock = send, clock
        self._rng = random.Random(jitter_seed)  # seed per node (e.g. the UAV id), or the swarm is in step
        self._lock = threading.Lock()
        self._counts = {"put": 0, "sent": 0, "resent": 0, "acked": 0, "send_errors": 0, "gave_up": 0}
        self._conn: sqlite3.Connection | None = _open_db(self.path)
        self._conn.executescript(_schema(table))
        with _tx(self._conn) as c:
            c.execute(f"UPDATE {table} SET next_try = ?", (self._clock(),))

    # ---------------------------------------------------------------- producer side
    def put(self, key: str, payload: bytes, write_id: str | None = None) -> str:
        """Store a write durably (committed before returning) and return its ``write_id``.

        Putting an id that is still pending is a no-op (so a caller may safely retry a ``put``).
        The entry is due at once; call :meth:`pump` to send it.
        """
        if not isinstance(key, str) or not key:
            raise ValueError(f"key: must be a non-empty string, got {key!r}")
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise TypeError(f"payload: must be bytes, got {type(payload).__name__}")
        wid = uuid.uuid4().hex if write_id is None else str(write_id)
        with self._lock:
            conn = self._db()
            with _tx(conn) as c:
                cur = c.execute(
                    f"INSERT OR IGNORE INTO {self.table} (write_id, key, payload, created, attempts, next_try) "
                    "VALUES (?, ?, ?, ?, 0, ?)",  # created: wall clock, for humans; next_try: on clock
                    (wid, key, bytes(payload), time.time(), self._clock()))
                c.execute(f"INSERT OR IGNORE INTO {self._ledger} (write_id, key, created) VALUES (?, ?, ?)",
                          (wid, key, time.time()))
            self._counts["put"] += cur.rowcount
        return wid

    def put_many(self, writes: Iterable[tuple[str, str, bytes]]) -> int:
        """Store ``(write_id, key, payload)`` writes in one transaction (one fsync for all); return how
        many were new. For producers with bursts (a perception worker, a load generator)."""
        rows = []
        now_wall, now = time.time(), self._clock()
        for wid, key, payload in writes:
            if not isinstance(key, str) or not key:
                raise ValueError(f"key: must be a non-empty string, got {key!r}")
            rows.append((str(wid), key, bytes(payload), now_wall, now))
        with self._lock:
            conn = self._db()
            before = conn.total_changes
            with _tx(conn) as c:
                c.executemany(f"INSERT OR IGNORE INTO {self.table} "
                              "(write_id, key, payload, created, attempts, next_try) VALUES (?, ?, ?, ?, 0, ?)", rows)
                added = conn.total_changes - before
                c.executemany(f"INSERT OR IGNORE INTO {self._ledger} (write_id, key, created) VALUES (?, ?, ?)",
                              [(w, k, t) for w, k, _, t, _ in rows])
            self._counts["put"] += added
        return added

    def due(self, now: float | None = None, limit: int | None = None) -> list[tuple[str, str, bytes]]:
        """Entries whose next try is at or before ``now``, oldest put first (a read-only peek)."""
        now = self._clock() if now is None else now
        with self._lock:
            rows = self._due_rows(self._db(), now, limit)
        return [(w, k, bytes(p)) for w, k, p, _ in rows]

    def _due_rows(self, conn: sqlite3.Connection, now: float, limit: int | None) -> list[tuple]:
        """``(write_id, key, payload, attempts)`` of the entries due at ``now``, oldest put first."""
        return conn.execute(
            f"SELECT write_id, key, payload, attempts FROM {self.table} WHERE next_try <= ? ORDER BY rowid LIMIT ?",
            (now, -1 if limit is None else int(limit))).fetchall()

    def pump(self, now: float | None = None, limit: int | None = None) -> int:
        """Send every due entry (at most ``limit``); return how many ``send`` calls succeeded.

        Entries are claimed (attempts bumped, next try scheduled) in one transaction *before*
        sending, so two concurrent pumps never send the same entry at once and an ack that
        arrives while ``send`` is still running always finds (and removes) its row.
        """
        now = self._clock() if now is None else now
        with self._lock:
            conn = self._db()
            with _tx(conn) as c:
                rows = self._due_rows(c, now, limit)
                c.executemany(
                    f"UPDATE {self.table} SET attempts = attempts + 1, next_try = ? WHERE write_id = ?",
                    [(now + self.policy.delay(a, self._rng.random()), w) for w, _, _, a in rows])
        ok = errors = resent = 0
        given_up: list[tuple[str, str, bytes, int, str, float]] = []
        for wid, key, payload, attempts in rows:
            try:
                self._send(wid, key, bytes(payload))
            except Exception as exc:  # noqa: BLE001 - a failed send is retried, never fatal
                errors += 1
                log.warning("outbox send failed for %s on %s (attempt %d): %s: %s",
                            wid, key, attempts + 1, type(exc).__name__, exc)
                if self.max_attempts is not None and attempts + 1 >= self.max_attempts:
                    given_up.append((wid, key, bytes(payload), attempts + 1,
                                     f"{type(exc).__name__}: {exc}"[:1000], time.time()))
                continue
            ok += 1
            resent += attempts > 0
        with self._lock:
            if given_up:  # moved in one transaction: an entry is either queued or failed, never both or neither
                with _tx(self._db()) as c:
                    c.executemany(f"INSERT OR REPLACE INTO {self.table}_failed "
                                  "(write_id, key, payload, attempts, error, failed) VALUES (?, ?, ?, ?, ?, ?)",
                                  given_up)
                    c.executemany(f"DELETE FROM {self.table} WHERE write_id = ?", [(g[0],) for g in given_up])
            self._counts["sent"] += ok
            self._counts["resent"] += resent
            self._counts["send_errors"] += errors
            self._counts["gave_up"] += len(given_up)
        return ok

    def ack(self, write_ids: Iterable[str]) -> int:
        """Remove acked entries; return how many were still pending (unknown or repeated ids: ignored)."""
        ids = [write_ids] if isinstance(write_ids, str) else [str(w) for w in write_ids]
        if not ids:
            return 0
        with self._lock:
            conn = self._db()
            before = conn.total_changes
            with _tx(conn) as c:
                c.executemany(f"DELETE FROM {self.table} WHERE write_id = ?", [(w,) for w in ids])
            removed = conn.total_changes - before
            self._counts["acked"] += removed
        return removed

    # ---------------------------------------------------------------- inspection
    def pending(self) -> int:
        """Entries not yet acked."""
        with self._lock:
            return int(self._db().execute(f"SELECT COUNT(*) FROM {self.table}").fetchone()[0])

    def failed(self) -> int:
        """Entries given up after ``max_attempts`` failed sends (kept, with their last error: its first
        1,000 characters)."""
        with self._lock:
            return int(self._db().execute(f"SELECT COUNT(*) FROM {self.table}_failed").fetchone()[0])

    def next_due(self) -> float | None:
        """The earliest scheduled try (on ``clock``), or None when empty: how long a timer may sleep."""
        with self._lock:
            t = self._db().execute(f"SELECT MIN(next_try) FROM {self.table}").fetchone()[0]
        return None if t is None else float(t)

    def ledger(self) -> list[tuple[str, str]]:
        """``(write_id, key)`` of every write this outbox file ever accepted, in the order they came."""
        with self._lock:
            return self._db().execute(f"SELECT write_id, key FROM {self._ledger} ORDER BY created, write_id").fetchall()

    def stats(self) -> dict[str, int]:
        """Counters since this object was opened (put, sent, resent, acked, send_errors, gave_up), pending
        and failed."""
        with self._lock:
            out = dict(self._counts)
        out["pending"] = self.pending()
        out["failed"] = self.failed()
        return out

    # ---------------------------------------------------------------- lifecycle
    def close(self) -> None:
        """Close the database (idempotent). Pending entries stay in the file for the next open."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def __enter__(self) -> Outbox:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _db(self) -> sqlite3.Connection:
        if self._conn is None:
            raise RuntimeError(f"outbox {self.path} is closed")
        return self._conn


class IdempotentReceiver:
    """Receiver side: apply each ``write_id`` at most once, durably remembered in SQLite.

    ``apply(write_id, fn)`` records the id and runs ``fn`` inside one transaction: if ``fn``
    raises, the id is not recorded (the sender's resend will try again) and the exception
    propagates. Exactly-once *effects* need ``fn``'s writes to be in that same transaction:
    write through :attr:`connection` inside ``fn`` (the real database service does the same with
    its SQLAlchemy session: insert the id in the session that inserts the rows). A ``fn`` with
    effects elsewhere gets "at least once, usually once" and should itself be idempotent.

    Ack a write after ``apply`` returns, True or False alike (False means it was applied before
    and the previous ack was lost); never before, or a crash could lose an acked write. The
    table of applied ids only grows; a mission's worth is small, so there is no pruning.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.RLock()  # re-entrant: fn may call seen()
        self._conn: sqlite3.Connection | None = _open_db(self.path)
        self._conn.execute("CREATE TABLE IF NOT EXISTS applied (write_id TEXT PRIMARY KEY) WITHOUT ROWID")

    @property
    def connection(self) -> sqlite3.Connection:
        """The receiver's connection; inside ``apply``'s ``fn`` a transaction is open on it."""
        if self._conn is None:
            raise RuntimeError(f"receiver {self.path} is closed")
        return self._conn

    def seen(self, write_id: str) -> bool:
        """Whether ``write_id`` has been applied (durably)."""
        with self._lock:
            row = self.connection.execute("SELECT 1 FROM applied WHERE write_id = ?", (str(write_id),))
            return row.fetchone() is not None

    def apply(self, write_id: str, fn: Callable[[], Any]) -> bool:
        """Run ``fn`` if ``write_id`` is new and record it; return False (fn not run) for a duplicate."""
        with self._lock, _tx(self.connection) as c:
            cur = c.execute("INSERT OR IGNORE INTO applied (write_id) VALUES (?)", (str(write_id),))
            if cur.rowcount == 0:
                return False
            fn()
            return True

    def count(self) -> int:
        """How many distinct write ids have been applied."""
        with self._lock:
            return int(self.connection.execute("SELECT COUNT(*) FROM applied").fetchone()[0])

    def close(self) -> None:
        """Close the database (idempotent)."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def __enter__(self) -> IdempotentReceiver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
