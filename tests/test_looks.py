"""The look map: per ground cell, the chance that a survivor there would still be missed by every
camera look so far, and its window in the observation (``look_window``)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import empty_world, make_world

from services.common.actions import HOVER
from services.common.config import ConfigError
from services.env.observe import ObsLayout
from services.uav import model_file


def miss(cfg, dx: int, dy: int, z: int) -> float:
    """1 - p(d) for a camera at altitude z over a cell (dx, dy) away: the world's detection rule."""
    d = np.sqrt(dx * dx + dy * dy + z * z)
    return 1.0 - cfg.detect_p_max * np.exp(-cfg.detect_decay * (d - 1.0))


def test_one_look_multiplies_each_footprint_cell_by_its_chance_of_a_miss():
    w = empty_world(look_window=2, footprint_slope=0.34)  # altitude 3: a 3 x 3 footprint
    w.place_uavs(np.array([[4, 5, 3]]))
    w.step(np.array([HOVER]))
    m = w.look_map()
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            assert m[4 + dx, 5 + dy] == pytest.approx(miss(w.cfg, dx, dy, 3), rel=1e-6)
    outside = np.ones(m.shape, dtype=bool)
    outside[3:6, 4:7] = False
    assert (m[outside] == 1.0).all()  # never looked at
    w.step(np.array([HOVER]))  # a second look multiplies again
    assert w.look_map()[4, 5] == pytest.approx(miss(w.cfg, 0, 0, 3) ** 2, rel=1e-6)


def test_a_cell_seen_by_two_cameras_in_one_step_is_looked_at_once_by_the_lowest():
    w = empty_world(uavs=2, look_window=1, footprint_slope=0.67)  # 3 x 3 at altitude 2, 5 x 5 at 3
    w.place_uavs(np.array([[4, 4, 2], [4, 5, 3]]))  # the upper footprint covers the lower one's
    w.step(np.array([HOVER, HOVER]))
    m = w.look_map()
    assert m[4, 4] == pytest.approx(miss(w.cfg, 0, 0, 2), rel=1e-6)  # the lower camera's look only
    assert m[4, 7] == pytest.approx(miss(w.cfg, 0, 2, 3), rel=1e-6)  # only the upper one sees it


def test_buildings_stay_at_minus_one_and_the_observation_shows_the_map_around_the_uav():
    w = make_world("small", look_window=3, seed=3)
    rng = np.random.default_rng(0)
    for _ in range(15):
        obs, *_ = w.step(rng.integers(0, 11, w.n_agents))
    m = w.look_map()
    roofs = w.buildings.height_map > 0
    assert (m[roofs] == -1.0).all() and ((m[~roofs] > 0) & (m[~roofs] <= 1)).all()
    assert (m[~roofs] < 1).any()
    looks = ObsLayout.of(w.cfg).unflatten(obs)["looks"].reshape(w.n_agents, 7, 7)
    padded = np.pad(m, 3, constant_values=-1.0)
    for i, (x, y, _) in enumerate(w.pos):
        np.testing.assert_array_equal(looks[i], padded[x:x + 7, y:y + 7])


def test_without_a_look_window_there_is_no_segment_and_no_map():
    w = empty_world()
    layout = ObsLayout.of(w.cfg)
    assert "looks" not in layout.sizes and w.observe().shape[1] == layout.size
    with pytest.raises(RuntimeError, match="look_window and look_reward are 0"):
        w.look_map()
    with_looks = ObsLayout.of(w.cfg.replace(look_window=2))
    assert with_looks.size == layout.size + 25
    assert with_looks.slices["looks"].start == layout.slices["summary"].start


def test_the_look_map_is_reproducible_from_the_seed():
    maps = []
    for _ in range(2):
        w = make_world("small", look_window=2, seed=5)
        rng = np.random.default_rng(1)
        for _ in range(10):
            w.step(rng.integers(0, 11, w.n_agents))
        maps.append(w.look_map())
    np.testing.assert_array_equal(*maps)


def test_a_file_from_before_the_look_map_fits_a_world_without_it_and_not_one_with_it():
    cfg = empty_world().cfg
    saved = {k: v for k, v in cfg.__dict__.items() if k != "look_window"}  # as older files hold it
    assert model_file.world_differences(saved, cfg, model_file.LAYOUT_FIELDS) == []
    assert model_file.world_differences(saved, cfg.replace(look_window=3), model_file.LAYOUT_FIELDS) == [
        "look_window: 0 then, 3 now"]


@pytest.mark.parametrize("bad", [-1, 65, 1.5])
def test_an_out_of_range_look_window_is_a_config_error(bad):
    with pytest.raises(ConfigError, match="look_window"):
        empty_world().cfg.replace(look_window=bad)


def test_greedy_heads_where_the_looks_were_fewest_when_the_reward_map_is_flat():
    from services.common.actions import DELTAS
    from services.uav.policies import GreedyPolicy

    cfg = make_world("small", look_window=3).cfg
    layout = ObsLayout.of(cfg)
    obs = np.zeros((1, layout.size), dtype=np.float32)
    s = layout.slices
    obs[0, s["window"]] = 0.5  # the same value everywhere: the reward map says nothing
    obs[0, s["summary"]] = 0.5
    looks = np.full((7, 7), 0.1, dtype=np.float32)  # (dx, dy): well looked at ...
    looks[:, 5:] = 1.0  # ... except toward +y, never looked at
    obs[0, s["looks"]] = looks.ravel()
    z = GreedyPolicy(cfg).altitude
    obs[0, s["position"]] = np.array([20, 20, z]) / (np.array([cfg.size_x, cfg.size_y, cfg.size_z]) - 1)
    moves = [GreedyPolicy(cfg, seed=k).act(obs)[0] for k in range(5)]
    assert all(DELTAS[m][1] == 1 for m in moves)  # every seed heads +y
    blind = [GreedyPolicy(cfg, seed=k, look_weight=0.0).act(obs)[0] for k in range(5)]
    assert all(DELTAS[m][1] != 1 for m in blind)  # without the map it goes elsewhere (toward the grid's middle)


def test_the_look_reward_pays_each_uav_the_look_map_its_camera_removed():
    w = empty_world(uavs=2, look_reward=4.0, footprint_slope=0.34)  # 3 x 3 footprints at altitude 3
    w.place_uavs(np.array([[3, 3, 3], [3, 5, 3]]))  # footprints overlap on row y = 4
    before = w.look_map()
    _, rewards, *_, info = w.step(np.array([HOVER, HOVER]))
    removed = before - w.look_map()
    paid = info["reward_parts"]["looks"]
    assert paid.sum() == pytest.approx(4.0 * removed.sum(), rel=1e-5)  # shared cells paid once
    own = [sum(1.0 - miss(w.cfg, dx, dy, 3) for dx in (-1, 0, 1) for dy in dys) for dys in ((-1, 0, 1), (0, 1))]
    lone = 4.0 * np.array(own)
    np.testing.assert_allclose(np.sort(paid), np.sort(lone), rtol=1e-5)  # the other keeps what it won
    parts = info["reward_parts"]
    np.testing.assert_allclose(rewards, parts["ground"] + parts["assessment"] + parts["survivor"] + paid
                               - parts["penalty"])
    _, _, *_, info = w.step(np.array([HOVER, HOVER]))  # a second look removes less: the map is lower
    assert info["reward_parts"]["looks"].sum() < paid.sum()


def test_without_a_look_reward_nothing_is_paid_and_the_rest_of_the_step_is_unchanged():
    runs = []
    for reward in (0.0, 2.0):
        w = make_world("small", look_window=2, look_reward=reward, seed=4)
        rng = np.random.default_rng(2)
        for _ in range(8):
            obs, rewards, *_, info = w.step(rng.integers(0, 11, w.n_agents))
        runs.append((obs, rewards, info["reward_parts"]))
    (obs0, r0, parts0), (obs2, r2, parts2) = runs
    assert (parts0["looks"] == 0).all() and (parts2["looks"] > 0).any()
    np.testing.assert_array_equal(obs0, obs2)  # the reward changes what is learned, not the world
    np.testing.assert_allclose(r2 - parts2["looks"], r0)
