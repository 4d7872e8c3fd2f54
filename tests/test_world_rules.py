"""The world's paper rules: what is visited vs what is seen, physical units, tall buildings."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import empty_world

from services.common.actions import HOVER
from services.common.config import ConfigError
from services.env import layout as lay
from services.env.config import load_scenario
from services.env.world import World


def _over_survivor(rule: str, trapped_params: str) -> World:
    """One UAV at altitude 3 (camera half-width 1 at slope 0.5), a survivor one cell off its nadir."""
    w = empty_world(coverage_rule=rule, footprint_slope=0.5, ground_reward_scale=1.0, survivors=1,
                    mobility_params=trapped_params, detect_p_max=1.0, detect_decay=0.0)
    w.place_uavs(np.array([[5, 5, 3]]))
    w.place_survivors(np.array([[6, 5]]))
    return w


def test_visited_rule_covers_only_the_cell_below_while_the_camera_still_detects(trapped_params):
    w = _over_survivor("visited", trapped_params)
    _, r, _, _, info = w.step(np.array([HOVER]))
    m = w.reward_map()
    assert np.argwhere(m == 0.0).tolist() == [[5, 5]]  # one cell visited, its value collected
    assert w.metrics()["coverage_pct"] == pytest.approx(100 / 144)
    assert info["detections"]["survivor"].tolist() == [0]  # seen from one cell away
    assert r[0] == pytest.approx(10.0 + 2 * w.cfg.survivor_reward)


def test_seen_rule_covers_the_whole_footprint(trapped_params):
    w = _over_survivor("seen", trapped_params)
    _, r, _, _, info = w.step(np.array([HOVER]))
    assert (w.reward_map() == 0.0).sum() == 9
    assert r[0] == pytest.approx(9 * 10.0 + 2 * w.cfg.survivor_reward)


def test_visited_rule_credits_a_cell_once_to_the_lowest_of_two_uavs_over_it():
    w = empty_world(uavs=2, coverage_rule="visited", ground_reward_scale=1.0)
    w.place_uavs(np.array([[4, 4, 3], [4, 4, 1]]))
    _, r, _, _, _ = w.step(np.array([HOVER, HOVER]))
    assert r.tolist() == [0.0, 10.0]
    assert (w.reward_map() == 0.0).sum() == 1


def test_units_follow_from_cell_size_and_step():
    cfg = load_scenario("paper")
    u = cfg.units()
    assert u["uav_speed_mps"] == pytest.approx(5.0) and u["step_s"] == 2.0 and u["cell_m"] == 10.0
    assert u["survivor_cells_per_step"] == pytest.approx(1.2 * 2 / 10)  # earthquake walkers, 1.2 m/s
    assert cfg.reacquaintance_steps == 50 and cfg.debris_move_prob == pytest.approx(0.1)
    assert cfg.replace(reacquaintance_s=3.0).reacquaintance_steps == 2  # rounded up to whole steps
    assert u["episode_s"] == 600.0


def test_survivors_never_outrun_a_uav_and_debris_never_jumps():
    # 10 m cells and 10 s steps: UAVs at 1 m/s, slower than a 1.2 m/s walker
    with pytest.raises(ConfigError, match=r"step_s: survivors walk 1.2 m/s .*faster than a UAV"):
        World(load_scenario("tiny", step_s=10.0, debris_speed_mps=0.5))
    with pytest.raises(ConfigError, match="debris_speed_mps"):
        load_scenario("tiny", debris_speed_mps=6.0)  # 12 m a step in 10 m cubes


def test_walkers_move_at_most_their_speed_per_step():
    w = World(load_scenario("paper", uavs=5), seed=1)
    w.reset(1)
    before = w.mobility.pos.copy()
    for _ in range(20):
        w.step(np.full(5, HOVER))
    step_cells = w.cfg.units()["survivor_cells_per_step"]
    assert np.hypot(*(w.mobility.pos - before).T).max() <= 20 * step_cells + 1e-9


@pytest.mark.parametrize("share", [0.0, 0.3, 1.0])
def test_tall_share_of_buildings_reaches_the_top_flight_level(share):
    cfg = load_scenario("paper", tall_share=share)
    b = lay.place_buildings(cfg, np.random.default_rng(0))
    top = cfg.size_z - 1
    tall = (b.height == top).mean()
    if share == 1.0:
        assert tall == 1.0
    elif share == 0.0:
        assert 0.0 < tall < 0.25  # uniform over 1..z-1: about one in nine
    else:
        assert abs(tall - share) < 0.08 and b.height.min() >= 1


def test_a_world_before_its_first_reset_says_so():
    w = World(load_scenario("tiny"), n_envs=2)
    for call in (lambda: w.env(1), lambda: w.metrics(1)):
        with pytest.raises(RuntimeError, match=r"call reset\(\) first"):
            call()
    w.reset(0)
    assert w.env(1).pos.shape == (3, 3) and "coverage_pct" in w.metrics(1)
