"""A PettingZoo ``ParallelEnv`` over the batched :class:`World`.

The dict-per-agent API costs a Python loop over agents per step, which is why trainers use the
``World`` arrays directly; this wrapper exists so that any PettingZoo / Gymnasium tooling can drive
the same world. ``possible_agents`` is fixed (``uav_0`` .. ``uav_{A-1}``), spaces are built once,
and an agent missing from the action dict hovers, as a late action does on the bus.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from services.env.actions import HOVER, N_ACTIONS
from services.env.config import WorldConfig, load_scenario
from services.env.world import World


class DreusParallelEnv(ParallelEnv):
    metadata = {"name": "dreus_v0", "render_modes": ["rgb_array", "ansi"], "render_fps": 8,
                "is_parallelizable": True}

    def __init__(self, config: WorldConfig | str = "tiny", render_mode: str | None = None,
                 seed: int | None = None) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode: {render_mode!r} is not one of {self.metadata['render_modes']}")
        self.world = World(load_scenario(config) if isinstance(config, str) else config, seed=seed)
        self.render_mode = render_mode
        self.possible_agents = [f"uav_{i}" for i in range(self.world.n_agents)]
        self.agent_index = {a: i for i, a in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        self._obs_space = spaces.Box(-1.0, 1.0, (self.world.layout.size,), np.float32)
        self._act_space = spaces.Discrete(N_ACTIONS)
        self.observation_spaces = dict.fromkeys(self.possible_agents, self._obs_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, self._act_space)

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        obs, _ = self.world.reset(seed)
        self.agents = list(self.possible_agents)
        return self._split(obs), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() after the episode ended: call reset()")
        batch = np.full(self.world.n_agents, HOVER, dtype=np.intp)
        for agent, action in actions.items():
            if agent not in self.agent_index:
                raise ValueError(f"actions: unknown agent {agent!r}")
            batch[self.agent_index[agent]] = int(action)
        obs, rewards, terminated, truncated, info = self.world.step(batch)
        agents = self.agents
        out = (self._split(obs), {a: float(rewards[i]) for i, a in enumerate(agents)},
               {a: bool(terminated[i]) for i, a in enumerate(agents)},
               {a: bool(truncated[i]) for i, a in enumerate(agents)},
               {a: {"collision": int(info["collisions"][i])} for i, a in enumerate(agents)})
        if truncated.all() or terminated.all():
            self.agents = []
        return out

    def _split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {a: obs[i] for i, a in enumerate(self.possible_agents)}

    def state(self) -> np.ndarray:
        """The global state: the whole ground reward map, normalised like the observations."""
        m = self.world.reward_map() * np.float32(self.world.value_scale)
        return np.nan_to_num(m, nan=-1.0).ravel()

    def render(self) -> np.ndarray | str | None:
        from services.env import render

        if self.render_mode == "rgb_array":
            return render.render_rgb(self.world)
        if self.render_mode == "ansi":
            return render.render_ansi(self.world)
        return None

    def close(self) -> None:
        pass
