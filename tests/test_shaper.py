"""Link shaper: seeded drops, delays with jitter, stall/cut schedules, Zenoh-style key matching."""

from __future__ import annotations

import pytest

from services.common.shaper import NO_RULE, LinkRule, LinkShaper, key_matches


class FakeClock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class Sink:
    def __init__(self) -> None:
        self.got: list[tuple[str, bytes]] = []

    def __call__(self, key: str, payload: bytes) -> None:
        self.got.append((key, payload))

    @property
    def payloads(self) -> list[bytes]:
        return [p for _, p in self.got]


def outcomes(shaper: LinkShaper, key: str, n: int) -> list[str]:
    sink = Sink()
    return [shaper.submit(key, b"%d" % i, sink) for i in range(n)]


def test_drop_probability_and_reproducibility() -> None:
    rule = LinkRule("dreus/*/uav/*/obs", drop=0.3)
    a = outcomes(LinkShaper([rule], seed=5), "dreus/m1/uav/3/obs", 10_000)
    rate = a.count("dropped") / len(a)
    assert abs(rate - 0.3) < 0.02
    assert set(a) == {"sent", "dropped"}
    assert a == outcomes(LinkShaper([rule], seed=5), "dreus/m1/uav/3/obs", 10_000)
    assert a != outcomes(LinkShaper([rule], seed=6), "dreus/m1/uav/3/obs", 10_000)
    assert outcomes(LinkShaper([LinkRule("**", drop=1.0)]), "x", 100) == ["dropped"] * 100
    assert outcomes(LinkShaper([LinkRule("**", drop=0.0)]), "x", 100) == ["sent"] * 100


def test_no_rule_sends_at_once_and_first_match_wins() -> None:
    sh = LinkShaper([LinkRule("a/b", drop=0.0), LinkRule("a/**", cut=True)])
    sink = Sink()
    assert sh.submit("a/b", b"1", sink) == "sent"  # exempted by the earlier rule
    assert sh.submit("a/c", b"2", sink) == "dropped"
    assert sh.submit("z", b"3", sink) == "sent"
    assert sink.payloads == [b"1", b"3"]
    st = sh.stats()
    assert st["a/b"]["sent"] == 1 and st["a/**"]["dropped"] == 1 and st[NO_RULE]["sent"] == 1


def test_delay_releases_in_order_after_the_delay() -> None:
    clock = FakeClock()
    sh = LinkShaper([LinkRule("k/**", delay_ms=100)], clock=clock)
    sink = Sink()
    for i in range(5):
        assert sh.submit("k/a", b"%d" % i, sink) == "delayed"
        clock.t += 0.01
    assert sh.flush() == 0 and sink.got == []
    assert sh.next_due() == pytest.approx(0.1)
    clock.t = 0.1
    assert sh.flush() == 1
    clock.t = 0.5
    assert sh.flush() == 4
    assert sink.payloads == [b"0", b"1", b"2", b"3", b"4"]
    assert sh.queued() == 0 and sh.stats()["k/**"] == {"sent": 5, "dropped": 0, "delayed": 5, "held": 0}


def test_submit_releases_due_messages_first() -> None:
    clock = FakeClock()
    sh = LinkShaper([LinkRule("slow", delay_ms=50)], clock=clock)
    sink = Sink()
    sh.submit("slow", b"late", sink)
    clock.t = 0.06
    sh.submit("fast", b"now", sink)
    assert sink.payloads == [b"late", b"now"]


def test_jitter_within_bounds_and_keep_order() -> None:
    clock = FakeClock()
    sh = LinkShaper([LinkRule("j", delay_ms=100, jitter_ms=30)], seed=1, clock=clock)
    release: dict[bytes, float] = {}
    for i in range(500):
        sh.submit("j", b"%d" % i, lambda k, p: release.__setitem__(p, clock.t))
    while sh.queued():
        clock.t = sh.next_due()
        sh.flush()
    delays = list(release.values())
    assert len(delays) == 500 and min(delays) >= 0.07 - 1e-12 and max(delays) <= 0.13 + 1e-12
    assert max(delays) - min(delays) > 0.05  # spread over the window, not constant
    order = sorted(release, key=lambda p: (release[p]))
    assert order != [b"%d" % i for i in range(500)]  # jitter reorders ...

    clock.t = 0.0
    sh = LinkShaper([LinkRule("j", delay_ms=100, jitter_ms=30, keep_order=True)], seed=1, clock=clock)
    sink = Sink()
    for i in range(200):
        sh.submit("j", b"%d" % i, sink)
        clock.t += 0.001
    clock.t = 10.0
    sh.flush()
    assert sink.payloads == [b"%d" % i for i in range(200)]  # ... unless the link keeps order


def test_stall_holds_then_releases_in_order() -> None:
    sh = LinkShaper([LinkRule("dreus/m1/cells", stall=True)])
    sink = Sink()
    res = [sh.submit("dreus/m1/cells", b"%d" % i, sink) for i in range(10)]
    assert res == ["held"] * 10 and sink.got == [] and sh.queued() == 10
    assert sh.flush(now=1e9) == 0  # time does not release a stall
    sh.set_rules([LinkRule("other", cut=True)])  # restore (the stall rule is gone)
    assert sink.payloads == [b"%d" % i for i in range(10)]
    assert sh.queued() == 0
    assert sh.stats()["dreus/m1/cells"] == {"sent": 10, "dropped": 0, "delayed": 0, "held": 10}


def test_cut_drops_including_what_was_queued() -> None:
    clock = FakeClock()
    sh = LinkShaper([LinkRule("a/*", delay_ms=100), LinkRule("b", stall=True)], clock=clock)
    sink = Sink()
    for i in range(3):
        sh.submit("a/x", b"a%d" % i, sink)
        sh.submit("b", b"b%d" % i, sink)
        sh.submit("c", b"c%d" % i, sink)  # unshaped
    sh.set_rules([LinkRule("**", cut=True)])
    assert sh.queued() == 0
    assert [sh.submit(k, b"z", sink) for k in ("a/x", "b", "c")] == ["dropped"] * 3
    clock.t = 10.0
    sh.flush()
    sh.set_rules([])  # restore: nothing queued comes back
    assert sink.payloads == [b"c0", b"c1", b"c2"]
    assert sh.stats()["**"]["dropped"] == 9
    assert sh.submit("a/x", b"back", sink) == "sent"


def test_removing_a_stall_keeps_delayed_due_times() -> None:
    clock = FakeClock()
    sh = LinkShaper([LinkRule("d", delay_ms=100)], clock=clock)
    sink = Sink()
    sh.submit("d", b"1", sink)
    sh.set_rules([LinkRule("d", stall=True)])  # in flight when the stall begins: held
    sh.submit("d", b"2", sink)
    assert sh.queued() == 2 and sink.got == []
    sh.set_rules([])
    assert sink.payloads == [b"1", b"2"]


@pytest.mark.parametrize(("pattern", "key", "expected"), [
    ("a/*/c", "a/b/c", True),
    ("a/*/c", "a/b/x/c", False),
    ("a/*", "a", False),
    ("a/**", "a", True),
    ("a/**", "a/b/c", True),
    ("a/**/c", "a/c", True),
    ("a/**/c", "a/b/x/c", True),
    ("a/**/c", "a/b/x/d", False),
    ("**", "anything/at/all", True),
    ("**/obs", "dreus/m1/uav/3/obs", True),
    ("dreus/*/uav/*/obs", "dreus/m1/uav/3/obs", True),
    ("dreus/*/uav/*/obs", "dreus/m1/uav/3/action", False),
    ("dreus/*/uav/*", "dreus/m1/uav/3/obs", False),
    ("dreus/m1/uav/$*/obs", "dreus/m1/uav/12/obs", True),
    ("dreus/m1/alive/uav$*/*", "dreus/m1/alive/uavx/1", True),
    ("a/b", "a/b", True),
    ("a/b", "a/bc", False),
    ("a/**/b/**", "a/x/b", True),
])
def test_key_matches(pattern: str, key: str, expected: bool) -> None:
    assert key_matches(pattern, key) is expected


@pytest.mark.parametrize(("kwargs", "field"), [
    (dict(pattern="k", drop=1.5), "drop"),
    (dict(pattern="k", drop=-0.1), "drop"),
    (dict(pattern="k", drop=float("nan")), "drop"),
    (dict(pattern="k", delay_ms=-1), "delay_ms"),
    (dict(pattern="k", jitter_ms=-5), "jitter_ms"),
    (dict(pattern="k", stall="yes"), "stall"),
    (dict(pattern="k", cut=1), "cut"),
    (dict(pattern=""), "pattern"),
    (dict(pattern="a//b"), "pattern"),
    (dict(pattern="a/b*"), "pattern"),
    (dict(pattern="a/#"), "pattern"),
])
def test_rule_validation_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=rf"^{field}:"):
        LinkRule(**kwargs)


def test_set_rules_refuses_non_rules() -> None:
    with pytest.raises(TypeError, match="LinkRule"):
        LinkShaper([{"pattern": "k"}])  # type: ignore[list-item]


def test_per_rule_determinism_independent_of_other_traffic() -> None:
    key = "dreus/m1/uav/1/obs"
    rule = LinkRule("dreus/m1/uav/*/obs", drop=0.5, delay_ms=10, jitter_ms=5)
    alone = outcomes(LinkShaper([rule], seed=9), key, 500)

    # another rule added in front for another key, and interleaved traffic on it and on a sibling
    # key under the same wildcard rule: this key's outcomes do not change
    sh = LinkShaper([LinkRule("dreus/m1/uav/*/camera", drop=0.9), rule], seed=9)
    sink = Sink()
    mixed = []
    for i in range(500):
        sh.submit("dreus/m1/uav/1/camera", b"c", sink)
        if i % 3 == 0:
            sh.submit("dreus/m1/uav/2/obs", b"o2", sink)
        mixed.append(sh.submit(key, b"%d" % i, sink))
    assert mixed == alone
    assert outcomes(LinkShaper([rule], seed=9), "dreus/m1/uav/2/obs", 500) != alone  # keys differ


def test_changing_delay_settings_does_not_shift_drops() -> None:
    key = "k"
    plain = outcomes(LinkShaper([LinkRule(key, drop=0.4)], seed=2), key, 300)
    delayed = outcomes(LinkShaper([LinkRule(key, drop=0.4, delay_ms=5, jitter_ms=5)], seed=2), key, 300)
    assert [o == "dropped" for o in plain] == [o == "dropped" for o in delayed]


def test_release_send_errors_are_counted() -> None:
    clock = FakeClock()
    sh = LinkShaper([LinkRule("k", delay_ms=1)], clock=clock)
    sink = Sink()

    def broken(key: str, payload: bytes) -> None:
        raise ConnectionError("gone")

    sh.submit("k", b"1", broken)
    sh.submit("k", b"2", sink)
    clock.t = 1.0
    assert sh.flush() == 1 and sh.send_errors == 1 and sink.payloads == [b"2"]
