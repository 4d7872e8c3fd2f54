"""A PettingZoo ``ParallelEnv`` over the batched :class:`World`.

The dict-per-agent API costs a Python loop over agents per step, which is why trainers use the
``World`` arrays directly; this wrapper exists so that any PettingZoo / Gymnasium tooling can drive
the same world. ``possible_agents`` is fixed (``uav_0`` .. ``uav_{A-1}``), spaces are built once,
and an agent missing from the action dict hovers, as a late action does on the bus. Each agent's
info holds ``action_mask`` (int8, 11: 1 where the move is not shown blocked by its own
observation, the learner's shield), as PettingZoo's own environments give it; ``state()`` is the
global state (the whole ground reward map). ``parallel_env()`` and ``env()`` (the AEC form) are
module-level factories, as in PettingZoo's environments.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from services.common.actions import HOVER, N_ACTIONS
from services.env.config import WorldConfig, load_scenario
from services.env.observe import blocked_moves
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
        cfg = self.world.cfg
        self.state_space = spaces.Box(-1.0, 1.0, (cfg.size_x * cfg.size_y,), np.float32)

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._act_space

    def reset(self, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        obs, _ = self.world.reset(seed)
        self.agents = list(self.possible_agents)
        masks = self._masks(obs)
        return self._split(obs), {a: {"action_mask": masks[i]} for i, a in enumerate(self.agents)}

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
               self._infos(obs, info))
        if truncated.all() or terminated.all():
            self.agents = []
        return out

    def _masks(self, obs: np.ndarray) -> np.ndarray:
        return (~blocked_moves(obs, self.world.layout)).astype(np.int8)

    def _infos(self, obs: np.ndarray, info: dict) -> dict[str, dict]:
        masks = self._masks(obs)
        return {a: {"collision": int(info["collisions"][i]), "action_mask": masks[i]}
                for i, a in enumerate(self.agents)}

    def _split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {a: obs[i] for i, a in enumerate(self.possible_agents)}

    def state(self) -> np.ndarray:
        """The global state: the whole ground reward map, normalised like the observations."""
        m = self.world.reward_map() * np.float32(self.world.value_scale)
        return np.clip(np.nan_to_num(m, nan=-1.0), -1.0, 1.0).ravel().astype(np.float32)

    def render(self) -> np.ndarray | str | None:
        from services.env import render

        if self.render_mode == "rgb_array":
            return render.render_rgb(self.world)
        if self.render_mode == "ansi":
            return render.render_ansi(self.world)
        return None

    def close(self) -> None:
        pass


def parallel_env(config: WorldConfig | str = "tiny", render_mode: str | None = None,
                 seed: int | None = None) -> DreusParallelEnv:
    """The parallel environment, as PettingZoo's own ``parallel_env()`` factories."""
    return DreusParallelEnv(config, render_mode, seed)


def env(config: WorldConfig | str = "tiny", render_mode: str | None = None, seed: int | None = None):
    """The AEC form (agents act one at a time), through PettingZoo's ``parallel_to_aec``."""
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(parallel_env(config, render_mode, seed))
