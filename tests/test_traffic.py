"""The traffic shield: no move into a cube within one cell of another UAV, so no two moves clash."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from services.common.actions import DELTAS, HOVER, N_ACTIONS
from services.env.config import load_scenario
from services.env.rollout import rollout
from services.env.world import World
from services.uav.policies import make_policy
from services.uav.traffic import _rank, contested_moves

SHAPE = (10, 10, 5)
PY = [sys.executable, "-m", "services.cli"]


def _brute(pos: np.ndarray, world: np.ndarray) -> np.ndarray:
    """The definition, one UAV and one move at a time."""
    rank = _rank(pos, SHAPE)
    out = np.zeros((len(pos), N_ACTIONS), dtype=bool)
    for i, p in enumerate(pos):
        for a in range(N_ACTIONS):
            t = p + DELTAS[a]
            out[i, a] = a != HOVER and any(j != i and world[j] == world[i] and np.abs(pos[j] - t).max() <= 1
                                           and rank[j] < rank[i] for j in range(len(pos)))
    return out


def test_of_two_uavs_two_cells_apart_exactly_one_may_enter_the_cube_between_them():
    pos = np.array([[2, 2, 2], [4, 2, 2]])
    c = contested_moves(pos, SHAPE)
    east, west = (next(a for a in range(N_ACTIONS) if tuple(DELTAS[a]) == d) for d in ((1, 0, 0), (-1, 0, 0)))
    assert c[0, east] != c[1, west]  # one has the right of way, the other yields
    assert not c[0, west] and not c[1, east]  # moving apart stays free
    assert not c[:, HOVER].any()
    assert not contested_moves(pos[:1], SHAPE).any()  # alone, nothing is contested
    assert len(set(_rank(np.argwhere(np.ones(SHAPE, bool)), SHAPE).tolist())) == np.prod(SHAPE)  # ranks distinct


def test_contested_moves_match_the_definition_and_worlds_do_not_interact():
    rng = np.random.default_rng(0)
    pos = np.stack([rng.integers(0, n, 60) for n in SHAPE], axis=1)
    world = rng.integers(0, 3, 60)
    got = contested_moves(pos, SHAPE, world)
    assert np.array_equal(got, _brute(pos, world))
    assert got.any() and not got.all()
    # UAVs of another world on the same cells change nothing
    assert np.array_equal(contested_moves(pos[world == 0], SHAPE), got[world == 0])


def test_the_reused_scratch_grid_leaves_no_trace_between_calls_or_threads():
    """The shield keeps its padded grid between calls: each call must see only its own UAVs."""
    import threading

    rng = np.random.default_rng(1)
    batches = [np.stack([rng.integers(0, n, 40) for n in SHAPE], axis=1) for _ in range(5)]
    for pos in batches:  # same shape every time: the same grid, reused
        world = np.zeros(len(pos), dtype=np.intp)
        assert np.array_equal(contested_moves(pos, SHAPE), _brute(pos, world))
    assert not contested_moves(batches[0][:1], SHAPE).any()  # alone: nothing left over from the others
    out = {}
    thread = threading.Thread(target=lambda: out.setdefault("got", contested_moves(batches[2], SHAPE)))
    thread.start()
    thread.join()
    assert np.array_equal(out["got"], contested_moves(batches[2], SHAPE))


@pytest.mark.parametrize("name", ["greedy", "lawnmower"])
def test_with_the_traffic_shield_no_two_moves_clash(name):
    cfg = load_scenario("small", uavs=60)
    world = World(cfg, seed=5)
    plain = rollout(world, make_policy(name, cfg, 5), 5)["collisions_by_kind"]["uav"]
    shielded = rollout(world, make_policy(name, cfg, 5, traffic=True), 5)
    assert plain > 0  # the crowd clashes without it, so the check can fail
    assert shielded["collisions_by_kind"]["uav"] == 0
    assert shielded["coverage_pct"] > 0


def test_the_traffic_shield_is_refused_for_random_with_a_reason():
    cfg = load_scenario("tiny")
    with pytest.raises(ValueError, match="traffic shield"):
        make_policy("random", cfg, 0, traffic=True)
    r = subprocess.run([*PY, "evaluate", "--scenario", "tiny", "--policy", "random", "--traffic"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "traffic" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_learner_with_the_traffic_shield_never_clashes_even_exploring(tmp_path):
    from services.train.trainer import TrainConfig, Trainer
    from services.uav.dqn import DQNConfig

    def clashes(traffic: bool) -> int:
        dqn = DQNConfig(hidden=(16,), batch_size=16, buffer_size=400, srmb_size=200, traffic=traffic)
        cfg = TrainConfig(scenario="small", overrides={"uavs": 60, "max_steps": 60}, episodes=1, seed=2, dqn=dqn)
        t = Trainer(cfg, tmp_path / str(traffic))
        t.run()
        return t.world.metrics()["collisions_by_kind"]["uav"]

    assert clashes(False) > 0  # exploring at epsilon 1, a crowd clashes
    assert clashes(True) == 0


def test_a_uav_service_s_learner_refuses_the_traffic_shield_with_a_reason():
    from services.common.config import ConfigError
    from services.env.observe import ObsLayout
    from services.uav.dqn import BatchedDQN, DQNConfig

    cfg = load_scenario("tiny")
    with pytest.raises(ConfigError, match="every UAV of a world in one batch"):
        BatchedDQN(2, ObsLayout.of(cfg), cfg.size_z, DQNConfig(traffic=True))
