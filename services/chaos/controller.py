"""The fault schedule applied to a running mission: a :class:`~services.launch.LaunchHook` for ``dreus up``.

The launcher starts and restarts the services; this hook, called from its loop about five times a
second, turns the profile's faults on and off at their times and records what happened:

- ``link`` faults become the ``LinkRules`` published on ``dreus/{m}/chaos/links`` (every service was
  started with ``DREUS_CHAOS=1`` and shapes what it publishes by the rules for its role); the rules
  are republished every second, so a restarted service follows them too;
- ``proxy`` and ``partition`` faults set the state of the TCP proxy that stands between the ground
  station (database, aggregator) and the router;
- ``kill`` and ``router_restart`` SIGKILL processes; the launcher restarts them, and the hook
  measures how long until each one's liveliness token is back on the bus;
- ``loss`` puts the matching services inside a network namespace joined to the host by a veth pair
  (``netloss.LossyLink``), reaching the router through a second proxy on the veth's host address;
  iptables drops ``loss`` of their packets in both directions during the fault (0 otherwise). Where
  that is impossible (not root, no iptables) the fault is recorded as skipped with the reason, and
  the services run as usual.

It also samples, once a second, the database's counts (survivors, sightings, cells) from its file, and
the world ticks it sees on the bus, which is how "the swarm kept flying during the fault" is shown.
"""

from __future__ import annotations

import contextlib
import fnmatch
import signal
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from services.chaos.profile import Fault, Profile
from services.common import codec
from services.common.bus import Bus, BusConfig
from services.common.logs import get_logger
from services.launch import LaunchHook, Service


class ChaosHook(LaunchHook):
    def __init__(self, profile: Profile, seed: int, mission: str, db_file: Path | None = None) -> None:
        self.profile, self.seed, self.mission, self.db_file = profile, seed, mission, db_file
        self.rng = np.random.default_rng([seed, 7])
        self.t0: float | None = None  # the mission starts with its first world tick: fault times count from there
        self.faults: list[dict] = []  # the schedule as it was applied
        self.restarts: list[dict] = []
        self.samples: list[dict] = []
        self.ticks: list[tuple[float, int]] = []
        self.skipped: list[str] = []
        self._state = ["pending"] * len(profile.faults)
        self.dropped = 0  # packets iptables dropped during loss faults
        self._alive: dict[tuple[str, str], float] = {}  # (role, id) -> last time its token appeared
        self._lock = threading.Lock()
        self._version, self._next_rules, self._next_sample = 0, 0.0, 0.0
        self.proxy = None
        self.bus: Bus | None = None
        self.link = self.ns_proxy = None  # the network namespace of the ``loss`` faults, and its proxy

    # ------------------------------------------------------------------ launcher hooks
    def router_started(self, endpoint: str) -> str:
        from services.chaos.proxy import TcpProxy

        self.router = endpoint
        self.proxy = TcpProxy(endpoint, seed=self.seed).start()
        if any(f.kind == "loss" for f in self.profile.faults):
            self._open_netns(endpoint)
        # the harness's own log lines go beside the mission's logs, not between the console's lines
        log = None if self.db_file is None else get_logger(f"chaos.{self.mission}",
                                                           path=self.db_file.parent / "chaos.log")
        self.bus = Bus(BusConfig(mission=self.mission, connect=(endpoint,)), "chaos", 0, log=log).open()
        self.bus.subscribe(self.bus.keys.tick, codec.Tick, self._on_tick)
        return self.proxy.endpoint

    def _open_netns(self, endpoint: str) -> None:
        import os

        from services.chaos.netloss import LossyLink, NetnsError, netns_support
        from services.chaos.proxy import TcpProxy

        ok, why = netns_support()
        if not ok:
            self.skipped.append(f"packet loss: {why}")
            return
        try:
            self.link = LossyLink(f"dreus{os.getpid() % 100000}", 0.0).open()
        except (NetnsError, OSError) as err:
            self.skipped.append(f"packet loss: {err}")
            return
        self.ns_proxy = TcpProxy(endpoint, seed=self.seed, listen_host=self.link.host_ip).start()

    def command(self, name: str, argv: list[str]) -> list[str]:
        """Services targeted by a ``loss`` fault run inside the namespace, through the namespace's proxy."""
        targeted = any(f.kind == "loss" and any(fnmatch.fnmatch(name, t) for t in f.targets)
                       for f in self.profile.faults)
        if self.link is None or not targeted or "--router" not in argv:
            return argv
        out = list(argv)
        out[out.index("--router") + 1] = self.ns_proxy.endpoint
        return self.link.wrap(out)

    def closed(self) -> None:
        if self.ns_proxy is not None:
            self.ns_proxy.close()
        if self.link is not None:
            self.link.close()

    def started(self, services: dict[str, Service], db_url: str) -> None:
        self.services, self.db_url = services, db_url
        for role in {s.alive[0] for s in services.values() if s.alive}:
            self.bus.watch_alive(role, lambda ident, up, r=role: self._on_alive(r, ident, up))

    def step(self) -> None:
        if self.t0 is None:  # services still starting (UAVs load torch, the env waits for them)
            return
        now = self.elapsed()
        for i, f in enumerate(self.profile.faults):
            if self._state[i] == "pending" and now >= f.start_s:
                self._state[i] = "on"
                self._begin(i, f, now)
            if self._state[i] == "on" and now >= f.end_s:
                self._state[i] = "done"
                self._end(i, f)
        self._check_restarts(now)
        if now >= self._next_rules:
            self._next_rules = now + 1.0
            self._publish_rules()
        if now >= self._next_sample:
            self._next_sample = now + 1.0
            self._sample(now)

    def finished(self) -> None:
        now = self.elapsed() if self.t0 is not None else 0.0
        for i, f in enumerate(self.profile.faults):
            if self._state[i] == "on":  # the mission ended first: the fault ends with it
                self._end(i, f)
        self._sample(now)
        if self.proxy is not None:
            self.proxy.close()
        if self.bus is not None:
            self.bus.close()

    def elapsed(self) -> float:
        """Seconds since the mission's first tick (0 before it)."""
        return 0.0 if self.t0 is None else time.monotonic() - self.t0

    # ------------------------------------------------------------------ faults
    def _begin(self, i: int, f: Fault, now: float) -> None:
        from services.chaos.proxy import ProxyState

        record = {"kind": f.kind, "label": f.describe(), "start_s": round(now, 2),
                  "end_s": round(now + f.duration_s, 2)}
        self.faults.append(record)
        if f.kind == "link":
            self._version += 1
            self._next_rules = 0.0  # publish at once
        elif f.kind in ("proxy", "partition"):
            cut = f.cut or f.kind == "partition"
            self.proxy.set(ProxyState(delay_ms=f.delay_ms, jitter_ms=f.jitter_ms, blackhole=f.blackhole, cut=cut))
        elif f.kind == "kill":
            names = sorted(n for n, s in self.services.items()
                           if s.restartable and any(fnmatch.fnmatch(n, t) for t in f.targets))
            if not names:
                self.skipped.append(f"{f.describe()}: no service matches {list(f.targets)}")
                return
            count = max(1, round(f.share * len(names)))
            for name in sorted(self.rng.choice(names, size=count, replace=False).tolist()):
                self._kill(name, now)
        elif f.kind == "router_restart":
            self._kill("router", now)
        elif f.kind == "loss" and self.link is not None:
            self.link.set_loss(f.loss)

    def _end(self, i: int, f: Fault) -> None:
        from services.chaos.proxy import ProxyState

        if f.kind == "link":
            self._version += 1
            self._next_rules = 0.0
        elif f.kind == "loss" and self.link is not None:
            self.dropped += self.link.dropped()
            self.link.set_loss(0.0)
        elif f.kind in ("proxy", "partition"):
            active = [g for j, g in enumerate(self.profile.faults)
                      if self._state[j] == "on" and g.kind in ("proxy", "partition") and j != i]
            self.proxy.set(ProxyState() if not active else ProxyState(cut=True))

    def _kill(self, name: str, now: float) -> None:
        svc = self.services.get(name)
        if svc is None or svc.proc is None or svc.proc.poll() is not None:
            self.skipped.append(f"kill {name}: not running")
            return
        svc.proc.send_signal(signal.SIGKILL)
        # the router has no token of its own: it is back when the env's token is seen again through it
        self.restarts.append({"service": name, "kind": "router_restart" if name == "router" else "kill",
                              "at_s": round(now, 2), "back_s": None,
                              "watch": list(svc.alive) if svc.alive else ["env", "0"]})

    def _check_restarts(self, now: float) -> None:
        with self._lock:
            for r in self.restarts:
                if r["back_s"] is None:
                    seen = self._alive.get(tuple(r["watch"]), -1.0)
                    if seen > r["at_s"] + 0.05 and self._up(r["service"]):
                        r["back_s"] = round(seen - r["at_s"], 2)
                        r["start"] = "warm spare" if self.services[r["service"]].warm else "cold"

    def _up(self, name: str) -> bool:
        svc = self.services.get(name)
        return svc is not None and svc.proc is not None and svc.proc.poll() is None

    def _on_alive(self, role: str, ident: str, up: bool) -> None:
        if up:
            with self._lock:
                self._alive[(role, ident)] = self.elapsed()

    def _on_tick(self, key: str, msg: codec.Tick) -> None:
        with self._lock:
            if self.t0 is None:
                self.t0 = time.monotonic()
            self.ticks.append((round(self.elapsed(), 2), int(msg.tick)))

    def _publish_rules(self) -> None:
        rules = []
        for i, f in enumerate(self.profile.faults):
            if f.kind == "link" and self._state[i] == "on":
                rules += [codec.LinkRules.Rule(role=role, pattern=f.pattern, drop=f.drop, delay_ms=f.delay_ms,
                                               jitter_ms=f.jitter_ms, stall=f.stall, cut=f.cut)
                          for role in f.roles]
        with contextlib.suppress(Exception):  # the router may be down right now (a router_restart fault)
            self.bus.publish(self.bus.keys.chaos_links, codec.LinkRules(version=self._version + 1, rules=rules),
                             drop_when_congested=True)

    def _sample(self, now: float) -> None:
        """Survivors, sightings and cells in the database file (read-only; WAL lets a reader in beside the
        writer), so the counts survive a database restart and need no bus or REST."""
        if self.db_file is None or not self.db_file.exists():
            return
        try:
            with sqlite3.connect(f"file:{self.db_file}?mode=ro", uri=True, timeout=0.2) as conn:
                counts = [conn.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0]
                          for t in ("survivors", "sightings", "cells")]
        except sqlite3.Error:
            return  # not migrated yet, or locked this instant: no sample this second
        self.samples.append({"t": round(now, 2), "survivors": counts[0], "sightings": counts[1], "cells": counts[2]})

    # ------------------------------------------------------------------ results
    def ticks_in(self, start_s: float, end_s: float) -> int:
        """World ticks seen on the bus between two times of the run (how far the swarm flew then)."""
        with self._lock:
            inside = [tick for t, tick in self.ticks if start_s <= t <= end_s]
        return (max(inside) - min(inside)) if len(inside) > 1 else 0

    def record(self) -> dict[str, Any]:
        return {"faults": self.faults, "samples": self.samples, "skipped": self.skipped,
                "restarts": [{k: v for k, v in r.items() if k != "watch"} for r in self.restarts],
                "proxy": self.proxy.stats() if self.proxy is not None else {},
                "netns": {"used": self.link is not None, "packets_dropped": self.dropped}}
