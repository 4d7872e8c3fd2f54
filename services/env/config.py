"""The world's configuration and the scenario presets in ``deploy/scenarios/``.

A scenario file is a flat YAML mapping of :class:`WorldConfig` field names to values; a preset is
loaded by name (``tiny``, ``small``, ``paper``) or by path, then individual fields can be
overridden (``uavs=50``). Sizes the paper leaves open are the project's choices, documented on
each field.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.common.config import ConfigError, check, from_mapping, preset_path, read_yaml, setting

DISASTERS = ("typhoon", "earthquake", "winter_storm", "thunderstorm", "wildfire")
SPAWNS = ("random", "base")
#: "visited": a ground cell is covered (its map value collected and reset) when a UAV is over it, the
#: paper's rule; "seen": when it lies in some UAV's camera footprint (DREUS's first rule, which let one
#: UAV mark 49 cells a step at altitude 9 and made every experiment saturate)
COVERAGE_RULES = ("visited", "seen")

REPO_ROOT = Path(__file__).resolve().parents[2]
SCENARIO_DIR = Path(os.environ.get("DREUS_SCENARIOS", REPO_ROOT / "deploy" / "scenarios"))


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a world; the seed passed to ``reset`` defines the rest."""

    name: str = "custom"
    # grid of cubes: x (width) x y (depth) x z (height); z = 0 is the ground, UAVs fly at 1..z-1
    size_x: int = setting(24, 4, 4096)
    size_y: int = setting(24, 4, 4096)
    size_z: int = setting(6, 3, 64)
    uavs: int = setting(10, 1, 100_000)
    survivors: int = setting(50, 0, 1_000_000)
    debris: int = setting(10, 0, 1_000_000)
    max_steps: int = setting(100, 1, 10_000_000, doc="steps per episode (truncation)")
    # buildings: towers on rectangles of 1..building_max_side cells; a share ``tall_share`` of them
    # reaches the top flight level (z - 1: high-rises, masts, cranes), the rest are uniform in 1..z-2
    buildings: int = setting(20, 0, 1_000_000)
    building_max_side: int = setting(2, 1, 64)
    tall_share: float = setting(0.0, 0.0, 1.0, doc="share of towers as tall as the top flight level")
    severity_probs: tuple = (0.5, 0.3, 0.2)  # minor, moderate, severe
    assessment_rewards: tuple = (2.0, 5.0, 10.0)  # first assessment of a building, by severity
    # observation
    layers: int = setting(1, 1, 4, doc="L: the (2L+1)^3 cube around the UAV")
    reward_window: int = setting(5, 0, 64, doc="W: egocentric (2W+1)^2 window of the reward map")
    summary_cells: int = setting(4, 1, 64, doc="C: coarse C x C summary of the whole reward map")
    look_window: int = setting(0, 0, 64, doc="V: egocentric (2V+1)^2 window of the look map (the chance "
                               "that a survivor in a cell would still be missed); 0 = not observed")
    # rewards
    survivor_reward: float = setting(10.0, 0.0, 1e6, doc="r_s; a first detection pays 2 r_s")
    rpr: float = setting(2.0, 1e-3, 1e6, doc="reward-to-penalty ratio: collision costs r_s / rpr")
    initial_cell_reward: float = setting(10.0, 0.0, 1e6, doc="ground reward map at reset")
    ground_reward_scale: float = setting(0.1, 0.0, 1e6, doc="factor on collected map values")
    look_reward: float = setting(0.0, 0.0, 1e6, doc="reward per unit of the look map a UAV's camera "
                                 "removes (the expected share of a survivor its look would detect); 0 = none")
    reacquaintance_s: float = setting(60.0, 0.0, 1e9, doc="a known survivor seen again this long "
                                      "after pays r_s (the world) and updates its record (the database)")
    # camera: half-width of the square footprint = floor(altitude * footprint_slope); the default 1/3
    # (a 37 degree field of view) gives 1x1 cells up to altitude 2, 3x3 from 3, 5x5 from 6, 7x7 from 9
    footprint_slope: float = setting(1 / 3, 0.0, 8.0)
    coverage_rule: str = setting("visited", choices=COVERAGE_RULES, doc="what covers a ground cell")
    detect_p_max: float = setting(0.95, 0.0, 1.0, doc="detection probability at distance 1")
    detect_decay: float = setting(0.15, 0.0, 100.0, doc="p(d) = p_max * exp(-decay * (d - 1))")
    # dynamics
    debris_speed_mps: float = setting(0.5, 0.0, 1e4, doc="mean drift of a debris cube (moves one cube at a time)")
    disaster: str = setting("earthquake", choices=DISASTERS)
    mobility_params: str = setting("", doc="YAML of fitted mobility parameters; '' = shipped defaults")
    cell_m: float = setting(10.0, 0.01, 1e5, doc="edge of a cube in metres")
    step_s: float = setting(2.0, 0.001, 1e6, doc="seconds of world time per step; a UAV flies one "
                            "cube a step, so its speed is cell_m / step_s (5 m/s by default)")
    spawn: str = setting("random", choices=SPAWNS, doc="random free cells, or a base in one corner")

    def __post_init__(self) -> None:
        check(self)
        for name, n in (("severity_probs", 3), ("assessment_rewards", 3)):
            value = getattr(self, name)
            if not isinstance(value, tuple) or len(value) != n or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 for v in value
            ):
                raise ConfigError(f"{name}: expected {n} non-negative numbers, got {value!r}")
        if abs(sum(self.severity_probs) - 1.0) > 1e-6:
            raise ConfigError(f"severity_probs: must sum to 1, got {sum(self.severity_probs):.6g}")
        ground = self.size_x * self.size_y
        if self.survivors and self.buildings * self.building_max_side**2 >= ground:
            raise ConfigError(f"buildings: {self.buildings} buildings may cover the whole ground")
        if self.debris_speed_mps * self.step_s > self.cell_m:
            raise ConfigError(f"debris_speed_mps: {self.debris_speed_mps} m/s moves more than one {self.cell_m} m "
                              f"cube in a {self.step_s} s step")
        if self.uavs > ground * (self.size_z - 1) // 2:
            raise ConfigError(f"uavs: {self.uavs} do not fit in a {self.size_x}x{self.size_y}x"
                              f"{self.size_z} grid (at most half the air cells)")

    @property
    def collision_penalty(self) -> float:
        return self.survivor_reward / self.rpr

    @property
    def uav_speed_mps(self) -> float:
        """A UAV moves one cube a step (a diagonal move: sqrt(2) cubes)."""
        return self.cell_m / self.step_s

    @property
    def debris_move_prob(self) -> float:
        """Chance that a debris cube moves in a step, so that its mean drift is ``debris_speed_mps``."""
        return self.debris_speed_mps * self.step_s / self.cell_m

    @property
    def reacquaintance_steps(self) -> int:
        """``reacquaintance_s`` in whole steps (at least 1)."""
        return max(1, math.ceil(round(self.reacquaintance_s / self.step_s, 9)))

    def coverage_half(self, z: int) -> int:
        """Half-width of the square of ground cells a UAV at altitude ``z`` covers (0: the cell below)."""
        return self.camera_half(z) if self.coverage_rule == "seen" else 0

    def camera_half(self, z: int) -> int:
        """Half-width of the camera's square footprint at altitude ``z``."""
        return int(math.floor(z * self.footprint_slope + 1e-9))

    def units(self) -> dict[str, float]:
        """The speeds and intervals that follow from the cell size and the step duration."""
        from services.env.mobility import load_mobility_params

        walk = load_mobility_params(self.mobility_params or None)[self.disaster].speed_mps
        return {"cell_m": self.cell_m, "step_s": self.step_s, "uav_speed_mps": self.uav_speed_mps,
                "survivor_speed_mps": walk, "survivor_cells_per_step": walk * self.step_s / self.cell_m,
                "debris_speed_mps": self.debris_speed_mps, "debris_move_prob": self.debris_move_prob,
                "reacquaintance_s": self.reacquaintance_s, "reacquaintance_steps": self.reacquaintance_steps,
                "episode_s": self.max_steps * self.step_s}

    def replace(self, **changes: Any) -> WorldConfig:
        """A copy with some fields changed, validated again."""
        return dataclasses.replace(self, **changes)


def scenario_path(name_or_path: str) -> Path:
    """Resolve a preset name (``small``) or a path to a scenario YAML file."""
    return preset_path(name_or_path, SCENARIO_DIR, "scenario")


def load_scenario(name_or_path: str, **overrides: Any) -> WorldConfig:
    """Load a preset or scenario file and apply field overrides, validating the result."""
    path = scenario_path(name_or_path)
    data = read_yaml(path)
    data.setdefault("name", path.stem)
    data.update(overrides)
    return from_mapping(WorldConfig, data, source=str(path))
