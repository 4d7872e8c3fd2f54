"""Per-episode metrics of a world, accumulated step by step with O(UAVs) work."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

COLLISION_KINDS = ("none", "boundary", "building", "debris", "uav", "debris_strike")


@dataclass
class EpisodeStats:
    """Running totals of one episode. ``summary()`` turns them into the reported metrics."""

    n_free: int
    n_survivors: int
    n_buildings: int
    reward: np.ndarray  # per UAV
    unique_cells: np.ndarray  # distinct ground cells each UAV has flown over
    collisions: np.ndarray  # per collision kind
    steps: int = 0
    covered: int = 0
    found: int = 0
    detections: int = 0
    missed_in_view: int = 0
    assessed: int = 0
    distances: list[np.ndarray] = field(default_factory=list)

    @classmethod
    def start(cls, n_uavs: int, n_free: int, n_survivors: int, n_buildings: int) -> EpisodeStats:
        return cls(n_free, n_survivors, n_buildings, np.zeros(n_uavs), np.zeros(n_uavs, dtype=np.int64),
                   np.zeros(len(COLLISION_KINDS), dtype=np.int64))

    def add_step(self, rewards: np.ndarray, kind: np.ndarray, strikes: np.ndarray, detections: dict,
                 n_assessed: int) -> None:
        self.steps += 1
        self.reward += rewards
        self.collisions[:-1] += np.bincount(kind, minlength=len(COLLISION_KINDS) - 1)
        self.collisions[-1] += int(strikes.sum())
        self.found += int(detections["first"].sum())
        self.detections += len(detections["survivor"])
        self.missed_in_view += detections["missed"]
        self.assessed += n_assessed
        if len(detections["distance"]):
            self.distances.append(detections["distance"][detections["paid"]])

    def summary(self, full: bool = False) -> dict:
        """Metrics as plain Python values; ``full`` adds per-UAV arrays and detection distances."""
        n_coll = int(self.collisions[1:].sum())
        out = {
            "steps": self.steps,
            "coverage_pct": 100.0 * self.covered / max(self.n_free, 1),
            "survivors_found_pct": 100.0 * self.found / max(self.n_survivors, 1),
            "survivors_found": self.found,
            "collisions": n_coll,
            "reward": float(self.reward.sum()),
            "buildings_assessed": self.assessed,
        }
        if full:
            dist = np.concatenate(self.distances) if self.distances else np.zeros(0)
            out.update({
                "collisions_by_kind": dict(zip(COLLISION_KINDS[1:], self.collisions[1:].tolist(),
                                               strict=True)),
                "detections": self.detections,
                "detection_failures": self.missed_in_view,
                "detection_distance_mean": float(dist.mean()) if dist.size else float("nan"),
                "detection_distances": dist.round(3).tolist(),
                "reward_per_uav_mean": float(self.reward.mean()),
                "unique_cells_per_uav": self.unique_cells.tolist(),
                "unique_cells_per_uav_mean": float(self.unique_cells.mean()),
            })
        return out
