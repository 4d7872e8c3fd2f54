"""The shield (no move into a cube the observation shows blocked) and the deadlock breaker."""

from __future__ import annotations

import numpy as np
import torch

from services.common.actions import DELTAS, HOVER, N_ACTIONS
from services.env.config import load_scenario
from services.env.world import World
from services.uav.dqn import BatchedDQN, DQNConfig
from services.uav.unstick import Unstick


def _positions(world: World) -> np.ndarray:
    return world.env(0).pos.copy()


def test_blocked_moves_match_what_the_world_refuses_and_agree_in_numpy_and_torch():
    from services.env.observe import blocked_moves

    cfg = load_scenario("small", uavs=40, buildings=40, debris=30)
    world = World(cfg, seed=3)
    refused = moved = 0
    for a in range(N_ACTIONS):
        obs, _ = world.reset(seed=3)
        blocked = blocked_moves(obs, world.layout)
        assert np.array_equal(blocked, blocked_moves(torch.from_numpy(obs), world.layout).numpy())
        assert not blocked[:, HOVER].any()
        before = _positions(world)
        world.step(np.full(cfg.uavs, a))
        went = (_positions(world) != before).any(axis=1)
        # the same move for everyone cannot make two UAVs contend for one cube
        assert not went[blocked[:, a]].any(), f"action {a}: a blocked UAV moved"
        if a != HOVER:
            assert went[~blocked[:, a]].all(), f"action {a}: a free move was refused"
            expected = before[~blocked[:, a]] + DELTAS[a]
            assert np.array_equal(_positions(world)[~blocked[:, a]], expected)
        refused += int(blocked[:, a].sum())
        moved += int(went.sum())
    assert refused > 0 and moved > 0  # the check saw both kinds


def test_a_shielded_learner_never_explores_into_a_blocked_cube():
    cfg = load_scenario("small", uavs=30, buildings=40)
    world = World(cfg, seed=1)
    obs, _ = world.reset(seed=1)
    learner = BatchedDQN(cfg.uavs, world.layout, cfg.size_z, DQNConfig(hidden=(8,)), seed=0)
    from services.env.observe import blocked_moves

    blocked = blocked_moves(obs, world.layout)
    assert blocked.any()
    obs_t = torch.from_numpy(obs)
    for _ in range(50):
        learner.unstick.reset()
        actions = learner.act(obs_t, epsilon=1.0).numpy()
        assert not blocked[np.arange(cfg.uavs), actions].any()
    unshielded = BatchedDQN(cfg.uavs, world.layout, cfg.size_z, DQNConfig(hidden=(8,), shield=False), seed=0)
    picks = np.stack([unshielded.act(obs_t, epsilon=1.0).numpy() for _ in range(50)])
    assert blocked[np.arange(cfg.uavs), picks].any()  # without the shield it does


def test_unstick_moves_only_uavs_whose_last_move_was_refused():
    cfg = load_scenario("tiny")
    world = World(cfg, seed=0)
    obs, _ = world.reset(seed=0)
    layout = world.layout
    obs_t = torch.from_numpy(obs)
    blocked = torch.zeros(cfg.uavs, N_ACTIONS, dtype=torch.bool)
    unstick = Unstick(layout, torch.Generator().manual_seed(0))
    first = torch.tensor([0, HOVER, 2])
    assert torch.equal(unstick(obs_t, first, blocked), first)  # nothing to compare with yet
    moved = obs_t.clone()
    moved[2, layout.slices["position"]] += 0.1  # UAV 2 moved; UAV 0 did not; UAV 1 hovered
    again = torch.tensor([0, HOVER, 2])
    out = unstick(moved, again, blocked)
    assert out[0] != 0  # stuck after a refused move: dodges, never into the refused move again
    assert out[1] == HOVER and out[2] == 2
    # the dodge is seeded
    other = Unstick(layout, torch.Generator().manual_seed(0))
    other(obs_t, first, blocked)
    assert torch.equal(other(moved, again, blocked), out)
    unstick.reset()
    assert torch.equal(unstick(moved, again, blocked), again)


def test_an_altitude_band_keeps_learners_inside_it_and_masks_their_targets():
    """Learners that take off outside the band head straight for it, and once in it never leave
    it, exploring (epsilon 1) or greedy (epsilon 0); the target masks the same moves."""
    from services.env.observe import band_moves

    cfg = load_scenario("small", uavs=12)
    world = World(cfg, seed=5)
    learner = BatchedDQN(world.n_agents, world.layout, cfg.size_z, DQNConfig(altitude_band=(3, 4)), seed=5)
    obs, _ = world.reset(seed=5)
    assert ((world.pos[:, 2] < 3) | (world.pos[:, 2] > 4)).any()  # some take off outside the band
    inside_since = np.full(world.n_agents, -1)
    for t in range(cfg.max_steps):
        eps = 1.0 if t < 70 else 0.0
        action = learner.act(torch.from_numpy(obs), epsilon=eps)
        band = band_moves(obs, world.layout, cfg.size_z, (3, 4))
        assert not band[np.arange(world.n_agents), action.numpy()].any()
        assert np.array_equal(band, band_moves(torch.from_numpy(obs), world.layout, cfg.size_z, (3, 4)).numpy())
        before, xy = world.pos[:, 2].copy(), world.pos[:, :2].copy()
        obs, *_ = world.step(action.numpy())
        z = world.pos[:, 2]
        assert not ((before < 3) & (z < before)).any() and not ((before > 4) & (z > before)).any()
        outside = (before < 3) | (before > 4)  # outside the band a UAV only heads for it (or waits)
        assert (world.pos[outside, :2] == xy[outside]).all()
        inside_since[(inside_since < 0) & (z >= 3) & (z <= 4)] = t
        assert ((z >= 3) & (z <= 4))[inside_since >= 0].all()  # once in the band, never out of it
    assert (inside_since >= 0).all()  # every one got there
    top = torch.from_numpy(obs)[(world.pos[:, 2] == 4)]
    if len(top):
        blocked = learner.blocked(top)
        assert blocked[:, 0].all() and not blocked[:, 1].all()  # at the top: no climbing; descending is allowed


def test_a_checkpoint_trained_in_a_band_is_evaluated_in_it(tmp_path):
    from services.train.trainer import TrainConfig, Trainer
    from services.uav.model_file import load_policy
    from services.uav.policies import make_policy

    cfg = TrainConfig(scenario="tiny", episodes=1, seed=1, threads=1, dqn=DQNConfig(altitude_band=(2, 3)))
    Trainer(cfg, tmp_path).run()
    world_cfg = cfg.world_config()
    assert load_policy(tmp_path / "model.pt", world_cfg)[1] == (2, 3)
    policy = make_policy("dqn", world_cfg, 0, str(tmp_path / "model.pt"))
    world = World(world_cfg, seed=2)
    obs, _ = world.reset(seed=2)
    entered = np.zeros(world.n_agents, dtype=bool)
    for _ in range(world_cfg.max_steps):
        obs, *_ = world.step(policy.act(obs))
        z = world.pos[:, 2]
        entered |= (z >= 2) & (z <= 3)
        assert ((z >= 2) & (z <= 3))[entered].all()


def _rigged(world: World, cfg: DQNConfig, favourite: int) -> BatchedDQN:
    """A learner whose networks rate ``favourite`` far above every other move, whatever it sees."""
    learner = BatchedDQN(world.n_agents, world.layout, world.cfg.size_z, cfg, seed=0)
    last = max(int(k[1:]) for k in learner.params if k.startswith("b"))
    with torch.no_grad():
        for params in (learner.params, learner.target):
            params[f"b{last}"].zero_()
            params[f"b{last}"][:, favourite] = 1000.0
    return learner


def test_the_shield_holds_at_epsilon_0_even_for_the_favourite_move():
    """Every UAV at the ceiling, every network preferring 'up' (into the boundary): at epsilon 0 the
    shielded learner never picks it; unshielded it always does."""
    cfg = load_scenario("small", uavs=8, buildings=0, debris=0)
    world = World(cfg, seed=1)
    world.reset(seed=1)
    top = np.stack([np.arange(8) * 2 + 1, np.full(8, 3), np.full(8, cfg.size_z - 1)], axis=1)
    world.place_uavs(top)
    obs = torch.from_numpy(world.observe())
    shielded = _rigged(world, DQNConfig(), favourite=0).act(obs, epsilon=0.0)
    assert (shielded != 0).all()
    assert (_rigged(world, DQNConfig(shield=False), favourite=0).act(obs, epsilon=0.0) == 0).all()


def test_the_bootstrap_target_takes_its_max_over_allowed_moves_only():
    cfg = load_scenario("small", uavs=8, buildings=0, debris=0)
    world = World(cfg, seed=1)
    world.reset(seed=1)
    top = np.stack([np.arange(8) * 2 + 1, np.full(8, 3), np.full(8, cfg.size_z - 1)], axis=1)
    world.place_uavs(top)
    obs = torch.from_numpy(world.observe()).unsqueeze(1)  # [A, 1, D]: one next state per agent
    for double in (False, True):
        masked = _rigged(world, DQNConfig(double=double), favourite=0).next_values(obs)
        free = _rigged(world, DQNConfig(double=double, shield=False), favourite=0).next_values(obs)
        assert (free > 900).all()  # unshielded, the blocked favourite sets the value
        assert (masked.abs() < 100).all()  # shielded, it is the best of the allowed moves (small)


def test_the_band_forbids_exactly_what_its_rule_says_at_every_altitude():
    """Band (3, 6) on a 10-level world, the rule written out per altitude: below 3 only up (or hover),
    at 3 every move but down, 4 and 5 every move, at 6 every move but up, above 6 only down (or hover)."""
    from services.common.actions import ACTION_NAMES
    from services.env.observe import ObsLayout, band_moves

    cfg = load_scenario("tiny")
    layout, size_z = ObsLayout.of(cfg), 10
    up, down = ACTION_NAMES.index("up"), ACTION_NAMES.index("down")
    lateral = [a for a in range(len(ACTION_NAMES)) if a not in (up, down, HOVER)]
    obs = np.zeros((size_z, layout.size), dtype=np.float32)
    obs[:, layout.slices["position"].start + 2] = np.arange(size_z) / (size_z - 1)
    for mask in (band_moves(obs, layout, size_z, (3, 6)), band_moves(torch.from_numpy(obs), layout, size_z,
                                                                      (3, 6)).numpy()):
        for z in range(size_z):
            forbidden = set(np.flatnonzero(mask[z]))
            if z < 3:
                expected = {down, *lateral}
            elif z > 6:
                expected = {up, *lateral}
            else:
                expected = {down} if z == 3 else {up} if z == 6 else set()
            assert forbidden == expected, (z, sorted(forbidden), sorted(expected))


def test_forbidden_moves_is_the_union_of_the_shield_and_the_band():
    from services.env.observe import band_moves, blocked_moves, forbidden_moves

    cfg = load_scenario("small", uavs=40, buildings=40, debris=30)
    world = World(cfg, seed=3)
    obs, _ = world.reset(seed=3)
    shield, band = blocked_moves(obs, world.layout), band_moves(obs, world.layout, cfg.size_z, (2, 3))
    assert shield.any() and band.any() and (shield & ~band).any() and (band & ~shield).any()
    both = forbidden_moves(obs, world.layout, cfg.size_z, shield=True, band=(2, 3))
    np.testing.assert_array_equal(both, shield | band)
    np.testing.assert_array_equal(forbidden_moves(obs, world.layout, cfg.size_z, shield=False, band=(2, 3)), band)
    np.testing.assert_array_equal(forbidden_moves(obs, world.layout, cfg.size_z), shield)
    assert forbidden_moves(obs, world.layout, cfg.size_z, shield=False) is None
