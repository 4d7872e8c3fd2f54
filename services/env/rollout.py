"""One evaluation episode, the loop that evaluation, experiments and recordings share.

``rollout`` resets the world and the policy with the same seed (so two policies rolled out with
one seed search identical worlds), steps until the episode ends, and returns the world's full
metrics. What each caller wants to see along the way (a step trace, rendered frames) comes from
a per-step hook rather than from another copy of the loop. The trainer's loop is not this one:
it also stores transitions and trains, and its policy is the learner itself.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from services.env.world import World


class Acting(Protocol):
    def reset(self, seed: int | None = None) -> None: ...
    def act(self, obs: np.ndarray) -> np.ndarray: ...


#: called after ``reset`` (``info`` None) and after every step (the step's ``info``)
Hook = Callable[[World, dict | None], None]


def rollout(world: World, policy: Acting, seed: int, hook: Hook | None = None, steps: int | None = None) -> dict:
    """One episode from ``reset(seed)``, to its end or for at most ``steps`` steps; the world's full
    metrics plus ``seed`` and the agent-steps/s achieved (hook time included: a recording's rate is
    that of recording)."""
    obs, _ = world.reset(seed)
    policy.reset(seed)
    if hook is not None:
        hook(world, None)
    t0, done, t = time.perf_counter(), False, 0
    while not done:
        obs, _, terminated, truncated, info = world.step(policy.act(obs))
        t += 1
        done = bool(np.all(np.logical_or(terminated, truncated))) or (steps is not None and t >= steps)
        if hook is not None:
            hook(world, info)
    metrics = world.metrics()
    metrics["seed"] = seed
    metrics["agent_steps_per_s"] = world.n_agents * metrics["steps"] / max(time.perf_counter() - t0, 1e-9)
    return metrics


class StepTrace:
    """Step-by-step progress of one episode of world 0: survivors found, detections, coverage."""

    def __init__(self) -> None:
        self.found: list[int] = []
        self.detections: list[int] = []
        self.coverage: list[float] = []

    def add(self, world: World) -> None:
        stats = world.stats
        self.found.append(int(stats.found[0]))
        self.detections.append(int(stats.detections[0]))
        self.coverage.append(100.0 * float(world.covered_map(0).sum()) / max(int(stats.n_free[0]), 1))

    @property
    def detections_per_step(self) -> list[int]:
        return [b - a for a, b in zip([0, *self.detections[:-1]], self.detections, strict=True)]

    def to_json(self, episode: int) -> dict:
        return {"episode": episode, "found": self.found, "detections_per_step": self.detections_per_step,
                "coverage_pct": [round(c, 3) for c in self.coverage]}
