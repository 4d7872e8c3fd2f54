"""A Stable-Baselines3 ``VecEnv`` over the batched :class:`World`: every UAV is one env of the vector.

Parameter sharing, as SuperSuit's PettingZoo-to-VecEnv conversion gives it, but without the dict per
agent: a step is one ``World.step`` for all UAVs of all worlds, so SB3's algorithms run at the
world's speed. All worlds of the batch end their episodes together (every episode has the same
length), and the vector resets them all at once, the next episode's seed derived from the run's
(``episode_seed``) as the in-process trainer does, so two algorithms trained with one seed meet the
same worlds.

``continuous=True`` exposes the 11 moves as a Box of 11 scores whose argmax is the move: the usual
way to run SAC and DDPG, which need a continuous action space, on a discrete task. ``action_masks``
(what sb3-contrib's MaskablePPO asks for through ``env_method``) is each UAV's shield: the moves its
own observation does not show blocked.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from services.common.actions import N_ACTIONS
from services.env.config import WorldConfig
from services.env.observe import blocked_moves
from services.env.world import World, episode_seed


class WorldVecEnv(VecEnv):
    """``n_worlds`` worlds of ``cfg`` as one SB3 vector of ``n_worlds * cfg.uavs`` environments."""

    def __init__(self, cfg: WorldConfig, n_worlds: int = 1, seed: int = 0, continuous: bool = False) -> None:
        self.world = World(cfg, seed=seed, n_envs=n_worlds)
        self.continuous, self._seed, self._episode = continuous, seed, 0
        obs_space = spaces.Box(-1.0, 1.0, (self.world.layout.size,), np.float32)
        act_space = spaces.Box(-1.0, 1.0, (N_ACTIONS,), np.float32) if continuous else spaces.Discrete(N_ACTIONS)
        super().__init__(self.world.n_agents, obs_space, act_space)
        self._obs = np.zeros((self.num_envs, self.world.layout.size), np.float32)
        self._actions = np.zeros(self.num_envs, np.intp)
        self.episode_metrics: list[dict] = []  # each finished episode's world metrics (world 0)

    def moves(self, actions: np.ndarray) -> np.ndarray:
        """The move of each action: itself, or the argmax of the 11 scores."""
        actions = np.asarray(actions)
        return np.argmax(actions, axis=1) if self.continuous else actions.reshape(-1).astype(np.intp)

    def reset(self) -> np.ndarray:
        self._obs, _ = self.world.reset(episode_seed(self._seed, self._episode))
        return self._obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = self.moves(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        obs, reward, terminated, truncated, _ = self.world.step(self._actions)
        done = terminated | truncated
        infos: list[dict] = [{} for _ in range(self.num_envs)]
        if done.all():
            for i, info in enumerate(infos):
                info["terminal_observation"] = obs[i]
                info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            self.episode_metrics.append(self.world.metrics(0))
            self._episode += 1
            obs = self.reset()
        self._obs = obs
        return obs.copy(), reward.astype(np.float32), done, infos

    def action_masks(self) -> np.ndarray:
        """(num_envs, 11) bool: True where the move is allowed (not shown blocked)."""
        return ~blocked_moves(self._obs, self.world.layout)

    # ------------------------------------------------------------------ the rest of SB3's VecEnv API
    def _indices(self, indices: None | int | Sequence[int]) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)

    def env_method(self, method_name: str, *args: Any, indices: None | int | Sequence[int] = None,
                   **kwargs: Any) -> list[Any]:
        if method_name != "action_masks":
            raise AttributeError(f"{method_name}: the world's envs have no such method")
        masks = self.action_masks()
        return [masks[i] for i in self._indices(indices)]

    def get_attr(self, attr_name: str, indices: None | int | Sequence[int] = None) -> list[Any]:
        if attr_name == "render_mode":
            return [None for _ in self._indices(indices)]
        return [getattr(self, attr_name) for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: None | int | Sequence[int] = None) -> None:
        setattr(self, attr_name, value)

    def env_is_wrapped(self, wrapper_class: type, indices: None | int | Sequence[int] = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def seed(self, seed: int | None = None) -> Sequence[None]:
        if seed is not None:
            self._seed, self._episode = int(seed), 0
        return [None for _ in range(self.num_envs)]

    def close(self) -> None:
        pass


class SB3Policy:
    """A trained SB3 model flown like the baselines (``reset`` / ``act`` on the batched observations),
    deterministically; MaskablePPO gets each UAV's action mask, a continuous model its argmax."""

    def __init__(self, model: Any, cfg: WorldConfig, continuous: bool = False, masked: bool = False) -> None:
        self.model, self.continuous, self.masked = model, continuous, masked
        from services.env.observe import ObsLayout

        self.layout = ObsLayout.of(cfg)

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        kw = {"action_masks": ~blocked_moves(obs, self.layout)} if self.masked else {}
        action, _ = self.model.predict(obs, deterministic=True, **kw)
        action = np.asarray(action)
        return np.argmax(action, axis=1) if self.continuous else action.reshape(-1).astype(np.intp)
