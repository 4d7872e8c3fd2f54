"""The database's bus edge: which decodable messages make sense for the mission it serves.

The codec already refuses what cannot be a message of its kind (a missing status, a non-finite
reward). What it cannot know is the mission: its grid, its swarm and its clock. Without this check a
sighting at x = 1e300 became a survivor far outside the grid, a ``Tick`` of another mission moved
this one's clock, and one ``CoveredCells`` of episode 2^32 - 1 emptied the coverage map.

:func:`problem` is pure: a write and the mission's :class:`Clock` in, a short reason out (``None``:
admitted). Each reason starts with a stable tag (``outside_grid``, ``ahead_of_clock``, ...) by
which refusals are counted. The ingester dead-letters what is refused, with the reason, and acks
it, so its sender stops resending. Before the clock is known (a fresh database, perhaps started
after the mission) only absolute bounds apply, so the first write or ``Tick`` sets it.

Ahead of the clock is two cases. A little ahead (more than ``EPISODE_WINDOW`` episodes, but less
than ``FAR_EPISODES``) happens after an outage: the database missed the Ticks while the writes
waited in their outboxes, and the resends may arrive before the next Tick. Such a write is only
*deferred* (``DEFERRABLE``): not acked, so its sender resends it and it is taken once the clock
has caught up; nothing real is lost. Far ahead is nonsense and refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from services.common import codec

#: where a write's clock may lead the mission's (a whole episode, for queues and a restarted env)
EPISODE_WINDOW = 2
#: ahead of the clock by more than this many episodes is nonsense, not an outage: refused
FAR_EPISODES = 100
#: reasons that mean "not yet": the write is held back unacked (its outbox resends it), never refused
DEFERRABLE = ("ahead_of_clock",)
#: no tick or world time is ever this large (570 million years of 2 s steps; 30,000 years): refused
#: even before the clock is known
MAX_TICK = 2**53
MAX_TIME_S = 1e12


@dataclass(frozen=True)
class Limits:
    """What the scenario bounds: the grid, the swarm, an episode's length and the step's seconds."""

    size_x: int
    size_y: int
    size_z: int
    uavs: int
    max_steps: int
    step_s: float

    @classmethod
    def of(cls, world: Any) -> Limits:
        return cls(world.size_x, world.size_y, world.size_z, world.uavs, world.max_steps, world.step_s)

    @property
    def tick_slack(self) -> int:
        return EPISODE_WINDOW * self.max_steps

    @property
    def time_slack_s(self) -> float:
        return self.tick_slack * self.step_s


@dataclass
class Clock:
    """The mission's clock as the database knows it: the newest tick, episode and world time seen
    (in ``Tick`` messages and applied writes). ``known`` is False until one of them arrives."""

    tick: int = 0
    episode: int = 0
    time_s: float = 0.0
    known: bool = False

    def advance(self, tick: int, episode: int, time_s: float) -> None:
        self.tick, self.episode = max(self.tick, tick), max(self.episode, episode)
        self.time_s, self.known = max(self.time_s, time_s), True


def _ahead(lim: Limits, clock: Clock, tick: int, episode: int | None = None, time_s: float | None = None) -> str | None:
    if tick > MAX_TICK:
        return f"bad_tick: tick {tick} is past {MAX_TICK}"
    if time_s is not None and time_s > MAX_TIME_S:
        return f"bad_time: time {time_s:g} s is past {MAX_TIME_S:g} s"
    if not clock.known:
        return None
    far = FAR_EPISODES / EPISODE_WINDOW  # the far bounds, as multiples of the window's
    for what, value, now, slack in (("tick", tick, clock.tick, lim.tick_slack),
                                    ("episode", episode, clock.episode, EPISODE_WINDOW),
                                    ("time", time_s, clock.time_s, lim.time_slack_s)):
        if value is None or value <= now + slack:
            continue
        tag = "far_ahead_of_clock" if value > now + far * slack else "ahead_of_clock"
        return f"{tag}: {what} {value:g} is more than {slack:g} past the mission's {now:g}"
    return None


def _uav(lim: Limits, uav_id: int) -> str | None:
    return None if uav_id < lim.uavs else f"unknown_uav: uav {uav_id} (the swarm has {lim.uavs})"


def problem(kind: str, msg: Any, lim: Limits, clock: Clock) -> str | None:
    """Why the mission cannot take ``msg`` (a write of ``kind``), or None."""
    if kind == "sighting":
        if not (math.isfinite(msg.time_s) and msg.time_s >= 0):
            return f"bad_time: time {msg.time_s} s"
        if not (0 <= msg.x <= lim.size_x and 0 <= msg.y <= lim.size_y):  # NaN fails both
            return f"outside_grid: ({msg.x:g}, {msg.y:g}) is not on the {lim.size_x} x {lim.size_y} grid"
        return _uav(lim, msg.uav_id) or _ahead(lim, clock, msg.tick, time_s=msg.time_s)
    if kind == "cells":
        n = lim.size_x * lim.size_y
        if any(c >= n for c in msg.cells):
            return f"outside_grid: a cell index of {max(msg.cells)} on a grid of {n} cells"
        return _ahead(lim, clock, msg.tick, msg.episode)
    if kind == "damage":
        if msg.severity not in (codec.DamageAssessment.MINOR, codec.DamageAssessment.MODERATE,
                                codec.DamageAssessment.SEVERE):
            return f"bad_severity: {msg.severity} is not minor (1), moderate (2) or severe (3)"
        if not (0 <= msg.x < lim.size_x and 0 <= msg.y < lim.size_y):
            return f"outside_grid: building at ({msg.x}, {msg.y})"
        return _uav(lim, msg.uav_id) or _ahead(lim, clock, msg.tick)
    if kind == "state":
        if not (0 <= msg.x < lim.size_x and 0 <= msg.y < lim.size_y and 0 <= msg.z < lim.size_z):
            return f"outside_grid: uav at ({msg.x}, {msg.y}, {msg.z})"
        return _uav(lim, msg.uav_id) or _ahead(lim, clock, msg.tick, msg.episode)
    raise ValueError(f"unknown write kind {kind!r}")


def tick_problem(msg: Any, mission: str, lim: Limits, clock: Clock) -> str | None:
    """Why a ``Tick`` cannot move this mission's clock: another mission's, or a leap past it."""
    if msg.mission != mission:
        return f"other_mission: a tick of {msg.mission!r}, not {mission!r}"
    reason = _ahead(lim, clock, msg.tick, msg.episode, msg.world_time_s)
    # the env's Ticks are the clock: after an outage they are ahead of what the database last saw,
    # and they are how it catches up; only nonsense (far ahead, absurd) is refused
    return None if reason and tag(reason) in DEFERRABLE else reason


def tag(reason: str) -> str:
    """The counter name of a reason (its tag before the colon)."""
    return reason.split(":", 1)[0]
