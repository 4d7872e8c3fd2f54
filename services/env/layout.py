"""Seeded generation of a world's static layout: damaged buildings, and where UAVs and debris start.

Runs once per reset, so clarity wins over vectorisation here (a loop over a few hundred
buildings costs about a millisecond).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.env.config import WorldConfig

SEVERITIES = ("minor", "moderate", "severe")


@dataclass(frozen=True)
class Buildings:
    """Towers on rectangles of ground cells. Tower i occupies levels 1..height[i] over its cells."""

    x0: np.ndarray
    y0: np.ndarray
    width: np.ndarray
    depth: np.ndarray
    height: np.ndarray
    severity: np.ndarray  # 0 minor, 1 moderate, 2 severe
    id_map: np.ndarray  # (X, Y) int32, building id or -1
    height_map: np.ndarray  # (X, Y) int16, 0 where no building

    def __len__(self) -> int:
        return len(self.x0)


def place_buildings(cfg: WorldConfig, rng: np.random.Generator) -> Buildings:
    """Place up to ``cfg.buildings`` non-touching towers (a one-cell street around each).

    Rejection sampling with a bounded number of tries: a crowded grid gets fewer buildings rather
    than an endless loop; the real count is ``len(result)``.
    """
    X, Y, Z = cfg.size_x, cfg.size_y, cfg.size_z
    id_map = np.full((X, Y), -1, dtype=np.int32)
    reserved = np.zeros((X, Y), dtype=bool)  # building cells plus their street margin
    tries = 20 * cfg.buildings  # candidates are drawn up front; the loop only checks overlaps
    w = rng.integers(1, min(cfg.building_max_side, X) + 1, tries)
    d = rng.integers(1, min(cfg.building_max_side, Y) + 1, tries)
    x0 = (rng.random(tries) * (X - w + 1)).astype(np.int64)
    y0 = (rng.random(tries) * (Y - d + 1)).astype(np.int64)
    # a tall share reaches the top flight level; the rest are uniform below it (all uniform in 1..Z-1
    # when tall_share is 0, as before the share existed)
    height = np.where(rng.random(tries) < cfg.tall_share, Z - 1,
                      rng.integers(1, max(Z - 1, 2) if cfg.tall_share > 0 else Z, tries))
    severity = rng.choice(3, size=tries, p=cfg.severity_probs)
    rows: list[tuple[int, int, int, int, int, int]] = []
    for i in range(tries):
        if len(rows) == cfg.buildings:
            break
        margin = (slice(max(x0[i] - 1, 0), x0[i] + w[i] + 1), slice(max(y0[i] - 1, 0), y0[i] + d[i] + 1))
        if reserved[margin].any():
            continue
        reserved[margin] = True
        id_map[x0[i]:x0[i] + w[i], y0[i]:y0[i] + d[i]] = len(rows)
        rows.append((x0[i], y0[i], w[i], d[i], height[i], severity[i]))
    cols = np.array(rows, dtype=np.int64).reshape(-1, 6).T
    height_map = np.zeros((X, Y), dtype=np.int16)
    if rows:
        height_map[id_map >= 0] = cols[4][id_map[id_map >= 0]]
    return Buildings(*cols[:4], cols[4], cols[5], id_map, height_map)


def free_air_cells(cfg: WorldConfig, height_map: np.ndarray) -> np.ndarray:
    """All (x, y, z) air cells (z >= 1) not inside a building, as an (N, 3) array."""
    x, y, z = np.meshgrid(np.arange(cfg.size_x), np.arange(cfg.size_y), np.arange(1, cfg.size_z),
                          indexing="ij")
    free = z > height_map[:, :, None]
    return np.stack([x[free], y[free], z[free]], axis=1)


def _random_free_cells(cfg: WorldConfig, height_map: np.ndarray, n: int, rng: np.random.Generator
                       ) -> np.ndarray:
    """``n`` distinct uniformly random free air cells, by rejection (cheap on a mostly free volume)."""
    found = np.zeros((0, 3), dtype=np.intp)
    while len(found) < n:
        xyz = np.stack([rng.integers(0, cfg.size_x, 2 * n + 16), rng.integers(0, cfg.size_y, 2 * n + 16),
                        rng.integers(1, cfg.size_z, 2 * n + 16)], axis=1)
        xyz = np.concatenate([found, xyz[xyz[:, 2] > height_map[xyz[:, 0], xyz[:, 1]]]])
        _, first = np.unique(xyz @ np.array([cfg.size_y * cfg.size_z, cfg.size_z, 1]), return_index=True)
        found = xyz[np.sort(first)]
    return found[:n]


def spawn_positions(cfg: WorldConfig, height_map: np.ndarray, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Distinct start cells for the UAVs, and start cells for the debris (never on a UAV).

    ``random``: anywhere in free air. ``base``: the UAVs start packed around the ground station in
    the (0, 0) corner, nearest cells first, as a swarm launched from one place would.
    """
    if cfg.spawn == "base":
        cells = free_air_cells(cfg, height_map)
        order = np.lexsort((cells[:, 2], cells[:, 0] ** 2 + cells[:, 1] ** 2))
        uavs = cells[order[:cfg.uavs]]
        rest = cells[order[cfg.uavs:]]
        debris = rest[rng.integers(0, len(rest), size=cfg.debris)]
    else:
        cells = _random_free_cells(cfg, height_map, cfg.uavs + cfg.debris, rng)
        uavs, debris = cells[:cfg.uavs], cells[cfg.uavs:]
    return uavs.astype(np.intp), debris.astype(np.intp)
