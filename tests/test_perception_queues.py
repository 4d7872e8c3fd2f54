"""Queue discipline of the perception chain: drop-oldest per UAV, urgent first, fair, least-loaded dispatch."""

from __future__ import annotations

import pytest

from services.perception.queues import Dispatcher, LatencyStats, StageQueue


def drain(q: StageQueue) -> list:
    out = []
    while (item := q.take()) is not None:
        out.append(item.payload)
    return out


def test_a_full_uav_queue_drops_its_oldest_frame_and_counts_it():
    q = StageQueue(per_source=2, total=100)
    for i in range(4):
        dropped = q.offer("uav1", f"f{i}")
    assert [d.payload for d in dropped] == ["f1"]
    assert drain(q) == ["f2", "f3"] and q.drops["source_full"] == 2 and len(q) == 0


def test_the_global_bound_drops_the_oldest_frame_without_people_first():
    q = StageQueue(per_source=10, total=3)
    q.offer("a", "a0", urgent=True)
    q.offer("b", "b0")
    q.offer("a", "a1")
    dropped = q.offer("c", "c0")
    assert [d.payload for d in dropped] == ["b0"] and q.drops["queue_full"] == 1
    assert drain(q) == ["a0", "a1", "c0"]  # the urgent frame survived and left first


def test_frames_with_people_leave_first_then_round_robin_over_uavs():
    q = StageQueue(per_source=10, total=100)
    for p in ("a1", "a2", "a3"):
        q.offer("a", p)
    q.offer("b", "b1")
    q.offer("c", "c1", urgent=True)
    assert drain(q) == ["c1", "a1", "b1", "a2", "a3"]


def test_dispatch_goes_to_the_least_loaded_replica_and_never_past_its_credits():
    d = Dispatcher()
    d.announce("r1", 2)
    d.announce("r2", 1)
    assert [d.pick() for _ in range(4)] == ["r1", "r1", "r2", None]  # r1 had 2 free, then a tie at 1 -> r1
    d.done("r2")
    assert d.pick() == "r2"
    d.announce("r1", 0)  # gone
    assert d.pick() is None and "r1" not in d.capacity
    d.done("unknown")  # ignored


def test_latency_percentiles_over_a_window():
    s = LatencyStats(window=100)
    assert s.summary() == {"n": 0, "p50_ms": 0.0, "p99_ms": 0.0}
    for ms in range(200):
        s.add(float(ms))
    out = s.summary()
    assert out["n"] == 100 and out["p50_ms"] == pytest.approx(149.5) and out["p99_ms"] >= 198


def test_bad_bounds_are_refused():
    with pytest.raises(ValueError, match="must be >= 1"):
        StageQueue(per_source=0)
