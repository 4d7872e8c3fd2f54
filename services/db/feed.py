"""``dreus db feed``: a seeded synthetic sighting source, through an outbox, for load and fault tests.

Seeded people (``services.env.sim_sightings.Identities``) stand on a grid and walk slowly; each
sighting is one of them seen by a random UAV, made like the env's simulated perception: a noisy
position, a noisy version of the person's face encoding, emotion scores around their own mood, and
for a share of sightings no face. Everything follows ``seed``.

It is what the database benchmark drives at a fixed rate, and what the durability test keeps
sending while it SIGKILLs the database: every sighting goes through a durable outbox and is resent
until acked, so ``sent == acked`` at the end whatever happened in between. ``--truth`` writes
``write_id,survivor`` lines (ground truth, for scoring identification; never sent on the bus).
"""

from __future__ import annotations

import argparse
import functools
import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common import codec
from services.common.bus import Bus, BusConfig
from services.common.config import ConfigError, add_field_option, check, config_from_args, setting
from services.common.keys import check_name
from services.common.outbox import Outbox
from services.common.process import shutdown_event
from services.env.sim_sightings import Identities


@dataclass(frozen=True)
class FeedConfig:
    count: int = setting(1000, 1, 10**9, doc="sightings to send")
    rate: float = setting(1000.0, 0.0, 1e7, doc="sightings per second (0: as fast as possible)")
    survivors: int = setting(100, 1, 10**6)
    scenario: str = "small"  # the mission's preset, as for ``db serve``: its grid and its swarm
    uavs: int = setting(0, 0, 100_000, doc="UAV ids drawn from 0..uavs-1 (0: the scenario's swarm)")
    size: int = setting(0, 0, 100_000, doc="people stand in the size x size corner (0: the scenario's grid)")
    face_share: float = setting(0.8, 0.0, 1.0, doc="share of sightings with a face")
    seed: int = setting(0, 0, 2**32 - 1, doc="the people (faces, moods, places); the stream also uses ident")
    t0: float = setting(0.0, 0.0, 1e9, doc="world time of the first sighting (s)")
    ident: str = "0"  # sends on dreus/{m}/sightings/feed/{ident}
    outbox: str = ""
    truth: str = ""
    chunk: int = setting(200, 1, 100_000, doc="sightings per outbox transaction")
    wait_acks_s: float = setting(30.0, 0.0, 86_400.0, doc="wait this long for the last acks")
    retry_s: float = setting(2.0, 0.01, 3600.0, doc="first resend of an unacked sighting after this")

    def __post_init__(self) -> None:
        check(self)
        check_name("ident", self.ident)
        from services.env.config import load_scenario

        world = load_scenario(self.scenario)
        edge = min(world.size_x, world.size_y)
        if self.size > edge or (0 < self.size < 4):
            raise ConfigError(f"size: {self.size} does not fit the {world.size_x} x {world.size_y} grid of "
                              f"{world.name} (4..{edge}, or 0 for all of it)")
        if self.uavs > world.uavs:
            raise ConfigError(f"uavs: {self.uavs} is more than the {world.uavs} UAVs of {world.name}")
        object.__setattr__(self, "size", self.size or edge)
        object.__setattr__(self, "uavs", self.uavs or world.uavs)
        if not self.outbox:
            raise ConfigError("outbox: a feed needs an outbox file (--outbox)")


def run(bus: Bus, cfg: FeedConfig, stop: threading.Event) -> dict:
    """Send ``cfg.count`` sightings at ``cfg.rate`` through the outbox; wait for their acks."""
    people = Identities(cfg.survivors, cfg.size, cfg.seed)  # the same people for every sender of one seed
    rng = np.random.default_rng([cfg.seed, *cfg.ident.encode()])  # each sender sees them its own way
    key = bus.keys.sightings("feed", cfg.ident)
    truth = open(cfg.truth, "a") if cfg.truth else None  # noqa: SIM115 - closed below
    outbox = Outbox(cfg.outbox, bus.outbox_sender(codec.Sighting), jitter_seed=cfg.seed, base_delay=cfg.retry_s,
                    max_delay=max(10.0, cfg.retry_s))
    bus.subscribe(bus.keys.acks("feed", cfg.ident), codec.Ack, lambda k, msg: outbox.ack(msg.write_ids))
    dt = 1.0 / cfg.rate if cfg.rate > 0 else 1e-3
    start, sent = time.monotonic(), 0
    try:
        while sent < cfg.count and not stop.is_set():
            n = min(cfg.chunk, cfg.count - sent)
            idx = np.arange(sent, sent + n)
            who = rng.integers(0, cfg.survivors, n)
            batch = people.sightings(who, people.walk(who, rng), cfg.t0 + idx * dt, rng.integers(0, cfg.uavs, n),
                                     rng.random(n) < cfg.face_share, rng, tick=int(cfg.t0 + sent * dt))
            outbox.put_many((g.write_id, key, codec.encode(g)) for g in batch)
            if truth is not None:
                truth.write("".join(f"{g.write_id},{w}\n" for g, w in zip(batch, who, strict=True)))
                truth.flush()
            sent += n
            outbox.pump()
            if cfg.rate > 0:  # pace: never ahead of the schedule
                ahead = start + sent / cfg.rate - time.monotonic()
                if ahead > 0:
                    stop.wait(ahead)
        send_s = time.monotonic() - start
        end = time.monotonic() + cfg.wait_acks_s
        while outbox.pending() and time.monotonic() < end and not stop.is_set():
            outbox.pump()
            time.sleep(0.05)
        stats = outbox.stats()
        return {"sent": sent, "pending": stats["pending"], "acked": stats["acked"], "resent": stats["resent"],
                "send_s": round(send_s, 3), "total_s": round(time.monotonic() - start, 3),
                "rate": round(sent / send_s, 1) if send_s > 0 else None}
    finally:
        outbox.close()
        if truth is not None:
            truth.close()


def main(bus_cfg: BusConfig, cfg: FeedConfig) -> int:
    stop = shutdown_event()
    with Bus(bus_cfg, "feed", cfg.ident) as bus:
        result = run(bus, cfg, stop)
    print(json.dumps(result), flush=True)
    return 0 if result["pending"] == 0 else 1


def add_cli(dsub: argparse._SubParsersAction) -> None:
    f = dsub.add_parser("feed", help="send seeded synthetic sightings through an outbox (load and fault tests)")
    BusConfig.add_arguments(f)
    option = functools.partial(add_field_option, f, FeedConfig)
    for name in ("count", "rate"):
        option(name)
    option("survivors", help="distinct people the sightings show")
    option("scenario", help="the mission's preset (as for db serve): grid and swarm")
    for name in ("uavs", "size", "face_share", "seed"):
        option(name)
    option("t0", metavar="S")
    option("ident", "--id", help="this sender's id (its key and acks)")
    option("outbox", metavar="FILE", required=True, help="the durable outbox (SQLite) of unacked sightings")
    option("truth", metavar="CSV", help="append write_id,survivor lines (ground truth)")
    option("chunk")
    option("wait_acks_s", "--wait-acks", metavar="S")
    option("retry_s", "--retry", metavar="S")
    f.set_defaults(func=lambda a: main(BusConfig.from_args(a),
                                       config_from_args(FeedConfig, a, outbox=str(Path(a.outbox)))))
