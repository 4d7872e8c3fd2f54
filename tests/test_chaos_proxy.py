"""The userspace TCP proxy: plain TCP first (order, delay, stats), then Zenoh sessions through it
against a real router process (delay, cut and reconnection, blackhole)."""

from __future__ import annotations

import contextlib
import socket
import socketserver
import threading
import time
from collections.abc import Iterator

import pytest
from conftest import wait_for

from services.chaos.proxy import ProxyState, TcpProxy, parse_target
from services.common import codec
from services.common.bus import Bus, BusConfig

KEY = "dreus/chaos/test/ticks"


# ---------------------------------------------------------------------- config
@pytest.mark.parametrize("field, value", [("delay_ms", -1.0), ("jitter_ms", float("nan")), ("delay_ms", True),
                                          ("blackhole", 1), ("cut", "yes")])
def test_a_bad_state_names_its_field(field, value):
    with pytest.raises(ValueError, match=field):
        ProxyState(**{field: value})


def test_targets_must_be_tcp_endpoints():
    assert parse_target("tcp/127.0.0.1:7447") == ("127.0.0.1", 7447)
    for bad in ("udp/127.0.0.1:7447", "127.0.0.1:7447", "tcp/127.0.0.1:x"):
        with pytest.raises(ValueError, match="endpoint|target"):
            TcpProxy(bad)
    with pytest.raises(ValueError, match="listen_port"):
        TcpProxy("tcp/127.0.0.1:7447", listen_port=70000)


# ---------------------------------------------------------------------- plain TCP
class _Echo(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        with contextlib.suppress(ConnectionError):  # the proxy resets connections on purpose
            while data := self.request.recv(65536):
                self.request.sendall(data)


@pytest.fixture
def echo() -> Iterator[str]:
    server = socketserver.ThreadingTCPServer(("127.0.0.1", 0), _Echo)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield f"tcp/127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def _connect(endpoint: str) -> socket.socket:
    host, port = parse_target(endpoint)
    s = socket.create_connection((host, port), timeout=3.0)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def _recv_exactly(s: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("closed")
        buf += chunk
    return buf


def test_bytes_pass_in_order_under_jitter_and_each_direction_is_delayed(echo):
    with TcpProxy(echo, seed=3) as proxy, _connect(proxy.endpoint) as s:
        s.sendall(b"hello")
        assert _recv_exactly(s, 5) == b"hello"
        proxy.set(ProxyState(delay_ms=100.0))
        t0 = time.monotonic()
        s.sendall(b"x")
        _recv_exactly(s, 1)
        rtt = time.monotonic() - t0
        assert 0.2 <= rtt < 5.0, rtt  # 100 ms up + 100 ms down (the upper bound only catches a hang)
        # jitter larger than the gap between chunks would reorder them on a datagram link: not on TCP
        proxy.set(ProxyState(delay_ms=30.0, jitter_ms=25.0))
        sent = b"".join(b"%04d" % i for i in range(40))
        for i in range(40):
            s.sendall(sent[4 * i:4 * i + 4])
            time.sleep(0.002)
        assert _recv_exactly(s, len(sent)) == sent
        stats = proxy.stats()
    assert stats["accepted"] == 1 and stats["bytes_up"] == stats["bytes_down"] == 5 + 1 + len(sent)
    assert stats["delayed"] >= 2 and stats["blackholed"] == 0


def test_cut_resets_live_connections_refuses_new_ones_and_restores_on_the_same_port(echo):
    with TcpProxy(echo) as proxy, _connect(proxy.endpoint) as s:
        port = proxy.endpoint
        s.sendall(b"a")
        assert _recv_exactly(s, 1) == b"a"
        proxy.set(ProxyState(cut=True))
        with pytest.raises(OSError):  # reset by the proxy (or closed): either way the link is gone
            s.sendall(b"b")
            time.sleep(0.05)
            s.sendall(b"b")
            _recv_exactly(s, 1)
        with pytest.raises(OSError), _connect(proxy.endpoint) as s2:  # the reset may even beat connect()
            s2.sendall(b"c")
            _recv_exactly(s2, 1)
        assert wait_for(lambda: proxy.stats()["refused"] == 1, 2.0)
        proxy.set(ProxyState())
        assert proxy.endpoint == port
        with _connect(proxy.endpoint) as s3:
            s3.sendall(b"d")
            assert _recv_exactly(s3, 1) == b"d"
        assert proxy.stats()["accepted"] == 2


# ---------------------------------------------------------------------- Zenoh through the proxy
def _bus(endpoint: str, ident: str) -> Bus:
    return Bus(BusConfig(mission="chaos", connect=(endpoint,), wait_s=5.0), "test", ident)


class Probe:
    """Publish numbered ticks on one bus, record when each arrives on the other."""

    def __init__(self, pub: Bus, sub: Bus) -> None:
        self.pub, self.n = pub, 0
        self.sent: dict[int, float] = {}
        self.arrived: dict[int, float] = {}
        sub.subscribe(KEY, codec.Tick, lambda k, m: self.arrived.setdefault(m.tick, time.monotonic()))

    def send(self) -> int:
        self.n += 1
        self.sent[self.n] = time.monotonic()
        self.pub.publish(KEY, codec.Tick(mission="chaos", tick=self.n))
        return self.n

    def until_one_arrives(self, timeout: float, every: float = 0.05) -> float | None:
        """Keep sending until a tick sent from now on arrives; the seconds that took (None: none did)."""
        t0, first = time.monotonic(), self.n + 1
        while time.monotonic() - t0 < timeout:
            self.send()
            got = [t for i, t in self.arrived.items() if i >= first]
            if got:
                return min(got) - t0
            time.sleep(every)
        return None

    def latencies(self, since: int) -> list[float]:
        return [self.arrived[i] - self.sent[i] for i in self.arrived if i >= since]

    def arrived_since(self, since: int) -> list[int]:
        return [i for i in self.arrived if i >= since]


@pytest.fixture
def proxy(router) -> Iterator[TcpProxy]:
    with TcpProxy(router, seed=1) as p:
        yield p


def test_messages_pass_the_proxy_both_ways(router, proxy):
    with _bus(router, "direct") as direct, _bus(proxy.endpoint, "proxied") as proxied:
        up, down = Probe(proxied, direct), Probe(direct, proxied)
        assert up.until_one_arrives(3.0) is not None
        assert down.until_one_arrives(3.0) is not None
        first = up.n + 1
        for _ in range(20):
            up.send()
        assert wait_for(lambda: len(up.arrived_since(first)) == 20, 3.0)
    stats = proxy.stats()
    assert stats["accepted"] >= 1 and stats["bytes_up"] > 0 and stats["bytes_down"] > 0


def test_a_delay_of_200_ms_shows_in_the_latency(router, proxy):
    with _bus(router, "direct") as direct, _bus(proxy.endpoint, "proxied") as proxied:
        probe = Probe(proxied, direct)
        assert probe.until_one_arrives(3.0) is not None
        base = probe.latencies(1)
        proxy.set(ProxyState(delay_ms=200.0))
        first = probe.n + 1
        for _ in range(10):
            probe.send()
            time.sleep(0.05)
        assert wait_for(lambda: len(probe.arrived_since(first)) == 10, 3.0)
        lat = sorted(probe.latencies(first))
    print(f"latency without delay {min(base) * 1e3:.1f} ms; with 200 ms: "
          f"min {lat[0] * 1e3:.1f} median {lat[len(lat) // 2] * 1e3:.1f} max {lat[-1] * 1e3:.1f} ms")
    assert lat[0] >= 0.200 and lat[-1] < 5.0  # the delay is applied; the upper bound only catches a hang


def test_a_cut_stops_messages_and_after_restore_they_flow_again(router, proxy):
    with _bus(router, "direct") as direct, _bus(proxy.endpoint, "proxied") as proxied:
        probe = Probe(direct, proxied)  # the subscriber is behind the proxy: it must re-declare after reconnecting
        assert probe.until_one_arrives(3.0) is not None
        proxy.set(ProxyState(cut=True))
        first = probe.n + 1
        for _ in range(10):
            probe.send()
            time.sleep(0.1)
        assert probe.arrived_since(first) == []
        assert proxy.stats()["reset"] >= 1
        proxy.set(ProxyState())
        back = probe.until_one_arrives(20.0)
    print(f"cut 1.0 s: back {back} s after restore; {proxy.stats()}")
    assert back is not None
    assert proxy.stats()["accepted"] >= 2  # it reconnected through the same port


def test_a_blackhole_delivers_nothing_while_it_lasts(router, proxy):
    with _bus(router, "direct") as direct, _bus(proxy.endpoint, "proxied") as proxied:
        probe = Probe(proxied, direct)
        assert probe.until_one_arrives(3.0) is not None
        proxy.set(ProxyState(blackhole=True))
        first = probe.n + 1
        for _ in range(10):
            probe.send()
            time.sleep(0.1)
        assert probe.arrived_since(first) == []
        assert proxy.stats()["blackholed"] >= 1 and proxy.stats()["open"] >= 1  # stalled, not closed
        proxy.set(ProxyState())
        back = probe.until_one_arrives(20.0)
    print(f"blackhole 1.0 s: back {back} s after lifting it; {proxy.stats()}")
    assert back is not None


def test_a_blackhole_longer_than_the_lease_gets_the_session_declared_dead(router, proxy):
    """The point of a blackhole: nothing is closed, so only Zenoh's lease (3 s here) ends the session."""
    events: list[tuple[float, str, bool]] = []
    with _bus(router, "direct") as direct, _bus(proxy.endpoint, "proxied") as proxied:
        direct.watch_alive("test", lambda ident, alive: events.append((time.monotonic(), ident, alive)))
        probe = Probe(proxied, direct)
        assert probe.until_one_arrives(3.0) is not None
        assert wait_for(lambda: ("proxied", True) in [(i, a) for _, i, a in events], 2.0)
        t0 = time.monotonic()
        proxy.set(ProxyState(blackhole=True))
        first = probe.n + 1
        while time.monotonic() - t0 < 15.0 and ("proxied", False) not in [(i, a) for _, i, a in events]:
            probe.send()
            time.sleep(0.1)
        dead = [t - t0 for t, i, a in events if i == "proxied" and not a]
        assert probe.arrived_since(first) == []
        proxy.set(ProxyState())
        t1 = time.monotonic()
        back = probe.until_one_arrives(20.0)
        assert wait_for(lambda: events[-1][1:] == ("proxied", True), 3.0)
        alive_again = events[-1][0] - t1
    print(f"blackhole: declared dead {dead} s after it began (lease 3 s); messages back {back} s and "
          f"alive again {alive_again:.2f} s after lifting it")
    assert dead  # declared dead by the lease (about 3 s; the exact time is printed, not asserted)
    assert back is not None
