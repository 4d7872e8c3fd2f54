"""The batched learner: networks, SRMB sorter and sampler, DQN updates, per-agent independence."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from services.common.config import ConfigError
from services.env.observe import ObsLayout
from services.uav import qnet
from services.uav.dqn import BatchedDQN, DQNConfig
from services.uav.replay import Replay, SignificanceSorter

LAYOUT = ObsLayout(layers=2, window=1, summary=2)  # 375 + 9 + 4 + 3


def test_batched_network_equals_a_loop_over_agents():
    gen = torch.Generator().manual_seed(0)
    params = qnet.init_params(7, [20, 16, 12, 11], gen)
    x = torch.randn(7, 5, 20, generator=gen)
    batched = qnet.forward(params, x)
    for a in range(7):
        torch.testing.assert_close(batched[a], qnet.forward_one(params, a, x[a]), rtol=1e-6, atol=1e-6)
    assert qnet.architecture(params) == [20, 16, 12, 11]


def _obs(n: int, obstacle_at: tuple | None = None, survivor_at: tuple | None = None, z: int = 3
         ) -> torch.Tensor:
    """Observations with one obstacle / survivor at cube offset (dx, dy, dz), UAV at altitude z of 0..5."""
    obs = torch.zeros(n, LAYOUT.size)
    parts = LAYOUT.unflatten(obs)
    L = LAYOUT.layers
    for at, ch in ((obstacle_at, 0), (survivor_at, 1)):
        if at is not None:
            dx, dy, dz = at
            parts["cube"][:, ((dx + L) * 5 + dy + L) * 5 + dz + L, ch] = 1.0
    parts["position"][:, 2] = z / 5
    return obs


@pytest.mark.parametrize("phi, layer, expected", [(0.0, 1, False), (0.5, 1, True), (0.5, 2, False),
                                                  (1.0, 2, True), (1.0, 1, True)])
def test_sorter_includes_what_lies_within_ceil_phi_times_l_layers(phi, layer, expected):
    sorter = SignificanceSorter(LAYOUT, size_z=6, phi=phi)
    none = torch.zeros(3, dtype=torch.bool)
    for kind in ("obstacle_at", "survivor_at"):
        obs = _obs(3, **{kind: (layer, 0, 0)})
        assert sorter.significant(obs, none).tolist() == [expected] * 3
    assert not sorter.significant(_obs(3), none).any()


def test_sorter_phi_zero_keeps_only_encounters_and_ignores_the_ground():
    sorter = SignificanceSorter(LAYOUT, size_z=6, phi=0.0)
    enc = torch.tensor([True, False])
    assert sorter.significant(_obs(2, obstacle_at=(1, 0, 0)), enc).tolist() == [True, False]
    ground = SignificanceSorter(LAYOUT, size_z=6, phi=1.0)
    below = _obs(2, obstacle_at=(0, 0, -1), z=1)  # the cube under a UAV at altitude 1 is the ground
    assert not ground.significant(below, torch.zeros(2, dtype=torch.bool)).any()
    assert ground.significant(_obs(2, obstacle_at=(0, 0, -1), z=3), torch.zeros(2, dtype=torch.bool)).all()


def test_phi_is_raised_by_delta_up_to_phi_max():
    sorter = SignificanceSorter(LAYOUT, size_z=6, phi=0.0)
    assert sorter.delta == pytest.approx(0.5)
    assert [sorter.raise_phi() for _ in range(3)] == [0.5, 1.0, 1.0]
    with pytest.raises(ValueError, match="phi"):
        SignificanceSorter(LAYOUT, size_z=6, phi=1.5)


def _filled(regular: int, srmb: int) -> Replay:
    """Two agents' buffers with ``regular`` plain and ``srmb`` significant transitions (reward 1)."""
    rep = Replay(2, 100, 100, LAYOUT.size)
    for flag in [True] * srmb + [False] * regular:
        s = torch.full((2,), flag)
        rep.add(s, torch.full((2, LAYOUT.size), float(flag)), torch.zeros(2, dtype=torch.long),
                torch.full((2,), float(flag)), torch.zeros(2, LAYOUT.size), torch.zeros(2, dtype=torch.bool))
    return rep


@pytest.mark.parametrize("sigma, srmb_share", [(0.0, 0.0), (1.0, 1.0), (0.5, 0.5), (0.66, 42 / 64)])
def test_sampler_draws_b_sigma_from_the_srmb(sigma, srmb_share):
    rep = _filled(regular=80, srmb=80)
    assert rep.regular_size.tolist() == [80, 80] and rep.srmb_size.tolist() == [80, 80]
    obs, _, reward, _, _, from_srmb = rep.sample(64, sigma, torch.Generator().manual_seed(0))
    assert from_srmb.float().mean().item() == pytest.approx(srmb_share)
    assert torch.equal(reward == 1.0, from_srmb)  # SRMB transitions carry reward 1 here
    assert torch.equal(obs[..., 0] == 1.0, from_srmb)


def test_sampler_falls_back_while_the_srmb_holds_too_few():
    rep = _filled(regular=80, srmb=10)
    *_, from_srmb = rep.sample(64, 0.66, torch.Generator().manual_seed(0))
    assert not from_srmb.any()  # 10 < 42 SRMB slots: all from the regular buffer
    rep = _filled(regular=3, srmb=90)
    *_, from_srmb = rep.sample(64, 0.66, torch.Generator().manual_seed(0))
    assert from_srmb.all()  # and the other way round
    assert rep.ready(64).all() and not _filled(regular=20, srmb=20).ready(64).any()


def test_ring_buffers_wrap_around():
    rep = Replay(1, 4, 3, LAYOUT.size)
    for i in range(10):
        rep.add(torch.tensor([False]), torch.full((1, LAYOUT.size), float(i)), torch.tensor([i % 11]),
                torch.tensor([float(i)]), torch.zeros(1, LAYOUT.size), torch.tensor([False]))
    assert rep.regular_size.item() == 4
    assert sorted(rep.reward[0, :4].tolist()) == [6.0, 7.0, 8.0, 9.0]


def test_a_sample_keeps_each_transitions_obs_with_its_next_obs():
    rep = Replay(2, 50, 50, LAYOUT.size)
    for i in range(60):  # obs i, next obs -i, reward i: a drawn row must match on all three
        rep.add(torch.tensor([i % 3 == 0, i % 2 == 0]), torch.full((2, LAYOUT.size), float(i)),
                torch.zeros(2, dtype=torch.int64), torch.full((2,), float(i)),
                torch.full((2, LAYOUT.size), -float(i)), torch.zeros(2, dtype=torch.bool))
    obs, _, reward, next_obs, _, _ = rep.sample(64, 0.5, torch.Generator().manual_seed(0))
    assert torch.equal(obs, reward.unsqueeze(2).expand_as(obs))
    assert torch.equal(next_obs, -obs)


def test_a_replay_saved_before_the_paired_store_loads():
    rep = _filled(regular=80, srmb=80)
    old = {k: v for k, v in rep.state().items() if k != "pair"}
    old["obs"], old["next_obs"] = rep.obs.clone(), rep.next_obs.clone()  # the earlier layout's two stores
    fresh = Replay(2, 100, 100, LAYOUT.size)
    fresh.load_state(old)
    draw = lambda r: r.sample(64, 0.66, torch.Generator().manual_seed(3))  # noqa: E731
    for a, b in zip(draw(rep), draw(fresh), strict=True):
        assert torch.equal(a, b)


def _bandit(agents: int, steps: int, cfg: DQNConfig, seed: int = 0) -> tuple[BatchedDQN, torch.Tensor]:
    """A contextual bandit: agent a is rewarded for action (a + 3 * bit) % 11, bit = obs[0] > 0.

    No shield: the observation is not a world's, and its position never changes (every UAV would
    look stuck to ``Unstick``)."""
    learner = BatchedDQN(agents, LAYOUT, 6, dataclasses.replace(cfg, shield=False), seed=seed)
    gen = torch.Generator().manual_seed(seed + 1)
    goal = lambda o: (torch.arange(agents) + 3 * (o[:, 0] > 0).long()) % 11  # noqa: E731
    for _ in range(steps):
        obs = torch.zeros(agents, LAYOUT.size)
        obs[:, 0] = torch.randint(0, 2, (agents,), generator=gen).float() * 2 - 1
        action = learner.act(obs)
        reward = (action == goal(obs)).float()
        learner.observe(obs, action, reward, obs, torch.ones(agents, dtype=torch.bool),
                        torch.zeros(agents, dtype=torch.bool))
    return learner, goal


def test_dqn_learns_a_tiny_deterministic_task_for_every_agent_separately():
    cfg = DQNConfig(hidden=(32,), lr=3e-3, gamma=0.0, batch_size=32, train_freq=1, eps_decay_steps=600,
                    eps_end=0.05, buffer_size=500, srmb_size=50, phi=0.0, sigma=0.0, target_update=50)
    learner, goal = _bandit(4, 1500, cfg)
    for bit in (-1.0, 1.0):
        obs = torch.zeros(4, LAYOUT.size)
        obs[:, 0] = bit
        assert torch.equal(learner.act(obs, epsilon=0.0), goal(obs))
    assert learner.updates > 1000


def test_an_agents_update_depends_on_its_own_data_only():
    cfg = DQNConfig(hidden=(16,), batch_size=8, train_freq=1, buffer_size=50, srmb_size=10, sigma=0.0)
    a, _ = _bandit(3, 30, cfg, seed=5)
    b = BatchedDQN(3, LAYOUT, 6, cfg, seed=5)
    b.load_state(a.state())
    # poison agent 2's memory in b: agents 0 and 1 must update exactly as in a
    b.replay.reward[2] = 1e6
    b.replay.obs[2] = 1e3
    a.train_step()
    b.train_step()
    for k in a.params:
        torch.testing.assert_close(a.params[k][:2], b.params[k][:2], rtol=0, atol=0)
        assert not torch.equal(a.params[k][2], b.params[k][2])


def test_double_dqn_and_target_sync():
    cfg = DQNConfig(hidden=(8,), batch_size=4, train_freq=1, target_update=5, buffer_size=20, srmb_size=5,
                    double=True)
    learner, _ = _bandit(2, 9, cfg)
    assert not all(torch.equal(learner.params[k], learner.target[k]) for k in learner.params)
    _bandit(2, 10, cfg)  # runs the double path without error
    learner.sync_target()
    assert all(torch.equal(learner.params[k], learner.target[k]) for k in learner.params)


def test_epsilon_schedule():
    learner = BatchedDQN(1, LAYOUT, 6, DQNConfig(eps_start=1.0, eps_end=0.1, eps_decay_steps=100))
    assert learner.epsilon == 1.0
    learner.steps = 50
    assert learner.epsilon == pytest.approx(0.55)
    learner.steps = 1000
    assert learner.epsilon == pytest.approx(0.1)


@pytest.mark.parametrize("field, value, message", [
    ("phi", 1.5, r"phi: 1.5 is out of range \[0.0, 1.0\]"), ("sigma", -0.1, r"sigma: -0.1 is out of range"),
    ("lr", -1.0, r"lr: -1.0 is out of range"), ("hidden", (0,), "hidden"), ("gamma", 2.0, "gamma"),
    ("eps_end", 1.0, "eps_end"),
])
def test_bad_hyperparameters_name_the_parameter(field, value, message):
    kw = {field: value}
    if field == "eps_end":
        kw["eps_start"] = 0.5
    with pytest.raises(ConfigError, match=message):
        DQNConfig(**kw)


def test_seeded_learners_are_identical():
    cfg = DQNConfig(hidden=(16,), batch_size=8, train_freq=2, buffer_size=50, srmb_size=10)
    a, _ = _bandit(3, 40, cfg, seed=9)
    b, _ = _bandit(3, 40, cfg, seed=9)
    c, _ = _bandit(3, 40, cfg, seed=10)
    assert all(torch.equal(a.params[k], b.params[k]) for k in a.params)
    assert not all(torch.equal(a.params[k], c.params[k]) for k in a.params)
    assert np.isfinite(a.epsilon)


def test_sorter_ignores_the_sky_but_not_the_side_walls():
    sorter = SignificanceSorter(LAYOUT, size_z=6, phi=1.0)
    none = torch.zeros(2, dtype=torch.bool)
    # a UAV at the top level (z = 5 of 0..5): the cube above it is the boundary, not an obstacle
    assert not sorter.significant(_obs(2, obstacle_at=(0, 0, 1), z=5), none).any()
    assert not sorter.significant(_obs(2, obstacle_at=(1, 1, 2), z=4), none).any()  # two above, z = 6
    assert sorter.significant(_obs(2, obstacle_at=(0, 0, 1), z=3), none).all()  # a real obstacle above
    assert sorter.significant(_obs(2, obstacle_at=(1, 0, 0), z=5), none).all()  # a wall beside it


def test_plain_dqn_has_no_srmb_and_every_agent_starts_from_one_network():
    cfg = DQNConfig(hidden=(16,), batch_size=4, buffer_size=30, srmb_size=20, srmb=False)
    learner = BatchedDQN(3, LAYOUT, 6, cfg, seed=0)
    assert learner.replay.regular_capacity == 50  # both memories in one regular buffer
    for v in learner.params.values():
        assert torch.equal(v[0], v[1]) and torch.equal(v[1], v[2])
    obs = _obs(3, obstacle_at=(1, 0, 0))  # significant for the paper's sorter
    for _ in range(10):
        learner.observe(obs, torch.zeros(3, dtype=torch.long), torch.ones(3), obs, torch.zeros(3, dtype=torch.bool),
                        torch.ones(3, dtype=torch.bool))
    assert learner.replay.srmb_size.tolist() == [0, 0, 0] and learner.replay.regular_size.tolist() == [10] * 3
    srmb = BatchedDQN(3, LAYOUT, 6, dataclasses.replace(cfg, srmb=True), seed=0)
    srmb.observe(obs, torch.zeros(3, dtype=torch.long), torch.ones(3), obs, torch.zeros(3, dtype=torch.bool),
                 torch.zeros(3, dtype=torch.bool))
    assert srmb.replay.srmb_size.tolist() == [1, 1, 1]
    apart = BatchedDQN(2, LAYOUT, 6, dataclasses.replace(cfg, common_init=False), seed=0)
    assert not torch.equal(apart.params["w0"][0], apart.params["w0"][1])
    shared = [BatchedDQN(2, LAYOUT, 6, cfg, seed=s, init_seed=9).params["w0"][0] for s in (1, 2)]
    assert torch.equal(*shared)  # processes seeded apart still start from the one network


def test_frozen_layers_keep_their_weights_and_gradients_change_nothing():
    cfg = DQNConfig(hidden=(16, 8), batch_size=4, buffer_size=30, srmb_size=20, train_freq=1000)
    learner = BatchedDQN(2, LAYOUT, 6, cfg, seed=0)
    gen = torch.Generator().manual_seed(1)
    for _ in range(8):
        obs = torch.rand(2, LAYOUT.size, generator=gen)
        learner.observe(obs, torch.randint(0, 11, (2,), generator=gen), torch.rand(2, generator=gen), obs,
                        torch.zeros(2, dtype=torch.bool), torch.zeros(2, dtype=torch.bool))
    before = {k: v.detach().clone() for k, v in learner.params.items()}
    grads = learner.gradients(3)
    assert all(torch.equal(before[k], learner.params[k]) for k in before)
    assert all(g.shape == before[k].shape and g.abs().sum() > 0 for k, g in grads.items())
    learner.train_step(frozen=1)
    assert torch.equal(learner.params["w0"], before["w0"]) and torch.equal(learner.params["b0"], before["b0"])
    assert not torch.equal(learner.params["w1"], before["w1"])


# ---------------------------------------------------------------- pinned by the mutation run
def test_the_sorter_knows_the_air_from_the_ground_and_the_sky_at_every_level_and_reach():
    """An obstacle dz levels from a UAV at level z (of 0..5, size_z 6) counts only in the air,
    0 < z + dz <= 5, for every z and every dz the two layers reach: the rule, not just its ends."""
    sorter = SignificanceSorter(LAYOUT, size_z=6, phi=1.0)
    none = torch.zeros(1, dtype=torch.bool)
    for z in range(1, 6):
        for dz in range(-2, 3):
            if dz == 0:
                continue
            got = bool(sorter.significant(_obs(1, obstacle_at=(0, 0, dz), z=z), none))
            assert got == (0 < z + dz <= 5), (z, dz)


def test_the_sorter_of_a_two_level_world_ignores_the_ground_below_its_one_flying_level():
    """size_z 2: level 0 is the ground and level 1 the only level a UAV flies at; the position's z is
    scaled by size_z - 1 = 1, so the ground below (dz -1) is not air and the sky above is not either."""
    sorter = SignificanceSorter(LAYOUT, size_z=2, phi=1.0)
    none = torch.zeros(1, dtype=torch.bool)
    for dz, expected in ((-1, False), (1, False), (0, True)):
        obs = _obs(1, obstacle_at=(1, 0, dz))
        LAYOUT.unflatten(obs)["position"][:, 2] = 1.0  # level 1 of 0..1
        assert bool(sorter.significant(obs, none)) == expected, dz


def test_each_agents_significance_is_its_own():
    sorter = SignificanceSorter(LAYOUT, size_z=6, phi=1.0)
    obs = torch.cat([_obs(1, obstacle_at=(1, 0, 0)), _obs(1)])
    assert sorter.significant(obs, torch.zeros(2, dtype=torch.bool)).tolist() == [True, False]


def test_phi_bounds_and_the_step_from_phi_min():
    with pytest.raises(ValueError, match="phi"):
        SignificanceSorter(LAYOUT, size_z=6, phi=0.5, phi_max=1.5)
    sorter = SignificanceSorter(LAYOUT, size_z=6, phi=0.25, phi_min=0.25, phi_max=0.75)
    assert sorter.delta == pytest.approx(0.25)  # (phi_max - phi_min) / L
    assert [sorter.raise_phi() for _ in range(3)] == [0.5, 0.75, 0.75]


def test_a_regular_and_a_significant_step_each_advance_their_own_ring_only():
    rep = Replay(1, 4, 3, LAYOUT.size)
    for i, flag in enumerate([False, True, False, True, False]):
        rep.add(torch.tensor([flag]), torch.full((1, LAYOUT.size), float(i)), torch.tensor([0]),
                torch.tensor([float(i)]), torch.zeros(1, LAYOUT.size), torch.tensor([False]))
    assert rep.reward[0, :3].tolist() == [0.0, 2.0, 4.0]  # regular ring: slots 0, 1, 2 in order
    assert rep.reward[0, 4:6].tolist() == [1.0, 3.0]  # SRMB ring: from slot 4 (= regular capacity)
    assert (rep.regular_size.item(), rep.srmb_size.item()) == (3, 2)


def test_a_half_precision_store_keeps_half_precision():
    rep = Replay(2, 10, 10, LAYOUT.size, dtype=torch.float16)
    assert rep.pair.dtype == torch.float16
    rep.add(torch.tensor([True, False]), torch.full((2, LAYOUT.size), 0.5), torch.zeros(2, dtype=torch.long),
            torch.ones(2), torch.full((2, LAYOUT.size), -0.5), torch.zeros(2, dtype=torch.bool))
    assert rep.obs[0, 10, 0].item() == 0.5 and rep.next_obs[1, 0, 0].item() == -0.5


def test_an_agent_is_ready_with_exactly_b_experiences():
    rep = Replay(1, 10, 10, LAYOUT.size)
    for i in range(4):
        assert rep.ready(4).item() is False, i
        rep.add(torch.tensor([i % 2 == 0]), torch.zeros(1, LAYOUT.size), torch.tensor([0]), torch.zeros(1),
                torch.zeros(1, LAYOUT.size), torch.tensor([False]))
    assert rep.ready(4).item() is True


def _sizes(regular: int, srmb: int, batch: int, sigma: float, seed: int = 0):
    from services.uav.replay import sample_indices

    return sample_indices(torch.tensor([regular]), torch.tensor([srmb]), batch, sigma,
                          torch.Generator().manual_seed(seed))


def test_each_buffer_serves_its_share_when_it_holds_exactly_that_many():
    from_srmb, idx_regular, idx_srmb = _sizes(regular=3, srmb=1, batch=4, sigma=0.25)
    assert from_srmb.sum().item() == 1  # round(4 * 0.25) = 1 slot, and the SRMB holds exactly 1
    assert (idx_srmb[from_srmb] == 0).all() and (idx_regular[~from_srmb] < 3).all()
    for seed in range(20):  # a buffer of one always gives its one slot, whatever the draw
        from_srmb, idx_regular, _ = _sizes(regular=1, srmb=3, batch=4, sigma=0.75, seed=seed)
        assert from_srmb.sum().item() == 3 and (idx_regular[~from_srmb] == 0).all()  # the regular buffer its 1
    from_srmb, _, _ = _sizes(regular=2, srmb=2, batch=4, sigma=0.5)
    assert from_srmb.sum().item() == 2


def test_a_short_regular_buffer_hands_every_slot_to_the_srmb():
    from_srmb, _, idx_srmb = _sizes(regular=3, srmb=1, batch=4, sigma=0.0)  # regular short of B = 4
    assert from_srmb.all() and (idx_srmb == 0).all()


def test_draws_spread_over_the_buffer_and_differ_between_agents():
    from services.uav.replay import sample_indices

    size = torch.tensor([80, 80])
    _, idx_regular, idx_srmb = sample_indices(size, size, 64, 0.5, torch.Generator().manual_seed(0))
    for idx in (idx_regular, idx_srmb):
        assert idx.min() >= 0 and idx.max() < 80
        assert len(idx[0].unique()) > 30  # 64 uniform draws of 80 slots
        assert not torch.equal(idx[0], idx[1])  # each agent draws its own
