"""The clearance shield: debris told from buildings by its shape, risky moves, and the Q margin."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from services.common.actions import DELTAS, HOVER, N_ACTIONS
from services.env.config import load_scenario
from services.env.observe import BOUNDARY, BUILDING, DEBRIS, ObsLayout
from services.env.world import World
from services.uav.clearance import clearance, debris_cells, risky_moves
from services.uav.policies import GreedyPolicy, make_policy

PY = [sys.executable, "-m", "services.cli"]
OBSTACLE = BOUNDARY | BUILDING | DEBRIS
_NEIGHBOURS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                        if (i, j, k) != (0, 0, 0)])


def _obs(layout: ObsLayout, obstacles: list[tuple[int, int, int]], z: int, size_z: int) -> torch.Tensor:
    """One observation whose cube holds obstacles at the given (dx, dy, dz) offsets, the UAV at level z."""
    L, n = layout.layers, 2 * layout.layers + 1
    obs = np.zeros((1, layout.size), dtype=np.float32)
    cube = obs[0, layout.slices["cube"]].reshape(n, n, n, 3)
    for dx, dy, dz in obstacles:
        cube[dx + L, dy + L, dz + L, 0] = 1.0
    obs[0, layout.slices["cube"]] = cube.ravel()
    obs[0, layout.slices["position"]] = [0.5, 0.5, z / (size_z - 1)]
    return torch.from_numpy(obs)


def _move(d: tuple[int, int, int]) -> int:
    return next(a for a in range(N_ACTIONS) if tuple(DELTAS[a]) == d)


def test_a_floating_obstacle_is_debris_a_standing_column_and_the_ceiling_are_not():
    layout, size_z = ObsLayout(layers=2, window=0, summary=1), 10
    column = [(-2, 0, dz) for dz in range(-2, 2)]  # a building standing up to dz = 1
    obs = _obs(layout, [(2, 0, 0), *column], z=5, size_z=size_z)
    debris = debris_cells(obs, layout, size_z).reshape(5, 5, 5)
    assert debris[4, 2, 2] and int(debris.sum()) == 1  # only the floating cube
    # at the top level the boundary above the grid is ceiling, not debris, though free air is below it
    ceiling = [(dx, dy, dz) for dx in range(-2, 3) for dy in range(-2, 3) for dz in (1, 2)]
    assert not debris_cells(_obs(layout, ceiling, z=9, size_z=size_z), layout, size_z).any()
    assert debris_cells(_obs(layout, ceiling, z=7, size_z=size_z), layout, size_z).any()  # below: floating


def test_a_move_is_risky_when_debris_is_next_to_the_cube_it_reaches():
    layout, size_z = ObsLayout(layers=2, window=0, summary=1), 10
    risky = risky_moves(_obs(layout, [(2, 0, 0)], z=5, size_z=size_z), layout, size_z)[0]
    east, north_east, west, north = _move((1, 0, 0)), _move((1, 1, 0)), _move((-1, 0, 0)), _move((0, 1, 0))
    assert risky[east] and risky[north_east] and not risky[west] and not risky[north] and not risky[HOVER]
    assert not risky_moves(_obs(layout, [], z=5, size_z=size_z), layout, size_z).any()


def _reference(world: World, layers: int) -> np.ndarray:
    """The definition, one UAV and one move at a time, from the world's own grid: a neighbour of the
    target holds debris, lies in the UAV's cube and has free air below it there, under the ceiling."""
    geo, code = world.geo, world.code
    out = np.zeros((world.n_agents, N_ACTIONS), dtype=bool)
    for i, p in enumerate(world.pos):
        for a in range(N_ACTIONS):
            for e in _NEIGHBOURS:
                c = p + DELTAS[a] + e
                if np.abs(c - p).max() > layers or c[2] >= world.cfg.size_z:
                    continue
                v = geo.vol_index(c[None])[0] + world._agent_voff[i]
                if not code[v] & DEBRIS:
                    continue
                below = [geo.vol_index(np.array([[c[0], c[1], z]]))[0] + world._agent_voff[i]
                         for z in range(p[2] - layers, c[2])]
                if any(not code[b] & OBSTACLE for b in below):
                    out[i, a] = True
    return out


def test_risky_moves_match_the_definition_and_never_raise_a_false_alarm_in_a_world():
    cfg = load_scenario("small", layers=2, debris=400, uavs=12)
    world, layout = World(cfg, seed=3), ObsLayout.of(cfg)
    policy = GreedyPolicy(cfg, seed=3)
    obs, _ = world.reset(3)
    moves = [np.asarray(DELTAS) @ world.geo.vol_strides]
    seen = 0
    for _ in range(25):
        got = risky_moves(torch.from_numpy(obs), layout, cfg.size_z).numpy()
        assert np.array_equal(got, _reference(world, cfg.layers))
        target = world._uav_v[:, None] + moves[0][None, :]
        near = (target[:, :, None] + (_NEIGHBOURS @ world.geo.vol_strides)[None, None, :])
        truth = ((world.code[near] & DEBRIS) > 0).any(-1)
        assert not (got & ~truth).any()  # a move read as risky has debris next to its target
        seen += int(got.sum())
        obs, *_ = world.step(policy.act(obs))
    assert seen > 0  # the worlds held risky moves to find


def test_the_margin_drops_risky_moves_only_when_a_safe_one_is_nearly_as_good():
    layout, size_z = ObsLayout(layers=2, window=0, summary=1), 10
    obs = _obs(layout, [(2, 0, 0)], z=5, size_z=size_z).repeat(2, 1)
    east, west = _move((1, 0, 0)), _move((-1, 0, 0))
    q = torch.zeros(2, N_ACTIONS)
    q[:, east] = 10.0
    q[0, west], q[1, west] = 9.0, 2.0  # a safe move 1 below the best, and one 8 below
    blocked = torch.zeros(2, N_ACTIONS, dtype=torch.bool)
    out = clearance(q, blocked, obs, layout, size_z, margin=3.0)
    assert out[0, east] and not out[1, east]  # the first takes the safe detour, the second keeps its move
    assert not out[:, west].any() and not out[:, HOVER].any()
    assert torch.equal(clearance(q, blocked, obs, layout, size_z, margin=0.0), blocked)
    # no safe move left (every other move blocked, hover risky too): nothing more is forbidden
    crowded = _obs(layout, [(1, 1, 1)], z=5, size_z=size_z)
    all_but_hover = torch.ones(1, N_ACTIONS, dtype=torch.bool)
    all_but_hover[0, HOVER] = False
    assert torch.equal(clearance(torch.zeros(1, N_ACTIONS), all_but_hover, crowded, layout, size_z, 1e9),
                       all_but_hover)


def test_the_clearance_shield_is_refused_for_a_baseline_and_a_bad_margin():
    cfg = load_scenario("tiny")
    with pytest.raises(ValueError, match="clearance"):
        make_policy("greedy", cfg, clearance=1.0)
    for argv in (["--clearance", "-1", "--checkpoint", "x.pt"], ["--clearance", "nan", "--checkpoint", "x.pt"],
                 ["--clearance", "2"]):
        r = subprocess.run([*PY, "evaluate", "--scenario", "tiny", *argv], capture_output=True, text=True)
        assert r.returncode == 2, (argv, r.stderr)
        assert "clearance" in r.stderr and "Traceback" not in r.stderr
