"""One world of a batch, seen as a lone world (for the renderer, tests and reports)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from services.env.world import World


class WorldView:
    """One world of a batch, seen as a lone world: local UAVs, debris, survivors and buildings."""

    def __init__(self, world: World, e: int) -> None:
        self.world, self.e = world, e
        self.cfg, self.radius_by_z, self.n_agents = world.cfg, world.radius_by_z, world.uavs_per_env
        self.buildings = world.env_buildings[e]
        self._agents = slice(e * world.uavs_per_env, (e + 1) * world.uavs_per_env)

    @property
    def t(self) -> int:
        return self.world.t

    @property
    def pos(self) -> np.ndarray:
        return self.world.pos[self._agents]

    @property
    def debris_positions(self) -> np.ndarray:
        w = self.world
        v = w._debris_v[w._debris_env == self.e] - self.e * w.geo.vol_size
        return np.stack(np.unravel_index(v, w.geo.vol_shape), axis=1) - w.geo.vol_pad

    @property
    def survivor_cells(self) -> np.ndarray:
        return self.world.mobility.cells[self.world.survivor_env == self.e].copy()

    @property
    def survivor_positions(self) -> np.ndarray:
        """(S, 2) float64 continuous survivor positions in cells (a copy), for the camera renderer."""
        return self.world.mobility.pos[self.world.survivor_env == self.e].astype(np.float64, copy=False)

    @property
    def detected(self) -> np.ndarray:
        return self.world.detected[self.world.survivor_env == self.e]

    @property
    def assessed(self) -> np.ndarray:
        return self.world.assessed[self.world.building_env == self.e]

    def reward_map(self) -> np.ndarray:
        return self.world.reward_map(self.e)

    def covered_map(self) -> np.ndarray:
        return self.world.covered_map(self.e)

    def metrics(self) -> dict:
        return self.world.metrics(self.e)
