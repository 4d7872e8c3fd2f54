"""Outbox + idempotent receiver: effectively-once delivery over a lossy, duplicating link."""

from __future__ import annotations

import queue
import random
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest

from services.common.outbox import IdempotentReceiver, Outbox, RetryPolicy

ROOT = Path(__file__).resolve().parents[1]


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_exactly_once_across_receiver_restart(tmp_path: Path) -> None:
    rng = random.Random(7)
    clock = FakeClock()
    rx_path = tmp_path / "rx.db"
    rx = IdempotentReceiver(rx_path)
    applied: list[str] = []
    acks: list[str] = []
    link = Counter()

    def deliver(wid: str, key: str, payload: bytes) -> None:
        if rx is None:  # receiver down: the message is lost on the way
            return
        rx.apply(wid, lambda: applied.append(wid))  # True (new) or False (seen): ack either way
        if rng.random() >= 0.3:  # acks are lost too
            acks.append(wid)

    def send(wid: str, key: str, payload: bytes) -> None:
        r = rng.random()
        if r < 0.3:
            link["dropped"] += 1
            return
        deliver(wid, key, payload)
        if r > 0.85:  # duplicated on the way
            link["duplicated"] += 1
            deliver(wid, key, payload)

    out = Outbox(tmp_path / "out.db", send, clock=clock, base_delay=0.2, max_delay=2.0, jitter_seed=1)
    put_ids: set[str] = set()
    for step in range(2000):
        if step < 60:  # the producer keeps writing while the link misbehaves
            for i in range(2):
                put_ids.add(out.put("dreus/m1/sightings", f"s{step}-{i}".encode()))
        if step == 20:  # receiver crashes (closed mid-stream) ...
            rx.close()
            rx = None
        if step == 30:  # ... and comes back on the same file
            rx = IdempotentReceiver(rx_path)
        out.pump()
        out.ack(acks)
        acks.clear()
        clock.t += 0.25
        if step > 60 and out.pending() == 0:
            break
    assert out.pending() == 0
    assert link["dropped"] > 0 and link["duplicated"] > 0
    counts = Counter(applied)
    assert set(counts) == put_ids
    assert all(n == 1 for n in counts.values())
    assert rx.count() == len(put_ids)
    s = out.stats()
    assert s["put"] == len(put_ids) and s["acked"] == len(put_ids) and s["pending"] == 0
    assert s["sent"] > len(put_ids)  # resends happened
    rx.close()
    out.close()


def test_reopen_after_close_without_ack_resends_everything(tmp_path: Path) -> None:
    clock = FakeClock()
    sent: list[tuple[str, str, bytes]] = []
    with Outbox(tmp_path / "o.db", lambda *m: sent.append(m), clock=clock) as out:
        ids = [out.put(f"k/{i}", bytes([i]) * 3) for i in range(10)]
        assert out.pump() == 10
        assert out.pump() == 0  # backing off now
    sent.clear()
    clock.t = 0.0  # a reboot: the monotonic clock starts over, stored next_try are in its "future"
    with Outbox(tmp_path / "o.db", lambda *m: sent.append(m), clock=clock) as out:
        assert out.pending() == 10
        assert out.pump() == 10
        assert sent == [(w, f"k/{i}", bytes([i]) * 3) for i, w in enumerate(ids)]
        assert out.ack(ids) == 10 and out.pending() == 0


def test_survives_a_hard_crash(tmp_path: Path) -> None:
    """A process that dies right after put (no close, no WAL checkpoint) loses nothing."""
    db = tmp_path / "crash.db"
    code = (
        "import os, sys\n"
        "from services.common.outbox import Outbox\n"
        "o = Outbox(sys.argv[1], lambda *m: None)\n"
        "for i in range(5): o.put('dreus/m1/cells', b'c%d' % i, write_id='w%d' % i)\n"
        "os._exit(0)\n"
    )
    subprocess.run([sys.executable, "-c", code, str(db)], cwd=ROOT, check=True, timeout=30)
    sent: list[str] = []
    with Outbox(db, lambda w, k, p: sent.append(w)) as out:
        assert out.pending() == 5
        out.pump()
    assert sent == [f"w{i}" for i in range(5)]


def test_backoff_grows_and_caps() -> None:
    pol = RetryPolicy(base_delay=0.2, max_delay=2.0, jitter=0.0)
    assert [pol.delay(a) for a in range(7)] == pytest.approx([0.2, 0.4, 0.8, 1.6, 2.0, 2.0, 2.0])
    assert RetryPolicy(0.2, 2.0).delay(10_000) == pytest.approx(2.0)  # no overflow
    jit = RetryPolicy(base_delay=0.2, max_delay=2.0, jitter=0.5)
    assert jit.delay(3, 0.999) == pytest.approx(0.8, abs=1e-3) and jit.delay(20, 0.0) == 2.0
    for bad in (dict(base_delay=0), dict(max_delay=0.1), dict(jitter=1.0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            RetryPolicy(**bad)


def test_outbox_schedule_uses_backoff(tmp_path: Path) -> None:
    clock = FakeClock(0.0)  # binary-exact steps and delays, so the schedule compares exactly
    times: list[float] = []
    out = Outbox(tmp_path / "b.db", lambda *m: times.append(clock.t), clock=clock,
                 base_delay=0.25, max_delay=3.0, jitter=0.0)
    out.put("k", b"x")
    while clock.t < 20.0:
        out.pump()
        clock.t += 0.125
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    assert gaps[:7] == [0.25, 0.5, 1.0, 2.0, 3.0, 3.0, 3.0]
    assert max(gaps) == 3.0
    out.close()


def test_jitter_is_seeded_and_bounded(tmp_path: Path) -> None:
    def schedule(seed: int, name: str) -> list[float]:
        clock = FakeClock(0.0)
        out = Outbox(tmp_path / name, lambda *m: None, clock=clock, jitter_seed=seed, jitter=0.2,
                     base_delay=1.0, max_delay=4.0)
        out.put("k", b"x")
        nexts = []
        for _ in range(6):
            clock.t = out.next_due()
            out.pump()
            nexts.append(out.next_due() - clock.t)
        out.close()
        return nexts

    a, b, c = schedule(3, "a.db"), schedule(3, "b.db"), schedule(4, "c.db")
    assert a == b and a != c
    for n, d in enumerate(a):
        nominal = min(4.0, 2.0**n)
        assert 0.8 * nominal - 1e-9 <= d <= nominal + 1e-9


def test_send_exceptions_are_counted_not_raised(tmp_path: Path) -> None:
    clock = FakeClock()

    def broken(*_: object) -> None:
        raise ConnectionError("router gone")

    with Outbox(tmp_path / "e.db", broken, clock=clock) as out:
        out.put("a", b"1")
        out.put("b", b"2")
        assert out.pump() == 0
        assert out.stats()["send_errors"] == 2 and out.pending() == 2
        assert out.pump() == 0 and out.stats()["send_errors"] == 2  # backed off, not a hot loop
        clock.t += 1.0
        out.pump()
        assert out.stats()["send_errors"] == 4


def test_ack_is_idempotent_and_put_dedups(tmp_path: Path) -> None:
    with Outbox(tmp_path / "a.db", lambda *m: None) as out:
        w = out.put("k", b"x", write_id="fixed")
        assert out.put("k", b"other", write_id="fixed") == "fixed" and out.pending() == 1
        assert out.ack(["nope"]) == 0
        assert out.ack("fixed") == 1  # a bare string is one id, not its characters
        assert out.ack([w, w]) == 0 and out.pending() == 0
        assert out.stats()["put"] == 1 and out.stats()["acked"] == 1
        with pytest.raises(ValueError, match="key"):
            out.put("", b"x")


def test_receiver_does_not_record_a_failed_apply(tmp_path: Path) -> None:
    with IdempotentReceiver(tmp_path / "r.db") as rx:
        with pytest.raises(RuntimeError):
            rx.apply("w1", lambda: (_ for _ in ()).throw(RuntimeError("db full")))
        assert not rx.seen("w1")
        calls: list[int] = []
        assert rx.apply("w1", lambda: calls.append(1)) is True
        assert rx.apply("w1", lambda: calls.append(2)) is False
        assert calls == [1] and rx.seen("w1")

        def write_row() -> None:  # effect in the same transaction as the id
            rx.connection.execute("CREATE TABLE IF NOT EXISTS cells (id TEXT)")
            rx.connection.execute("INSERT INTO cells VALUES ('w2')")
            raise ValueError("fails after writing")

        with pytest.raises(ValueError):
            rx.apply("w2", write_row)
        assert not rx.seen("w2")
    with IdempotentReceiver(tmp_path / "r.db") as rx:  # durable across reopen
        assert rx.seen("w1") and rx.count() == 1
        tables = rx.connection.execute("SELECT name FROM sqlite_master WHERE name='cells'").fetchall()
        assert tables == []  # rolled back with the id


def test_acks_from_another_thread_while_pumping(tmp_path: Path) -> None:
    inbox: queue.Queue[str | None] = queue.Queue()
    out = Outbox(tmp_path / "t.db", lambda w, k, p: inbox.put(w), base_delay=0.05, max_delay=0.2)
    stop = threading.Event()
    errors: list[BaseException] = []

    def acker() -> None:
        while True:
            w = inbox.get()
            if w is None:
                return
            try:
                out.ack([w])
            except BaseException as exc:  # noqa: BLE001 - surfaced by the assert below
                errors.append(exc)

    def pumper() -> None:
        while not stop.is_set():
            try:
                out.pump()
            except BaseException as exc:  # noqa: BLE001
                errors.append(exc)
            time.sleep(0.001)

    threads = [threading.Thread(target=acker), threading.Thread(target=pumper)]
    for t in threads:
        t.start()
    ids = {out.put("k", str(i).encode()) for i in range(300)}
    deadline = time.monotonic() + 20
    while out.pending() and time.monotonic() < deadline:
        time.sleep(0.01)
    stop.set()
    inbox.put(None)
    for t in threads:
        t.join(timeout=10)
    assert not errors
    assert out.pending() == 0
    s = out.stats()
    assert s["acked"] == len(ids) and s["send_errors"] == 0
    out.close()


def test_put_many_is_one_transaction_and_dedups(tmp_path: Path) -> None:
    sent = []
    with Outbox(tmp_path / "o.sqlite", lambda w, k, p: sent.append(w)) as box:
        assert box.put_many([(f"w{i}", "k", b"x") for i in range(5)]) == 5
        assert box.put_many([("w0", "k", b"x"), ("w9", "k", b"y")]) == 1  # w0 is still pending
        with pytest.raises(ValueError, match="key"):
            box.put_many([("w10", "k", b"x"), ("w11", "", b"x")])  # checked before anything is stored
        assert box.pending() == 6 and box.pump() == 6
        assert sorted(sent) == sorted([f"w{i}" for i in range(5)] + ["w9"])


def test_the_ledger_keeps_every_write_id_after_acks_and_reopening(tmp_path: Path) -> None:
    sent: list[str] = []
    with Outbox(tmp_path / "o.sqlite", lambda w, k, p: sent.append(w)) as box:
        box.put("k/a", b"1", write_id="w1")
        assert box.put_many([("w2", "k/b", b"2"), ("w1", "k/a", b"1"), ("w3", "k/b", b"3")]) == 2
        box.pump()
        box.ack(["w1", "w2", "w3"])
        assert box.pending() == 0
    with Outbox(tmp_path / "o.sqlite", lambda w, k, p: None) as box:
        assert sorted(box.ledger()) == [("w1", "k/a"), ("w2", "k/b"), ("w3", "k/b")]
        assert box.stats()["put"] == 0  # the ledger is history, not this session's counters


def test_an_outbox_in_a_folder_not_made_yet_is_created(tmp_path: Path) -> None:
    """`--outbox runs/perception-outbox.sqlite` on a fresh clone, where runs/ does not exist yet."""
    path = tmp_path / "runs" / "deeper" / "o.db"
    sent: list[tuple[str, str, bytes]] = []
    with Outbox(path, lambda *m: sent.append(m), clock=FakeClock()) as out:
        out.put("k/0", b"x")
        assert out.pump() == 1
    assert path.exists() and len(sent) == 1


# ---------------------------------------------------------------- pinned by the mutation run
def test_due_peeks_at_what_is_due_oldest_first_and_changes_nothing(tmp_path: Path) -> None:
    clock = FakeClock()
    sent: list[str] = []
    box = Outbox(tmp_path / "o.sqlite", lambda w, k, p: sent.append(w), clock=clock, base_delay=5.0, max_delay=5.0,
                 jitter=0.0)
    for w in ("a", "b", "c"):
        box.put("dreus/m1/cells", w.encode(), write_id=w)
    assert [w for w, _, _ in box.due()] == ["a", "b", "c"]
    assert box.due(limit=2) == [("a", "dreus/m1/cells", b"a"), ("b", "dreus/m1/cells", b"b")]
    assert box.pump(limit=1) == 1 and sent == ["a"]  # a is now scheduled 5 s ahead
    assert [w for w, _, _ in box.due()] == ["b", "c"]
    assert [w for w, _, _ in box.due(now=clock.t + 5.0)] == ["a", "b", "c"]
    assert box.due() == box.due() and box.pending() == 3 and sent == ["a"]  # a peek sends nothing
    box.close()


def test_two_named_outboxes_share_a_file_and_keep_apart(tmp_path: Path) -> None:
    path = tmp_path / "shared.sqlite"
    first = Outbox(path, lambda *a: None)
    hooks = Outbox(path, lambda *a: None, table="webhook_outbox")
    first.put("k", b"1", write_id="x")
    hooks.put("k", b"2", write_id="y")
    hooks.put("k", b"3", write_id="z")
    assert (first.pending(), hooks.pending()) == (1, 2)
    assert first.ledger() == [("x", "k")] and [w for w, _ in hooks.ledger()] == ["y", "z"]
    first.ack(["y", "z"])  # another queue's ids: nothing of this one
    assert (first.pending(), hooks.pending()) == (1, 2)
    import sqlite3

    with sqlite3.connect(path) as conn:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert {"outbox", "ledger", "outbox_failed", "webhook_outbox", "webhook_outbox_ledger",
            "webhook_outbox_failed"} <= tables
    first.close()
    hooks.close()


def test_an_entry_is_given_up_after_max_attempts_with_its_last_error(tmp_path: Path) -> None:
    clock = FakeClock()

    def refuse(w: str, k: str, p: bytes) -> None:
        raise ConnectionError(f"no route for {w}")

    box = Outbox(tmp_path / "o.sqlite", refuse, clock=clock, base_delay=1.0, max_delay=1.0, jitter=0.0,
                 max_attempts=3)
    box.put("k", b"payload", write_id="w1")
    box.put("k", b"other", write_id="w2")
    for attempt in range(1, 4):
        assert box.pump() == 0
        expected = (2, 0) if attempt < 3 else (0, 2)
        assert (box.pending(), box.failed()) == expected, attempt
        clock.t += 1.0
    stats = box.stats()
    assert (stats["send_errors"], stats["gave_up"], stats["failed"], stats["pending"]) == (6, 2, 2, 0)
    import sqlite3

    with sqlite3.connect(tmp_path / "o.sqlite") as conn:
        row = conn.execute("SELECT key, payload, attempts, error FROM outbox_failed WHERE write_id = 'w1'").fetchone()
    assert row == ("k", b"payload", 3, "ConnectionError: no route for w1")
    assert box.pump() == 0 and box.next_due() is None  # nothing left to send or wait for
    box.close()


def test_without_max_attempts_an_entry_is_retried_forever(tmp_path: Path) -> None:
    clock = FakeClock()
    box = Outbox(tmp_path / "o.sqlite", lambda *a: (_ for _ in ()).throw(OSError("down")), clock=clock,
                 base_delay=1.0, max_delay=1.0, jitter=0.0)
    box.put("k", b"p", write_id="w")
    for _ in range(20):
        box.pump()
        clock.t += 1.0
    assert (box.pending(), box.failed(), box.stats()["send_errors"]) == (1, 0, 20)
    box.close()


def test_an_outbox_file_is_wal_with_full_synchronous_commits(tmp_path: Path) -> None:
    """The module's durability choice (its docstring): WAL journal, synchronous=FULL on every connection."""
    box = Outbox(tmp_path / "o.sqlite", lambda *a: None)
    conn = box._db()
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert conn.isolation_level is None  # explicit transactions only
    box.close()


@pytest.mark.parametrize("kwargs, message", [
    ({"table": "outbox; DROP TABLE x"}, r"^table: must be a plain identifier, got 'outbox; DROP TABLE x'$"),
    ({"table": "tablé"}, r"^table: must be a plain identifier"),
    ({"max_attempts": 0}, r"^max_attempts: must be a positive integer or None, got 0$"),
    ({"max_attempts": True}, r"^max_attempts: must be a positive integer or None, got True$"),
    ({"max_attempts": 2.0}, r"^max_attempts: must be a positive integer or None, got 2.0$"),
    ({"base_delay": 0.0}, r"^base_delay: must be > 0, got 0.0$"),
    ({"base_delay": 2.0, "max_delay": 1.0}, r"^max_delay: must be >= base_delay \(2.0\), got 1.0$"),
    ({"jitter": 1.0}, r"^jitter: must be in \[0, 1\), got 1.0$"),
    ({"jitter": float("nan")}, r"^jitter: must be a finite number, got nan$"),
])
def test_bad_outbox_settings_are_refused_with_the_reason(tmp_path: Path, kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Outbox(tmp_path / "o.sqlite", lambda *a: None, **kwargs)
    assert not (tmp_path / "o.sqlite").exists()  # refused before anything was written


def test_an_outbox_without_wal_says_so_and_still_works(caplog: pytest.LogCaptureFixture) -> None:
    """An in-memory database cannot be WAL (nor can a filesystem without shared memory): one warning
    that names the file and the mode it got, and the queue works as before."""
    with caplog.at_level("WARNING", logger="dreus.outbox"):
        box = Outbox(":memory:", lambda *a: None)
    assert [r.getMessage() for r in caplog.records] == ["sqlite :memory:: journal_mode is memory, not wal"]
    box.put("k", b"p", write_id="w")
    assert box.pending() == 1
    box.close()


def test_an_outbox_opens_with_the_documented_defaults_and_zero_counters(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "o.sqlite", lambda *a: None)
    assert box.policy == RetryPolicy(base_delay=0.2, max_delay=10.0, jitter=0.1)
    assert (box.table, box.max_attempts) == ("outbox", None)
    assert box.stats() == {"put": 0, "sent": 0, "resent": 0, "acked": 0, "send_errors": 0, "gave_up": 0,
                           "pending": 0, "failed": 0}
    box.close()
    clock = FakeClock()
    schedules = []
    for kwargs in ({}, {"jitter_seed": 0}):  # the default seed is 0: the same jittered schedule
        b = Outbox(tmp_path / f"s{len(schedules)}.sqlite", lambda *a: None, clock=clock, **kwargs)
        for i in range(5):
            b.put("k", b"p", write_id=str(i))
        b.pump()
        schedules.append(b._db().execute("SELECT next_try FROM outbox ORDER BY rowid").fetchall())
        b.close()
    assert schedules[0] == schedules[1]


def test_one_attempt_is_a_valid_limit(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "o.sqlite", lambda *a: (_ for _ in ()).throw(OSError("down")), max_attempts=1)
    box.put("k", b"p", write_id="w")
    box.pump()
    assert (box.pending(), box.failed()) == (0, 1)
    box.close()


def test_a_pump_at_a_given_time_sends_what_is_due_then_and_counts_each_resend(tmp_path: Path,
                                                                             caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock()
    fail = {"a", "b"}
    sent: list[str] = []

    def send(w: str, k: str, p: bytes) -> None:
        if w in fail:
            raise TimeoutError(f"{w} timed out")
        sent.append(w)

    box = Outbox(tmp_path / "o.sqlite", send, clock=clock, base_delay=4.0, max_delay=4.0, jitter=0.0)
    for w in ("a", "b", "c"):
        box.put("dreus/m1/damage", b"p", write_id=w)
    with caplog.at_level("WARNING", logger="dreus.outbox"):
        assert box.pump() == 1 and sent == ["c"]
    assert sorted(r.getMessage() for r in caplog.records) == [
        "outbox send failed for a on dreus/m1/damage (attempt 1): TimeoutError: a timed out",
        "outbox send failed for b on dreus/m1/damage (attempt 1): TimeoutError: b timed out"]
    fail.clear()
    box.ack(["c"])
    assert box.pump() == 0  # a and b wait 4 s on the clock ...
    assert box.pump(now=clock.t + 4.0) == 2 and sent == ["c", "a", "b"]  # ... due at the time given
    stats = box.stats()
    assert (stats["sent"], stats["resent"], stats["send_errors"]) == (3, 2, 2)
    box.close()


# ---------------------------------------------------------------- pinned by the second mutation run

def test_counters_add_up_over_calls(tmp_path: Path) -> None:
    """Each counter is a running total since the outbox opened, not the last call's figure."""
    clock = FakeClock()
    failing = {"a", "b"}

    def send(w: str, k: str, p: bytes) -> None:
        if w in failing:
            raise OSError("down")

    box = Outbox(tmp_path / "o.sqlite", send, clock=clock, base_delay=1.0, max_delay=1.0, jitter=0.0)
    assert box.put_many([("a", "k", b"p"), ("b", "k", b"p")]) == 2
    assert box.put_many([("c", "k", b"p")]) == 1
    assert box.stats()["put"] == 3
    box.pump()  # a and b fail, c goes
    box.ack(["c"])
    failing.discard("a")
    clock.t += 1.0
    box.pump()  # a resent, b fails again
    box.ack(["a"])
    failing.clear()
    clock.t += 1.0
    box.pump()  # b resent
    assert (box.stats()["resent"], box.stats()["sent"], box.stats()["send_errors"]) == (2, 3, 3)
    box.close()
    refusing = Outbox(tmp_path / "r.sqlite", lambda *a: (_ for _ in ()).throw(OSError("down")), max_attempts=1)
    for w in ("x", "y"):
        refusing.put("k", b"p", write_id=w)
        refusing.pump()
    assert (refusing.stats()["gave_up"], refusing.failed()) == (2, 2)
    refusing.close()


def test_a_given_up_entry_keeps_the_first_1000_characters_of_its_error(tmp_path: Path) -> None:
    long = "x" * 5000
    box = Outbox(tmp_path / "o.sqlite", lambda *a: (_ for _ in ()).throw(OSError(long)), max_attempts=1)
    box.put("k", b"p", write_id="w")
    box.pump()
    (error,) = box._db().execute("SELECT error FROM outbox_failed").fetchone()
    assert error == ("OSError: " + long)[:1000] and len(error) == 1000
    box.close()


def test_acking_nothing_or_unknown_ids_removes_nothing(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "o.sqlite", lambda *a: None)
    box.put("k", b"p", write_id="w")
    assert box.ack([]) == 0 and box.ack("unknown") == 0 and box.pending() == 1
    box.close()


def test_a_closed_outbox_or_receiver_refuses_with_a_clear_error_and_closes_twice(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "o.sqlite", lambda *a: None)
    box.close()
    box.close()  # idempotent
    with pytest.raises(RuntimeError, match=r"^outbox .*o\.sqlite is closed$"):
        box.put("k", b"p")
    receiver = IdempotentReceiver(tmp_path / "r.sqlite")
    receiver.close()
    receiver.close()
    with pytest.raises(RuntimeError, match=r"^receiver .*r\.sqlite is closed$"):
        receiver.seen("w")


@pytest.mark.parametrize("payload, name", [("text", "str"), (None, "NoneType"), (3, "int")])
def test_a_payload_that_is_not_bytes_is_refused_with_its_type(tmp_path: Path, payload: object, name: str) -> None:
    box = Outbox(tmp_path / "o.sqlite", lambda *a: None)
    with pytest.raises(TypeError, match=rf"^payload: must be bytes, got {name}$"):
        box.put("k", payload)  # type: ignore[arg-type]
    assert box.pending() == 0
    box.close()


@pytest.mark.parametrize("value", [True, "1"])
def test_a_retry_setting_that_is_not_a_number_is_refused(value: object) -> None:
    with pytest.raises(ValueError, match=rf"^base_delay: must be a finite number, got {value!r}$"):
        RetryPolicy(base_delay=value)  # type: ignore[arg-type]


def test_the_backoff_stops_doubling_after_64_attempts_without_overflow() -> None:
    policy = RetryPolicy(base_delay=1.0, max_delay=1e300, jitter=0.0)
    assert policy.delay(63) == 2.0**63 and policy.delay(64) == 2.0**64
    assert policy.delay(65) == 2.0**64 and policy.delay(10**6) == 2.0**64


def test_outbox_and_receiver_wait_10_s_for_a_lock(tmp_path: Path) -> None:
    """The documented busy timeout (``_open_db``): a writer waits for a reader's lock instead of failing."""
    box = Outbox(tmp_path / "o.sqlite", lambda *a: None)
    receiver = IdempotentReceiver(tmp_path / "r.sqlite")
    assert box._db().execute("PRAGMA busy_timeout").fetchone()[0] == 10_000
    assert receiver.connection.execute("PRAGMA busy_timeout").fetchone()[0] == 10_000
    box.close()
    receiver.close()
