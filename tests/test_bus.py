"""The bus layer against a real Zenoh router process on a random loopback port."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import zenoh
from conftest import answered, subscribed, wait_for

from services.common import codec
from services.common.bus import Bus, BusConfig, zenoh_config
from services.common.config import ConfigError
from services.common.shaper import LinkRule, LinkShaper


def bus(endpoint: str, role: str, ident: int | str = 0, **kw) -> Bus:
    return Bus(BusConfig(mission="t1", connect=(endpoint,), wait_s=5.0), role, ident, **kw)


def test_typed_messages_cross_the_router(router):
    got = []
    with bus(router, "env") as env, bus(router, "uav", 1) as uav:
        env.subscribe(env.keys.uav("*", "action"), codec.Action, lambda k, m: got.append((k, m.action)))
        assert subscribed(uav.session, uav.keys.uav(1, "action"))
        for a in (3, 7, 10):
            uav.publish(uav.keys.uav(1, "action"), codec.Action(tick=1, uav_id=1, action=a))
        assert wait_for(lambda: len(got) == 3)
    assert got == [("dreus/t1/uav/1/action", 3), ("dreus/t1/uav/1/action", 7), ("dreus/t1/uav/1/action", 10)]
    assert env.counts["received"] == 3 and env.counts["dropped"] == 0


def test_malformed_payloads_are_dropped_counted_and_the_service_keeps_running(router):
    got = []
    key = "dreus/t1/uav/2/action"
    raw_config = zenoh_config(BusConfig(mission="t1", connect=(router,)))
    with bus(router, "env") as env, zenoh.open(raw_config) as raw:
        env.subscribe(key, codec.Action, lambda k, m: got.append(m.action))
        assert subscribed(raw, key)
        invalid = codec.Action(schema=1, tick=1, uav_id=2, action=99).SerializeToString()
        raw.put(key, b"\xff\x00garbage")                                        # does not parse
        raw.put(key, codec.encode(codec.Tick(mission="t1", tick=1)),
                encoding=codec.encoding_of(codec.Tick))                          # another message type
        raw.put(key, invalid, encoding=codec.encoding_of(codec.Action))          # parses, fails validation
        raw.put(key, codec.Action(tick=1, uav_id=2, action=1).SerializeToString(),
                encoding=codec.encoding_of(codec.Action))                        # schema 0: unversioned
        raw.put(key, codec.encode(codec.Action(tick=2, uav_id=2, action=4)),
                encoding=codec.encoding_of(codec.Action))                        # valid
        assert wait_for(lambda: got == [4] and env.counts["dropped"] == 4)


def test_a_failing_handler_is_counted_and_the_subscription_lives_on(router):
    seen = []

    def handler(key, msg):
        seen.append(msg.action)
        if msg.action == 0:
            raise RuntimeError("boom")

    with bus(router, "env") as env, bus(router, "uav", 3) as uav:
        env.subscribe(env.keys.uav(3, "action"), codec.Action, handler)
        assert subscribed(uav.session, uav.keys.uav(3, "action"))
        for a in (0, 5):
            uav.publish(uav.keys.uav(3, "action"), codec.Action(tick=1, uav_id=3, action=a))
        assert wait_for(lambda: seen == [0, 5])
        assert env.counts["handler_errors"] == 1


def test_liveliness_shows_who_is_up_and_a_killed_process_disappears(router):
    script = textwrap.dedent(f"""
        import time
        from services.common.bus import Bus, BusConfig
        b = Bus(BusConfig(mission="t1", connect=("{router}",)), "uav", 9).open()
        print("up", flush=True)
        time.sleep(60)
    """)
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    events = []
    try:
        with bus(router, "env") as env:
            env.watch_alive("uav", lambda ident, up: events.append((ident, up)))
            assert child.stdout.readline().strip() == "up"
            assert wait_for(lambda: "9" in env.alive("uav"))
            os.kill(child.pid, signal.SIGKILL)
            child.wait(5)
            assert wait_for(lambda: "9" not in env.alive("uav"), timeout=8.0)
            assert wait_for(lambda: ("9", False) in events)
            assert ("9", True) in events
    finally:
        if child.poll() is None:
            child.kill()


def test_the_link_shaper_sits_in_the_publish_path(router):
    got = []
    key = "dreus/t1/uav/4/action"
    shaper = LinkShaper([LinkRule(pattern="dreus/t1/uav/4/*", drop=1.0)], seed=0)
    with bus(router, "env") as env, bus(router, "uav", 4, shaper=shaper) as uav:
        env.subscribe(key, codec.Action, lambda k, m: got.append(m.action))
        assert subscribed(uav.session, key)
        assert uav.publish(key, codec.Action(tick=1, uav_id=4, action=2)) == "dropped"
        shaper.set_rules([])
        assert uav.publish(key, codec.Action(tick=2, uav_id=4, action=6)) == "sent"
        assert wait_for(lambda: got == [6])
    assert uav.stats()["shaper"]["dreus/t1/uav/4/*"]["dropped"] == 1


def test_an_unreachable_router_is_a_clear_error_after_the_wait():
    start = time.monotonic()
    b = Bus(BusConfig(mission="t1", connect=("tcp/127.0.0.1:9",), wait_s=1.0), "uav", 0)
    with pytest.raises(ConfigError, match=r"router: tcp/127.0.0.1:9 unreachable after 1 s"):
        b.open()
    assert time.monotonic() - start < 6.0


@pytest.mark.parametrize("kw, needle", [
    ({"mission": "a/b"}, "mission: 'a/b' must be"), ({"connect": ("nowhere",)}, "endpoint: 'nowhere'"),
    ({"connect": ()}, "connect: a client needs"), ({"mode": "server"}, "mode: 'server' is not one of"),
])
def test_bad_bus_configuration_names_the_field(kw, needle):
    with pytest.raises(ConfigError, match=needle):
        BusConfig(**kw)


def test_bus_config_from_the_environment(monkeypatch):
    monkeypatch.setenv("DREUS_ROUTER", "tcp/127.0.0.2:7447, tcp/127.0.0.3:7447")
    monkeypatch.setenv("DREUS_MISSION", "quake-7")
    cfg = BusConfig.from_env()
    assert cfg.connect == ("tcp/127.0.0.2:7447", "tcp/127.0.0.3:7447") and cfg.keys.root == "dreus/quake-7"


def test_a_router_with_credentials_admits_only_known_users(tmp_path):
    creds = tmp_path / "users.txt"
    creds.write_text("uav:s3cret\n")
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", "tcp/127.0.0.1:0",
                             "--credentials", str(creds)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        endpoint = json.loads(proc.stdout.readline())["endpoints"][0]
        good = BusConfig(mission="t1", connect=(endpoint,), user="uav", password="s3cret", wait_s=3.0)
        with Bus(good, "uav", 0) as ok:
            assert ok.session is not None
        assert "s3cret" not in repr(good)
        for user, password in (("uav", "wrong"), ("", "")):
            bad = BusConfig(mission="t1", connect=(endpoint,), user=user, password=password, wait_s=1.0)
            with pytest.raises(ConfigError, match="unreachable"):
                Bus(bad, "uav", 1).open()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
    creds.write_text("no-colon-here\n")
    result = subprocess.run([sys.executable, "-m", "services.cli", "router", "--credentials", str(creds)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "line 1 is not user:password" in result.stderr


def test_typed_queries_get_valid_replies_only(router):
    with bus(router, "db") as db, bus(router, "uav", 5) as client, \
            zenoh.open(zenoh_config(BusConfig(mission="t1", connect=(router,)))) as raw:
        db.queryable("dreus/t1/db/tick", lambda key: codec.Tick(mission="t1", tick=42))
        db.queryable("dreus/t1/db/broken", lambda key: 1 / 0)
        raw.declare_queryable("dreus/t1/db/garbage", lambda q: q.reply("dreus/t1/db/garbage", b"\xff\xfe"))
        assert all(answered(client.session, f"dreus/t1/db/{k}") for k in ("tick", "broken", "garbage"))
        assert [m.tick for m in client.query("dreus/t1/db/tick", codec.Tick)] == [42]
        assert client.query("dreus/t1/db/broken", codec.Tick, timeout=1.0) == []
        assert db.counts["handler_errors"] == 1
        assert client.query("dreus/t1/db/garbage", codec.Tick, timeout=1.0) == []
        assert client.counts["dropped"] == 1
