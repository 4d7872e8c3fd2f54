"""The baselines' behaviour, not just that they run: random is uniform, greedy climbs to the survey
altitude and goes where the map holds the most, lawnmower sweeps its rectangle without revisits."""

from __future__ import annotations

import numpy as np

from services.common.actions import N_ACTIONS
from services.env.config import load_scenario
from services.env.world import World
from services.uav.policies import make_policy, survey_altitude


def test_random_is_uniform_over_the_11_actions_and_seeded():
    cfg = load_scenario("small")
    obs = np.zeros((2000, World(cfg).layout.size), np.float32)
    a, b = make_policy("random", cfg, 3), make_policy("random", cfg, 3)
    acts = np.concatenate([a.act(obs) for _ in range(10)])
    assert np.array_equal(acts[:2000], b.act(obs))  # same seed, same actions
    counts = np.bincount(acts, minlength=N_ACTIONS)
    expected = len(acts) / N_ACTIONS
    assert ((counts - expected) ** 2 / expected).sum() < 40  # chi-square, 10 dof: p ~ 1e-5 at 40


def test_greedy_climbs_to_the_survey_altitude_and_holds_it():
    cfg = load_scenario("small", buildings=0, debris=0)
    world, policy = World(cfg, seed=2), make_policy("greedy", cfg, 2)
    obs, _ = world.reset(seed=2)
    for _ in range(cfg.size_z + 2):
        obs, *_ = world.step(policy.act(obs))
    assert (world.pos[:, 2] == survey_altitude(cfg)).all()


def test_greedy_heads_for_the_unvisited_cells_in_its_window():
    """A map visited everywhere around the UAV but a patch to one side: greedy flies into the patch."""
    cfg = load_scenario("small", uavs=1, buildings=0, debris=0)
    world, policy = World(cfg, seed=4), make_policy("greedy", cfg, 4)
    world.reset(seed=4)
    z = survey_altitude(cfg)
    world.place_uavs(np.array([[12, 12, z]]))
    stamp = world.geo.interior_ground(world.stamp)[0]
    stamp[:] = 0  # everything visited at t = 0 ...
    stamp[14:17, 9:12] = -cfg.initial_cell_reward  # ... but a patch of 3 x 3 cells two east, one south
    obs = world.observe()
    for _ in range(3):
        obs, *_ = world.step(policy.act(obs))
    x, y = world.pos[0, :2]
    assert 14 <= x <= 16 and 9 <= y <= 11, (x, y)  # it is in the patch
def test_lawnmower_sweeps_its_rectangle_in_lanes_one_cell_apart_without_revisits():
    """One UAV, no obstacles: its rectangle is the whole grid. From the corner where its sweep
    begins, every step is a new cell next to the last, lane after adjacent lane (one visited cell
    wide, the paper's rule), each lane the grid's full length."""
    cfg = load_scenario("small", uavs=1, buildings=0, debris=0, max_steps=100)
    world, policy = World(cfg, seed=5), make_policy("lawnmower", cfg, 5)
    obs, _ = world.reset(seed=5)
    path = []
    for _ in range(cfg.max_steps):
        obs, *_ = world.step(policy.act(obs))
        path.append(tuple(int(v) for v in world.pos[0, :2]))
    corners = {(x, y) for x in (0, cfg.size_x - 1) for y in (0, cfg.size_y - 1)}
    sweep = path[next(i for i, c in enumerate(path) if c in corners):]
    assert len(sweep) > 50
    assert len(set(sweep)) == len(sweep)  # no cell twice
    assert all(max(abs(a[0] - b[0]), abs(a[1] - b[1])) == 1 for a, b in zip(sweep, sweep[1:], strict=False))
    lanes = sorted({x for x, _ in sweep})
    assert lanes == list(range(lanes[0], lanes[0] + len(lanes))) and len(lanes) >= 3
    for lane in lanes[:-1]:  # every lane but the one it is still on runs the grid's length
        assert sum(1 for x, _ in sweep if x == lane) == cfg.size_y
