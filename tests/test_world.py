"""Behaviour of the disaster world: dynamics, collisions, rewards, observations, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import empty_world, make_world

from services.common.actions import ACTION_NAMES, DELTAS, HOVER, N_ACTIONS
from services.env.metrics import COLLISION_KINDS
from services.env.observe import ObsLayout
from services.env.world import World

A = {name: i for i, name in enumerate(ACTION_NAMES)}


def rollout(world: World, seed: int, steps: int, action_seed: int = 1):
    obs, _ = world.reset(seed)
    rng = np.random.default_rng(action_seed)
    trace = [obs]
    rewards = []
    positions = [world.pos.copy()]
    survivors = [world.survivor_cells.copy()]
    for _ in range(steps):
        obs, r, _, _, _ = world.step(rng.integers(0, N_ACTIONS, world.n_agents))
        trace.append(obs)
        rewards.append(r)
        positions.append(world.pos.copy())
        survivors.append(world.survivor_cells.copy())
    return np.array(trace), np.array(rewards), np.array(positions), np.array(survivors), world.metrics()


def test_same_seed_same_episode_and_different_seed_differs():
    a = rollout(make_world("small"), seed=7, steps=60)
    b = rollout(make_world("small"), seed=7, steps=60)
    for x, y in zip(a[:4], b[:4], strict=True):
        np.testing.assert_array_equal(x, y)
    assert a[4] == b[4]
    c = rollout(make_world("small"), seed=8, steps=60)
    assert not np.array_equal(a[2], c[2])
    assert not np.array_equal(a[3], c[3])


def test_reset_without_seed_continues_a_reproducible_sequence():
    w1, w2 = make_world("tiny", seed=3), make_world("tiny", seed=3)
    w1.reset(3)
    w2.reset(3)
    o1, _ = w1.reset()
    o2, _ = w2.reset()
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(w1.pos, w2.pos)
    first, _ = w1.reset(3)
    assert not np.array_equal(first, o1) or not np.array_equal(w1.pos, w2.pos)


def test_world_dynamics_do_not_depend_on_the_policy():
    """Survivors and debris follow the seed alone, so policies search identical worlds."""
    hover = make_world("small")
    busy = make_world("small")
    for _ in range(40):
        hover.step(np.full(hover.n_agents, HOVER))
        busy.step(np.random.default_rng(0).integers(0, N_ACTIONS, busy.n_agents))
    np.testing.assert_array_equal(hover.survivor_cells, busy.survivor_cells)
    np.testing.assert_array_equal(hover.debris_positions, busy.debris_positions)


def test_survivors_stay_in_bounds_outside_buildings_and_keep_their_count():
    w = make_world("small", survivors=80)
    for _ in range(w.cfg.max_steps):
        w.step(np.full(w.n_agents, HOVER))
        cells = w.survivor_cells
        assert cells.shape == (80, 2)
        assert (cells >= 0).all() and (cells < [w.cfg.size_x, w.cfg.size_y]).all()
        assert (w.buildings.id_map[cells[:, 0], cells[:, 1]] < 0).all()


def test_uavs_never_share_a_cube_or_enter_obstacles():
    w = make_world("small", uavs=40, debris=30, debris_speed_mps=0.0)
    rng = np.random.default_rng(0)
    for _ in range(w.cfg.max_steps):
        w.step(rng.integers(0, N_ACTIONS, w.n_agents))
        pos = w.pos
        assert len(np.unique(pos, axis=0)) == len(pos)
        assert (pos[:, 2] >= 1).all() and (pos[:, 2] < w.cfg.size_z).all()
        assert (pos[:, 2] > w.buildings.height_map[pos[:, 0], pos[:, 1]]).all()
        debris = {tuple(d) for d in w.debris_positions}
        assert not any(tuple(p) in debris for p in pos)


@pytest.mark.parametrize("name", ACTION_NAMES)
def test_each_action_moves_as_named(name):
    w = empty_world()
    w.place_uavs(np.array([[5, 5, 2]]))
    w.step(np.array([A[name]]))
    expected = {
        "up": (5, 5, 3), "down": (5, 5, 1), "forward": (5, 6, 2), "backward": (5, 4, 2),
        "left": (4, 5, 2), "right": (6, 5, 2), "forward_left": (4, 6, 2), "forward_right": (6, 6, 2),
        "backward_left": (4, 4, 2), "backward_right": (6, 4, 2), "hover": (5, 5, 2),
    }[name]
    assert tuple(w.pos[0]) == expected
    assert tuple(DELTAS[A[name]]) == tuple(np.subtract(expected, (5, 5, 2)))


def _penalty_and_kind(w: World, action: int) -> tuple[float, str, tuple]:
    before = tuple(w.pos[0])
    _, _, _, _, info = w.step(np.array([action] + [HOVER] * (w.n_agents - 1)))
    assert tuple(w.pos[0]) == before, "a refused move must leave the UAV where it was"
    return float(info["reward_parts"]["penalty"][0]), COLLISION_KINDS[info["collisions"][0]], before


@pytest.mark.parametrize("start, action", [
    ((0, 5, 2), "left"), ((11, 5, 2), "right"), ((5, 0, 2), "backward"), ((5, 11, 2), "forward"),
    ((5, 5, 1), "down"), ((5, 5, 3), "up"), ((0, 0, 2), "backward_left"),
])
def test_leaving_the_grid_or_touching_the_ground_is_refused_and_penalised(start, action):
    w = empty_world()
    w.place_uavs(np.array([start]))
    penalty, kind, _ = _penalty_and_kind(w, A[action])
    assert kind == "boundary"
    assert penalty == pytest.approx(w.cfg.survivor_reward / w.cfg.rpr)


def test_entering_a_building_is_refused_and_penalised():
    w = empty_world(buildings=6, size_z=4, rpr=5.0)
    b = int(np.argmax(w.buildings.height))
    x, y, h = int(w.buildings.x0[b]), int(w.buildings.y0[b]), int(w.buildings.height[b])
    # stand right of the building, below its roof, and fly left into it
    w.place_uavs(np.array([[x + int(w.buildings.width[b]), y, 1]]))
    assert h >= 1
    penalty, kind, _ = _penalty_and_kind(w, A["left"])
    assert kind == "building"
    assert penalty == pytest.approx(w.cfg.survivor_reward / 5.0)


def test_entering_debris_is_refused_and_penalised():
    w = empty_world(debris=1, debris_speed_mps=0.0)
    w.place_uavs(np.array([[5, 5, 2]]))
    w.place_debris(np.array([[6, 5, 2]]))
    penalty, kind, _ = _penalty_and_kind(w, A["right"])
    assert kind == "debris" and penalty > 0


def test_entering_an_occupied_cube_or_a_contested_one_is_refused():
    w = empty_world(uavs=3)
    w.place_uavs(np.array([[5, 5, 2], [6, 5, 2], [7, 6, 2]]))
    # UAV 0 flies right into UAV 1's cube (UAV 1 hovers); UAV 2 hovers
    penalty, kind, _ = _penalty_and_kind(w, A["right"])
    assert kind == "uav" and penalty > 0
    # UAV 1 and UAV 2 both fly into (7, 5, 2)... UAV 1 right, UAV 2 backward: both refused
    _, r, _, _, info = w.step(np.array([HOVER, A["right"], A["backward"]]))
    assert [COLLISION_KINDS[k] for k in info["collisions"]] == ["none", "uav", "uav"]
    assert tuple(w.pos[1]) == (6, 5, 2) and tuple(w.pos[2]) == (7, 6, 2)
    # following is refused too: UAV 0 moves into the cube UAV 1 leaves in the same step
    _, _, _, _, info = w.step(np.array([A["right"], A["forward"], HOVER]))
    assert COLLISION_KINDS[info["collisions"][0]] == "uav" and tuple(w.pos[1]) == (6, 6, 2)


def test_debris_striking_a_uav_is_penalised():
    w = empty_world(debris=60, debris_speed_mps=5.0, size_z=4)
    w.place_uavs(np.array([[5, 5, 2]]))
    ring = [(5 + dx, 5 + dy, 2 + dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
            if (dx, dy, dz) != (0, 0, 0)]
    strikes = 0
    for _ in range(20):
        w.place_debris(np.array([ring[i % len(ring)] for i in range(60)]))
        _, r, _, _, info = w.step(np.array([HOVER]))
        hit = tuple(w.pos[0]) in {tuple(d) for d in w.debris_positions}
        assert bool(info["strikes"][0]) == hit
        if hit:
            assert info["reward_parts"]["penalty"][0] == pytest.approx(w.cfg.collision_penalty)
        strikes += hit
    assert strikes > 0


def test_reward_map_starts_at_10_resets_to_0_under_a_camera_and_grows_by_1():
    w = empty_world(initial_cell_reward=10.0, ground_reward_scale=1.0)
    assert np.nanmin(w.reward_map()) == np.nanmax(w.reward_map()) == 10.0
    w.place_uavs(np.array([[5, 5, 1]]))  # at altitude 1 the footprint is the cell below
    _, r, _, _, _ = w.step(np.array([HOVER]))
    m = w.reward_map()
    assert m[5, 5] == 0.0 and r[0] == pytest.approx(10.0)
    assert m[0, 0] == 11.0
    _, r, _, _, _ = w.step(np.array([A["right"]]))
    m = w.reward_map()
    assert m[5, 5] == 1.0 and m[6, 5] == 0.0 and m[0, 0] == 12.0
    assert r[0] == pytest.approx(11.0)  # the fresh cell had grown to 11
    w.step(np.array([A["left"]]))  # back over (5, 5): it had grown back to only 1
    assert w.stats.reward[0] == pytest.approx(10.0 + 11.0 + 1.0)


def test_footprint_widens_with_altitude_and_each_cell_is_credited_once():
    w = empty_world(uavs=2, ground_reward_scale=1.0, footprint_slope=0.5, coverage_rule="seen")
    w.place_uavs(np.array([[5, 5, 3], [6, 5, 3]]))  # half-width 1: 3x3 footprints overlapping
    _, r, _, _, _ = w.step(np.array([HOVER, HOVER]))
    covered = np.isin(w.reward_map(), [0.0])
    assert covered.sum() == 12  # union of the two 3x3 squares
    assert r.sum() == pytest.approx(12 * 10.0)
    assert w.metrics()["coverage_pct"] == pytest.approx(100 * 12 / (12 * 12))


def _one_survivor_world(trapped_params, **kw):
    w = empty_world(survivors=1, mobility_params=trapped_params, detect_p_max=1.0, detect_decay=0.0,
                    ground_reward_scale=0.0, reacquaintance_s=10.0, **kw)
    w.place_uavs(np.array([[4, 4, 1]]))
    w.place_survivors(np.array([[4, 4]]))
    return w


def test_first_detection_pays_twice_and_reacquaintance_pays_once_after_the_interval(trapped_params):
    w = _one_survivor_world(trapped_params)
    paid = []
    for _ in range(12):
        _, _, _, _, info = w.step(np.array([HOVER]))
        paid.append(float(info["reward_parts"]["survivor"][0]))
    rs = w.cfg.survivor_reward
    assert paid == [2 * rs, 0, 0, 0, 0, rs, 0, 0, 0, 0, rs, 0]
    m = w.metrics()
    assert m["survivors_found"] == 1 and m["survivors_found_pct"] == 100.0
    assert m["detection_distances"][0] == pytest.approx(1.0)


def test_detection_probability_falls_with_distance(trapped_params):
    def rate(z: int) -> float:
        hits = 0
        for seed in range(200):
            w = empty_world(survivors=1, mobility_params=trapped_params, size_z=10, detect_p_max=0.95,
                            detect_decay=0.3, reacquaintance_s=2.0, seed=seed)
            w.place_uavs(np.array([[4, 4, z]]))
            w.place_survivors(np.array([[4, 4]]))
            _, _, _, _, info = w.step(np.array([HOVER]))
            hits += len(info["detections"]["survivor"])
        return hits / 200

    low, high = rate(1), rate(8)
    assert low == pytest.approx(0.95, abs=0.06)
    assert high == pytest.approx(0.95 * np.exp(-0.3 * 7), abs=0.08)
    assert low > high


def test_first_assessment_of_a_building_pays_by_severity_once():
    w = empty_world(buildings=6, size_z=4, ground_reward_scale=0.0)
    b = 0
    x, y = int(w.buildings.x0[b]), int(w.buildings.y0[b])
    h = int(w.buildings.height[b])
    z = min(h + 1, w.cfg.size_z - 1)
    if h + 1 > w.cfg.size_z - 1:  # a tower as tall as the sky: look at it from the side instead
        pytest.skip("layout drew a full-height building first")
    w.place_uavs(np.array([[x, y, z]]))
    _, r, _, _, info = w.step(np.array([HOVER]))
    sev = int(w.buildings.severity[b])
    assert b in info["assessed"]
    assert info["reward_parts"]["assessment"][0] >= w.cfg.assessment_rewards[sev]
    _, r, _, _, info = w.step(np.array([HOVER]))
    assert info["reward_parts"]["assessment"][0] == 0.0


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_observation_shapes_and_segments(layers):
    w = make_world("small", layers=layers)
    obs, _ = w.reset(0)
    layout = ObsLayout.of(w.cfg)
    n3 = (2 * layers + 1) ** 3
    assert obs.shape == (w.n_agents, 3 * n3 + (2 * w.cfg.reward_window + 1) ** 2 + w.cfg.summary_cells**2 + 3)
    assert obs.dtype == np.float32 and layout.size == obs.shape[1]
    parts = layout.unflatten(obs)
    assert parts["cube"].shape == (w.n_agents, n3, 3)
    assert obs.min() >= -1.0 and obs.max() <= 1.0
    np.testing.assert_allclose(parts["position"] * (np.array([24, 24, 6]) - 1), w.pos, atol=1e-4)


def test_observation_cube_shows_boundary_neighbours_and_ground_survivors(trapped_params):
    w = empty_world(uavs=2, survivors=1, mobility_params=trapped_params)
    w.place_uavs(np.array([[0, 5, 1], [1, 5, 1]]))
    w.place_survivors(np.array([[0, 5]]))
    parts = ObsLayout.of(w.cfg).unflatten(w.observe())
    cube = parts["cube"][0].reshape(3, 3, 3, 3)  # (dx, dy, dz, channel)
    assert (cube[0, :, :, 0] == 1).all()  # x = -1 is outside the grid
    assert (cube[:, :, 0, 0] == 1).all()  # the ground below is an obstacle too
    assert cube[2, 1, 1, 2] == 1  # the other UAV on the right
    assert cube[1, 1, 1, 2] == 0  # not itself
    assert cube[1, 1, 0, 1] == 1  # the survivor on the ground right below
    assert cube[1, 1, 1, 0] == 0


def test_observation_window_reports_the_reward_map():
    w = empty_world(reward_window=2)
    w.place_uavs(np.array([[0, 0, 1]]))
    obs, _, _, _, _ = w.step(np.array([HOVER]))
    win = ObsLayout.of(w.cfg).unflatten(obs)["window"][0].reshape(5, 5)
    scale = 1.0 / (w.cfg.initial_cell_reward + w.cfg.max_steps)
    assert win[2, 2] == 0.0  # just covered
    assert win[3, 2] == pytest.approx(11 * scale)  # x + 1: never covered, 10 + 1 step
    assert win[0, 0] == -1.0  # outside the grid


def test_observation_window_is_centred_on_the_uav_along_each_axis():
    """Off the diagonal (x 4, y 1), so that the two axes cannot be swapped: the row below y 0 is
    outside the grid (-1) for every dx, the rest of the window is inside it."""
    w = empty_world(reward_window=2)
    w.place_uavs(np.array([[4, 1, 1]]))
    obs, _, _, _, _ = w.step(np.array([HOVER]))
    win = ObsLayout.of(w.cfg).unflatten(obs)["window"][0].reshape(5, 5)  # (dx, dy)
    assert (win[:, 0] == -1.0).all()
    assert (win[:, 1:] >= 0.0).all()
    assert win[2, 2] == 0.0


def test_unflatten_reads_a_batch_of_batches_as_it_reads_each_row():
    w = make_world("small")
    obs, _ = w.reset(0)
    layout = ObsLayout.of(w.cfg)
    batch = np.stack([obs, obs[::-1]])  # [2, A, D], as the learner's sampled batches are
    parts = layout.unflatten(batch)
    for key, value in layout.unflatten(obs[::-1]).items():
        assert parts[key].shape == (2, *value.shape)
        np.testing.assert_array_equal(parts[key][1], value)


@pytest.mark.parametrize("bad, message", [
    (np.zeros(2, dtype=int), "shape"), (np.array([11]), "out of range"), (np.array([-1]), "out of range"),
    (np.array([np.nan]), "NaN"), (np.array([0.5]), "non-integer"), (np.array(["up"]), "dtype"),
    (np.array([True]), "booleans"),
])
def test_bad_actions_raise_value_error_naming_the_problem(bad, message):
    w = empty_world()
    with pytest.raises(ValueError, match=message):
        w.step(bad)


def test_float_actions_that_are_whole_numbers_are_accepted():
    w = empty_world()
    w.place_uavs(np.array([[5, 5, 2]]))
    w.step(np.array([float(A["right"])]))
    assert tuple(w.pos[0]) == (6, 5, 2)


def test_step_outside_an_episode_is_an_error():
    w = World(make_world().cfg)
    with pytest.raises(RuntimeError, match="reset"):
        w.step(np.zeros(w.n_agents, dtype=int))
    w = empty_world(max_steps=2)
    w.step(np.array([HOVER]))
    _, _, _, truncated, info = w.step(np.array([HOVER]))
    assert truncated.all() and "metrics" in info
    with pytest.raises(RuntimeError):
        w.step(np.array([HOVER]))


def test_metrics_add_up():
    w = make_world("small")
    rng = np.random.default_rng(0)
    total = 0.0
    for _ in range(w.cfg.max_steps):
        _, r, _, _, info = w.step(rng.integers(0, N_ACTIONS, w.n_agents))
        total += r.sum()
    m = w.metrics()
    assert m["reward"] == pytest.approx(total)
    assert m["coverage_pct"] == pytest.approx(100 * w.covered_map().sum() / w.n_free)
    assert m["survivors_found"] == int(w.detected.sum())
    assert m["collisions"] == sum(m["collisions_by_kind"].values())
    assert 0 < m["coverage_pct"] <= 100 and len(m["unique_cells_per_uav"]) == w.n_agents
    assert all(1 <= c <= w.cfg.max_steps + 1 for c in m["unique_cells_per_uav"])
