"""Random packet loss with a network namespace, a veth pair and iptables' statistic match.

Where the machine cannot (not root, no iptables), the link tests are skipped with the reason. What is
meaningful to check: UDP datagrams are lost at about the configured rate in each direction (counted on
both ends and by iptables); Zenoh over TCP still delivers every message, in order, only later
(retransmissions)."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator

import pytest
from conftest import skip_unless_required, wait_for

from services.chaos.netloss import LossyLink, NetnsError, netns_support
from services.common import codec
from services.common.bus import Bus, BusConfig

SUPPORTED, WHY = netns_support()


@pytest.fixture
def netns() -> None:
    if not SUPPORTED:
        skip_unless_required("iptables", f"network namespaces + iptables unavailable here: {WHY}")


needs_netns = pytest.mark.usefixtures("netns")
KEY = "dreus/chaos/test/lossy"


def _name(tag: str) -> str:
    return f"dreus-t{os.getpid()}-{tag}"


# ---------------------------------------------------------------------- config (everywhere)
@pytest.mark.parametrize("kwargs, field", [({"loss": 1.5}, "loss"), ({"loss": -0.1}, "loss"), ({"loss": True}, "loss"),
                                           ({"loss": 0.1, "subnet": "8.8.8.0/30"}, "subnet"),
                                           ({"loss": 0.1, "subnet": "10.0.0.0/31"}, "subnet"),
                                           ({"loss": 0.1, "subnet": "10.0.0.1/30"}, "subnet")])
def test_a_bad_link_names_its_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        LossyLink("dreus-x", **kwargs)


def test_a_bad_name_is_refused_and_wrap_prefixes_ip_netns_exec():
    with pytest.raises(ValueError, match="name"):
        LossyLink("bad name; rm -rf /", 0.1)
    link = LossyLink("dreus-x", 0.25)
    assert link.wrap(["python", "-V"]) == ["ip", "netns", "exec", "dreus-x", "python", "-V"]
    assert len(link.veth_host) <= 15 and len(link.veth_ns) <= 15
    with pytest.raises(ValueError, match="loss"):
        link.set_loss(2)


def test_support_is_reported_with_a_reason(monkeypatch):
    ok, why = netns_support()
    assert isinstance(ok, bool) and (ok == (why == ""))
    probe = netns_support.__wrapped__  # uncached
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert probe() == (False, "not root: network namespaces and iptables need root")
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    monkeypatch.setattr(shutil, "which", lambda tool: None if tool == "iptables" else "/usr/sbin/ip")
    assert probe()[0] is False and "iptables" in probe()[1]


# ---------------------------------------------------------------------- the link itself
def _exists(link: LossyLink) -> tuple[bool, bool, bool]:
    """Whether its namespace, its veth and its chain on the host's firewall exist."""
    ns = link.name in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    veth = subprocess.run(["ip", "link", "show", link.veth_host], capture_output=True).returncode == 0
    rules = subprocess.run(["iptables", "-S"], capture_output=True, text=True).stdout
    return ns, veth, link.host_chain in rules


@needs_netns
def test_the_link_is_built_and_removed_and_a_failed_open_leaves_nothing_of_its_own():
    link = LossyLink(_name("a"), 0.0)
    with link:
        assert _exists(link) == (True, True, True)
        assert link.host_ip and link.ns_ip and link.host_ip != link.ns_ip
        twin = LossyLink(link.name, 0.0)  # the name is taken: open fails, and must not delete the other's
        with pytest.raises(NetnsError, match="netns"):
            twin.open()
        assert _exists(link) == (True, True, True)
    assert wait_for(lambda: _exists(link) == (False, False, False), 3.0)
    link.close()  # twice is fine


UDP_CLIENT = textwrap.dedent("""
    import json, socket, sys, threading, time
    host, port, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    s.settimeout(0.1)
    echoed, back = set(), threading.Event()
    def receive():
        while not back.is_set():
            try:
                i = int(s.recv(64))
            except socket.timeout:
                continue
            if i < 0:
                back.set()
            else:
                echoed.add(i)
    rx = threading.Thread(target=receive, daemon=True)
    rx.start()
    for i in range(n):
        s.sendto(b"%d" % i, (host, port))
        if i % 20 == 0:
            time.sleep(0.001)  # paced: socket buffers must not add losses of their own
    # a barrier, not a wait: the path keeps order, so once an end marker (-1) is echoed every echo
    # sent before it has arrived or was lost; markers are resent (paced) since they can be lost too
    deadline = time.monotonic() + 30.0
    while not back.wait(0.02) and time.monotonic() < deadline:
        s.sendto(b"-1", (host, port))
    rx.join()
    print(json.dumps({"sent": n, "echoed": len(echoed), "barrier": back.is_set()}))
""")


def _udp_round(link: LossyLink, n: int) -> tuple[int, int, int]:
    """Send n datagrams from inside the namespace to an echo on the host: (sent, received by the host, echoed back)."""
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    server.bind((link.host_ip, 0))
    server.settimeout(0.2)
    received: set[int] = set()
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            try:
                data, peer = server.recvfrom(64)
            except TimeoutError:
                continue
            if int(data) >= 0:  # not an end marker
                received.add(int(data))
            server.sendto(data, peer)

    thread = threading.Thread(target=echo, daemon=True)
    thread.start()
    try:
        out = subprocess.run(link.wrap([sys.executable, "-c", UDP_CLIENT, link.host_ip, str(server.getsockname()[1]),
                                        str(n)]), capture_output=True, text=True, timeout=60, check=True)
    finally:
        stop.set()
        thread.join()
        server.close()
    res = json.loads(out.stdout)
    assert res["barrier"], "no end marker came back in 30 s"
    return res["sent"], len(received), res["echoed"]


@needs_netns
def test_udp_datagrams_are_lost_at_about_the_configured_rate_each_way():
    n, loss = 3000, 0.2
    with LossyLink(_name("udp"), loss) as link:
        sent, got, echoed = _udp_round(link, n)
        up, down = 1 - got / sent, 1 - echoed / got
        dropped = link.dropped()
        link.set_loss(0.0)
        clean_sent, clean_got, clean_echoed = _udp_round(link, n)
    print(f"loss {loss}: up {up:.3f}, down {down:.3f}, round trip {1 - echoed / sent:.3f} "
          f"(expected {1 - (1 - loss) ** 2:.3f}); iptables dropped {dropped} = {sent - echoed} lost; "
          f"after set_loss(0): {clean_sent - clean_echoed} of {clean_sent} lost")
    assert abs(up - loss) < 0.05 and abs(down - loss) < 0.05  # sigma ~ 0.008 at n = 3000
    assert abs(dropped - (sent - echoed)) <= 0.01 * n  # the losses are iptables' own, not buffers'
    assert clean_got == clean_echoed == clean_sent


PUBLISHER = textwrap.dedent("""
    import sys, threading, time
    from services.common import codec
    from services.common.bus import Bus, BusConfig
    endpoint, key, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    with Bus(BusConfig(mission="chaos", connect=(endpoint,), wait_s=10.0), "test", "lossy") as bus:
        acked = threading.Event()
        bus.subscribe(key + "/ack", codec.Tick, lambda k, m: acked.set() if m.tick >= n else None)
        probe = bus.session.declare_publisher(key)  # start once the router says someone listens
        deadline = time.monotonic() + 10.0
        while not probe.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        probe.undeclare()
        for i in range(1, n + 1):
            bus.publish(key, codec.Tick(mission="chaos", tick=i, world_time_s=time.monotonic()))
            time.sleep(0.02)  # paced
        # close only once the host has every tick: retransmissions still in flight would be cut
        sys.exit(0 if acked.wait(30.0) else 3)
""")


@pytest.fixture
def lossy_router() -> Iterator[tuple[LossyLink, str]]:
    """A lossless link (set the loss in the test) and a real router listening on its host side."""
    with LossyLink(_name("zen"), 0.0) as link:
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", f"tcp/{link.host_ip}:0"],
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            yield link, json.loads(proc.stdout.readline())["endpoints"][0]
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=10)


def _zenoh_round(link: LossyLink, endpoint: str, n: int) -> list[tuple[int, float]]:
    got: list[tuple[int, float]] = []
    with Bus(BusConfig(mission="chaos", connect=(endpoint,), wait_s=5.0), "test", "host") as sub:
        sub.subscribe(KEY, codec.Tick, lambda k, m: got.append((m.tick, time.monotonic() - m.world_time_s)))
        proc = subprocess.Popen(link.wrap([sys.executable, "-c", PUBLISHER, endpoint, KEY, str(n)]),
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            wait_for(lambda: len(got) >= n or proc.poll() is not None, 60.0)
            ack = codec.Tick(mission="chaos", tick=n, world_time_s=0.0)
            while proc.poll() is None and len(got) >= n:  # until the publisher has seen it (paced resends)
                sub.publish(KEY + "/ack", ack)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(0.5)
        finally:
            if proc.poll() is None:
                proc.kill()
            err = proc.communicate(timeout=30)[1]
        assert proc.returncode == 0, f"publisher exited {proc.returncode}: {err[-2000:]}"
    return got


@needs_netns
@pytest.mark.slow
def test_zenoh_over_tcp_loses_nothing_under_packet_loss(lossy_router):
    link, endpoint = lossy_router
    n = 100
    clean = _zenoh_round(link, endpoint, n)
    link.set_loss(0.1)
    lossy = _zenoh_round(link, endpoint, n)
    dropped = link.dropped()

    def summary(got: list[tuple[int, float]]) -> str:
        lat = sorted(x for _, x in got)
        return (f"{len(got)}/{n}, latency median {lat[len(lat) // 2] * 1e3:.1f} ms, "
                f"p95 {lat[int(0.95 * (len(lat) - 1))] * 1e3:.1f} ms, max {lat[-1] * 1e3:.1f} ms")

    print(f"zenoh, loss 0: {summary(clean)}; loss 0.1: {summary(lossy)}; iptables dropped {dropped} packets")
    assert [t for t, _ in clean] == list(range(1, n + 1))
    assert [t for t, _ in lossy] == list(range(1, n + 1))  # every message, in order: TCP retransmits
    assert dropped > 0  # packets really were lost on the way; the latency they cost is printed, not asserted
    # (a timing comparison failed once on a loaded CI machine: the clean run's worst case was 73 ms)
