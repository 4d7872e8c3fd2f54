"""Per-episode metrics of a batch of worlds, accumulated step by step with O(UAVs) work."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

COLLISION_KINDS = ("none", "boundary", "building", "debris", "uav", "debris_strike")


def count_by_env(env_of: np.ndarray, n_envs: int, weights: np.ndarray | None = None) -> np.ndarray:
    """How many (or how much, with weights) of some items fall in each world of the batch."""
    return np.bincount(env_of, weights=weights, minlength=n_envs)


@dataclass
class EpisodeStats:
    """Running totals of one episode of each world. ``summary(e)`` gives world e's metrics."""

    n_free: np.ndarray  # free ground cells, per world
    n_survivors: int  # per world
    n_buildings: np.ndarray  # per world
    agent_env: np.ndarray  # world of each UAV
    reward: np.ndarray  # per UAV
    unique_cells: np.ndarray  # distinct ground cells each UAV has flown over
    collisions: np.ndarray  # (E, kinds)
    covered: np.ndarray  # per world, and so on
    found: np.ndarray
    detections: np.ndarray
    missed_in_view: np.ndarray
    assessed: np.ndarray
    steps: int = 0
    distances: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (world, distance)

    @classmethod
    def start(cls, agent_env: np.ndarray, n_free: np.ndarray, n_survivors: int,
              n_buildings: np.ndarray) -> EpisodeStats:
        E = len(n_free)
        zeros = [np.zeros(E, dtype=np.int64) for _ in range(5)]
        return cls(n_free, n_survivors, n_buildings, agent_env, np.zeros(len(agent_env)),
                   np.zeros(len(agent_env), dtype=np.int64), np.zeros((E, len(COLLISION_KINDS)), np.int64),
                   *zeros)

    @property
    def n_envs(self) -> int:
        return len(self.n_free)

    def add_step(self, rewards: np.ndarray, kind: np.ndarray, strikes: np.ndarray, survivor_env: np.ndarray,
                 detections: dict, assessed_env: np.ndarray) -> None:
        E, K = self.n_envs, len(COLLISION_KINDS)
        self.steps += 1
        self.reward += rewards
        codes = self.agent_env * K + kind
        self.collisions += np.bincount(codes, minlength=E * K).reshape(E, K)
        self.collisions[:, -1] += count_by_env(self.agent_env, E, strikes).astype(np.int64)
        sid = detections["survivor"]
        env = survivor_env[sid]
        self.found += count_by_env(env[detections["first"]], E)
        self.detections += count_by_env(env, E)
        self.missed_in_view += count_by_env(survivor_env[detections["missed"]], E)
        self.assessed += count_by_env(assessed_env, E)
        if len(sid):
            paid = detections["paid"]
            self.distances.append((env[paid], detections["distance"][paid]))

    def summary(self, env: int = 0, full: bool = False) -> dict:
        """World ``env``'s metrics as plain Python values; ``full`` adds per-UAV lists and distances."""
        mine = self.agent_env == env
        reward, unique = self.reward[mine], self.unique_cells[mine]
        out = {
            "steps": self.steps,
            "coverage_pct": 100.0 * self.covered[env] / max(int(self.n_free[env]), 1),
            "survivors_found_pct": 100.0 * self.found[env] / max(self.n_survivors, 1),
            "survivors_found": int(self.found[env]),
            "collisions": int(self.collisions[env, 1:].sum()),
            "reward": float(reward.sum()),
            "buildings_assessed": int(self.assessed[env]),
        }
        if full:
            dist = [d[e == env] for e, d in self.distances]
            dist = np.concatenate(dist) if dist else np.zeros(0)
            out.update({
                "collisions_by_kind": dict(zip(COLLISION_KINDS[1:], self.collisions[env, 1:].tolist(),
                                               strict=True)),
                "detections": int(self.detections[env]),
                "detection_failures": int(self.missed_in_view[env]),
                "detection_distance_mean": float(dist.mean()) if dist.size else float("nan"),
                "detection_distances": dist.round(3).tolist(),
                "reward_per_uav_mean": float(reward.mean()),
                "unique_cells_per_uav": unique.tolist(),
                "unique_cells_per_uav_mean": float(unique.mean()),
            })
        return out
