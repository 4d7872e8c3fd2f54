"""A batch of worlds stepped as one array program behaves as that many separate worlds."""

from __future__ import annotations

import numpy as np
import pytest

from services.common.actions import N_ACTIONS
from services.env.config import load_scenario
from services.env.observe import UAV, ObsLayout
from services.env.render import render_rgb
from services.env.world import World


def run(world: World, steps: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs, _ = world.reset(seed)
    out = [obs]
    rewards = []
    for _ in range(steps):
        obs, r, _, _, _ = world.step(rng.integers(0, N_ACTIONS, world.n_agents))
        out.append(obs)
        rewards.append(r)
    return np.array(out), np.array(rewards)


def test_a_batch_is_reproducible_and_its_worlds_differ():
    cfg = load_scenario("small")
    a_obs, a_r = run(World(cfg, n_envs=3), 50)
    b_obs, b_r = run(World(cfg, n_envs=3), 50)
    np.testing.assert_array_equal(a_obs, b_obs)
    np.testing.assert_array_equal(a_r, b_r)
    w = World(cfg, n_envs=3)
    w.reset(0)
    maps = [w.env(e).buildings.id_map for e in range(3)]
    assert not np.array_equal(maps[0], maps[1]) and not np.array_equal(maps[1], maps[2])


def test_uavs_and_survivors_stay_in_their_own_world():
    cfg = load_scenario("small", uavs=30, survivors=40)
    w = World(cfg, n_envs=4)
    w.reset(1)
    rng = np.random.default_rng(1)
    for _ in range(cfg.max_steps):
        w.step(rng.integers(0, N_ACTIONS, w.n_agents))
        per_world = (w.code.reshape(4, -1) & UAV).astype(bool).sum(axis=1)
        assert per_world.tolist() == [30] * 4
        assert np.bincount(w.survivor_env, minlength=4).tolist() == [40] * 4
        for e in range(4):
            view = w.env(e)
            assert len(np.unique(view.pos, axis=0)) == 30
            cells = view.survivor_cells
            assert (view.buildings.id_map[cells[:, 0], cells[:, 1]] < 0).all()


def test_the_edge_of_a_world_is_a_wall_not_the_next_world():
    cfg = load_scenario("tiny", buildings=0, debris=0, survivors=0, uavs=1)
    w = World(cfg, n_envs=2)
    w.reset(0)
    w.place_uavs(np.array([[11, 5, 2], [0, 5, 2]]))  # world 0's right edge, world 1's left edge
    cube = ObsLayout.of(cfg).unflatten(w.observe())["cube"].reshape(2, 3, 3, 3, 3)
    assert (cube[0, 2, :, :, 0] == 1).all() and (cube[1, 0, :, :, 0] == 1).all()
    assert cube[:, :, :, :, 2].sum() == 0  # neither sees the other UAV
    _, r, _, _, info = w.step(np.array([5, 4]))  # right, left: both leave their grid
    assert info["collisions"].tolist() == [1, 1]


def test_per_world_metrics_add_up_to_the_batch():
    cfg = load_scenario("small")
    w = World(cfg, n_envs=3)
    _, rewards = run(w, cfg.max_steps, seed=2)
    A = cfg.uavs
    for e, m in enumerate(w.all_metrics()):
        assert m["reward"] == pytest.approx(rewards[:, e * A:(e + 1) * A].sum())
        assert m["coverage_pct"] == pytest.approx(100 * w.covered_map(e).sum() / w.n_free[e])
        assert m["survivors_found"] == int(w.env(e).detected.sum())
        assert len(m["unique_cells_per_uav"]) == A


def test_a_batch_of_one_is_a_lone_world():
    cfg = load_scenario("small")
    a = run(World(cfg), 30, seed=4)
    b = run(World(cfg, n_envs=1), 30, seed=4)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_any_world_of_a_batch_renders():
    w = World(load_scenario("tiny"), n_envs=2)
    w.reset(0)
    frames = [render_rgb(w.env(e)) for e in range(2)]
    assert frames[0].shape == frames[1].shape and not np.array_equal(frames[0], frames[1])
    with pytest.raises(IndexError):
        w.env(2)


@pytest.mark.parametrize("bad", [0, -1, 1.5])
def test_bad_batch_size_is_refused(bad):
    with pytest.raises(ValueError, match="n_envs"):
        World(load_scenario("tiny"), n_envs=bad)
