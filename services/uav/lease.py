"""UAV id leasing over the bus: ``dreus uav --ids auto --block B`` claims a free block of UAV ids.

Replicas that no one numbers (``docker compose up --scale uav=N``, a supervisor starting N copies of one
command) must still fly every UAV once and no UAV twice. The swarm's ids are cut into blocks of ``B``
(``0..B-1``, ``B..2B-1``, ..., the last one shorter). A process claims a block with a liveliness token

    dreus/{m}/alive/uavlease/b{first}-{stamp}-{nonce}

(``stamp``: the claim's wall-clock time in ns; ``nonce``: random hex, for ties). The block's holder is
its oldest live claim, in (stamp, nonce) order. A claim is kept only if, after a settle time longer than
the bus takes to carry a token (milliseconds through the router), it is still the oldest: so two
processes that claim the same block at once agree on one holder, and a later claim on a held block
loses. A free block is one with no live claim; the token of a process that dies disappears with its
session (at once on a clean exit, within the router's transport lease after a kill), which frees the
block for a restarted replica or a spare. A process that finds no free block stands by as a spare and
takes the first block that frees up. After a partition heals, two holders can see each other: the one
whose claim is younger gives the block up (``lost`` is set), and its process exits so that it is
restarted and claims afresh.
"""

from __future__ import annotations

import contextlib
import logging
import random
import secrets
import threading
import time
from collections.abc import Callable

from services.common.bus import Bus
from services.common.config import ConfigError
from services.common.logs import event

ROLE = "uavlease"


def blocks_of(uavs: int, block: int) -> list[tuple[int, ...]]:
    """The swarm's ids ``0..uavs-1`` cut into consecutive blocks of ``block`` (the last one shorter)."""
    if uavs < 1:
        raise ConfigError(f"uavs: {uavs} (at least 1)")
    if block < 1:
        raise ConfigError(f"block: {block} (at least 1 UAV a process)")
    return [tuple(range(first, min(first + block, uavs))) for first in range(0, uavs, block)]


def parse_claim(ident: str) -> tuple[int, int, str] | None:
    """``b{first}-{stamp}-{nonce}`` -> (first, stamp, nonce); None for anything else."""
    head, _, rest = ident.partition("-")
    stamp, _, nonce = rest.partition("-")
    if not (head[:1] == "b" and head[1:].isdigit() and stamp.isdigit() and nonce):
        return None
    return int(head[1:]), int(stamp), nonce


class BlockLease:
    """One process's claim on a block of UAV ids, made and watched on ``bus``."""

    def __init__(self, bus: Bus, uavs: int, block: int, settle_s: float = 1.0, watch_s: float = 2.0) -> None:
        self.bus, self.blocks = bus, blocks_of(uavs, block)
        self.settle_s, self.watch_s = settle_s, watch_s
        self.nonce = secrets.token_hex(6)
        self.held: tuple[int, ...] | None = None
        self.lost = threading.Event()
        self._token = None
        self._claim: tuple[int, str] | None = None
        self._rng = random.Random(self.nonce)

    def holders(self) -> dict[int, tuple[int, str]]:
        """First id of each claimed block -> its oldest live claim (stamp, nonce)."""
        out: dict[int, tuple[int, str]] = {}
        for ident in self.bus.alive(ROLE):
            claim = parse_claim(ident)
            if claim is not None:
                first, stamp, nonce = claim
                out[first] = min(out.get(first, (stamp, nonce)), (stamp, nonce))
        return out

    def acquire(self, stop: threading.Event, on_standby: Callable[[], None] | None = None) -> tuple[int, ...] | None:
        """Claim a free block (waiting as a spare while none is); its ids, or None when ``stop`` is set first.
        ``on_standby()`` is called once when this process starts waiting as a spare."""
        spare = False
        while not stop.is_set():
            held = self.holders()
            free = [b for b in self.blocks if b[0] not in held]
            if not free:
                if not spare:
                    spare = True
                    event(self.bus.log, "standing by: every block of UAV ids is held", blocks=len(self.blocks))
                    if on_standby is not None:
                        on_standby()
                stop.wait(0.5)
                continue
            block = self._rng.choice(free)  # concurrent starters rarely pick the same block
            claim = (time.time_ns(), self.nonce)
            token = self.bus.session.liveliness().declare_token(
                self.bus.keys.alive(ROLE, f"b{block[0]}-{claim[0]}-{claim[1]}"))
            if stop.wait(self.settle_s):
                token.undeclare()
                return None
            if self.holders().get(block[0]) == claim:
                self._token, self._claim, self.held = token, claim, block
                event(self.bus.log, "UAV ids leased", ids=f"{block[0]}-{block[-1]}", spare_before=spare)
                threading.Thread(target=self._watch, args=(stop,), daemon=True, name="uav-lease").start()
                return block
            token.undeclare()
            stop.wait(self._rng.uniform(0.0, self.settle_s / 2))
        return None

    def _watch(self, stop: threading.Event) -> None:
        """Give the block up if an older claim on it appears (a partition has healed)."""
        while not stop.wait(self.watch_s):
            try:
                holder = self.holders().get(self.held[0])
            except Exception:  # noqa: BLE001 - no router right now: ask again next time
                continue
            if holder is not None and holder != self._claim:
                event(self.bus.log, "UAV ids lost to an older claim", level=logging.WARNING,
                      ids=f"{self.held[0]}-{self.held[-1]}")
                self.release()
                self.lost.set()
                return

    def release(self) -> None:
        """Hand the block back now (it is also handed back when the session closes or the process dies)."""
        token, self._token = self._token, None
        if token is not None:
            with contextlib.suppress(Exception):  # already gone with the session
                token.undeclare()
