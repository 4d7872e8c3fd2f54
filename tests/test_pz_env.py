"""The PettingZoo wrapper passes PettingZoo's own API and seed tests and mirrors the batched world."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from services.common.actions import HOVER
from services.env.pz_env import DreusParallelEnv


def test_pettingzoo_parallel_api():
    parallel_api_test(DreusParallelEnv("tiny"), num_cycles=60)


def test_pettingzoo_parallel_seed():
    parallel_seed_test(lambda: DreusParallelEnv("tiny"), num_cycles=30)


def test_agents_spaces_and_rendering():
    env = DreusParallelEnv("tiny", render_mode="rgb_array")
    obs, infos = env.reset(seed=1)
    assert env.possible_agents == ["uav_0", "uav_1", "uav_2"] and env.agents == env.possible_agents
    assert env.observation_space("uav_0") is env.observation_space("uav_2")
    assert all(env.observation_space(a).contains(o) for a, o in obs.items())
    frame = env.render()
    assert frame.ndim == 3 and frame.dtype == np.uint8
    env.render_mode = "ansi"
    assert isinstance(env.render(), str)


def test_missing_agents_hover_and_unknown_agents_are_rejected():
    env = DreusParallelEnv("tiny")
    env.reset(seed=0)
    before = env.world.pos.copy()
    env.step({})
    np.testing.assert_array_equal(env.world.pos, before)
    with pytest.raises(ValueError, match="unknown agent"):
        env.step({"uav_99": HOVER})


def test_episode_ends_with_every_agent_truncated():
    env = DreusParallelEnv("tiny")
    env.reset(seed=0)
    steps = 0
    while env.agents:
        _, _, term, trunc, _ = env.step({a: HOVER for a in env.agents})
        steps += 1
    assert steps == env.world.cfg.max_steps and all(trunc.values()) and not any(term.values())
    with pytest.raises(RuntimeError):
        env.step({})


def test_bad_render_mode_is_refused():
    with pytest.raises(ValueError, match="render_mode"):
        DreusParallelEnv("tiny", render_mode="human")


def test_action_mask_state_and_factories():
    from pettingzoo.test import api_test

    from services.env import pz_env
    from services.env.observe import blocked_moves

    env = pz_env.parallel_env("tiny")
    obs, infos = env.reset(seed=4)
    for a, o in obs.items():
        mask = infos[a]["action_mask"]
        assert mask.dtype == np.int8 and mask.shape == (11,) and mask[HOVER] == 1
        np.testing.assert_array_equal(mask, ~blocked_moves(o[None], env.world.layout)[0])
    # a UAV on the lowest level may not go down: its mask says so
    env.world.place_uavs(np.array([[2, 2, 1], [6, 6, 2], [9, 9, 3]]))
    _, _, _, _, infos = env.step({})
    assert infos["uav_0"]["action_mask"][1] == 0 and infos["uav_2"]["action_mask"][0] == 0
    assert env.state_space.contains(env.state()) and env.state().shape == (12 * 12,)
    api_test(pz_env.env("tiny"), num_cycles=20)
