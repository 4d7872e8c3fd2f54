"""Stable-Baselines3 trains on the PettingZoo env through SuperSuit (parameter sharing over the UAVs)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.env import pz_env
from services.env.config import load_scenario
from services.env.world import World

ss = pytest.importorskip("supersuit")
sb3 = pytest.importorskip("stable_baselines3")


def _evaluate(model, seeds=range(100, 104)) -> np.ndarray:
    """Mean (reward, collisions) of the deterministic policy over seeded tiny episodes."""
    world, out = World(load_scenario("tiny")), []
    for s in seeds:
        obs, _ = world.reset(s)
        done = False
        while not done:
            obs, _, _, truncated, _ = world.step(model.predict(obs, deterministic=True)[0])
            done = bool(truncated.all())
        m = world.metrics()
        out.append((m["reward"], m["collisions"]))
    return np.mean(out, axis=0)


def test_sb3_ppo_learns_on_the_pettingzoo_env_through_supersuit():
    from stable_baselines3.common.utils import set_random_seed

    torch.set_num_threads(1)
    set_random_seed(0)  # SuperSuit's concatenated vec env has no seed(): seed SB3 and the env instead
    venv = ss.pettingzoo_env_to_vec_env_v1(pz_env.parallel_env("tiny", seed=0))
    venv = ss.concat_vec_envs_v1(venv, 1, num_cpus=0, base_class="stable_baselines3")
    model = sb3.PPO("MlpPolicy", venv, n_steps=128, batch_size=128, n_epochs=4, learning_rate=1e-3, verbose=0,
                    device="cpu")
    before = _evaluate(model)
    model.learn(6000)
    after = _evaluate(model)
    assert model.num_timesteps >= 6000
    # an untrained policy mostly repeats refused moves; a few thousand steps teach it to avoid them
    assert after[0] > before[0] + 50 and after[1] < 0.75 * before[1], (before, after)


def test_world_vec_env_is_the_batched_world_one_env_per_uav():
    from services.env.observe import blocked_moves
    from services.train.sb3_env import WorldVecEnv

    cfg = load_scenario("tiny")
    venv = WorldVecEnv(cfg, n_worlds=2, seed=3, continuous=True)
    twin = World(cfg, seed=3, n_envs=2)
    from services.env.world import episode_seed

    obs = venv.reset()
    np.testing.assert_array_equal(obs, twin.reset(episode_seed(3, 0))[0])
    assert venv.num_envs == 6 and venv.action_space.shape == (11,)
    scores = np.random.default_rng(0).random((6, 11)).astype(np.float32)
    obs, reward, done, infos = venv.step(scores)
    expect, r, *_ = twin.step(scores.argmax(axis=1))
    np.testing.assert_array_equal(obs, expect)
    np.testing.assert_allclose(reward, r)
    np.testing.assert_array_equal(np.stack(venv.env_method("action_masks")), ~blocked_moves(obs, twin.layout))
    for _ in range(cfg.max_steps - 1):
        obs, reward, done, infos = venv.step(scores)
    assert done.all() and "terminal_observation" in infos[0] and infos[0]["TimeLimit.truncated"]
    np.testing.assert_array_equal(obs, World(cfg, seed=3, n_envs=2).reset(episode_seed(3, 1))[0])
    assert len(venv.episode_metrics) == 1
