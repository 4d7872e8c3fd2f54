"""The forbidden moves kept in the replay: computed once per transition, the same as recomputing them."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch

from services.aggregator.federated import AggregatorConfig
from services.train.trainer import TrainConfig, Trainer
from services.uav.dqn import BatchedDQN, DQNConfig


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Trainer:
    """One tiny-preset episode with the shield and an altitude band, so that masks block moves."""
    dqn = DQNConfig(batch_size=16, altitude_band=(2, 3))
    cfg = TrainConfig(scenario="tiny", overrides={"uavs": 4}, episodes=1, seed=3, threads=1, dqn=dqn,
                      aggregator=AggregatorConfig(name="none"))
    trainer = Trainer(cfg, tmp_path_factory.mktemp("masks"))
    trainer.run_episode()
    return trainer


def _filled(learner: BatchedDQN) -> torch.Tensor:
    """[A, slots] True where a regular-ring slot holds a transition (the ring has not wrapped)."""
    slots = torch.arange(learner.replay.next_blocked.shape[1])
    return slots.unsqueeze(0) < learner.replay.regular_size.unsqueeze(1)


def test_each_kept_mask_is_the_forbidden_moves_of_its_next_state(trained):
    learner = trained.learner
    kept, filled = learner.replay.next_blocked, _filled(learner)
    fresh = learner.blocked(learner.replay.next_obs)
    assert filled.sum() > 0 and kept[filled].any()  # moves were blocked, so the check means something
    assert torch.equal(kept[filled], fresh[filled])


def test_training_on_kept_masks_equals_training_on_recomputed_ones(trained):
    a = trained.learner
    b = copy.deepcopy(a)
    b.replay.next_blocked = None  # b computes every target's mask from the drawn next states
    for _ in range(3):
        a.train_step()
        b.train_step()
    for k in a.params:
        assert torch.equal(a.params[k], b.params[k]), k


def test_a_replay_saved_without_masks_gets_them_on_load(trained, tmp_path):
    state = trained.learner.state()
    del state["replay"]["next_blocked"]  # as a resume file written before masks were kept
    torch.save(state, tmp_path / "old.pt")
    other = BatchedDQN(trained.learner.n_agents, trained.learner.layout, trained.learner.size_z,
                       trained.learner.cfg, seed=0)
    other.load_state(torch.load(Path(tmp_path / "old.pt"), weights_only=False))
    filled = _filled(trained.learner)
    assert torch.equal(other.replay.next_blocked[filled], trained.learner.replay.next_blocked[filled])


def test_without_shield_or_band_no_masks_are_kept():
    from services.env.observe import ObsLayout

    learner = BatchedDQN(2, ObsLayout(1, 1, 2), 4, DQNConfig(shield=False))
    assert learner.replay.next_blocked is None


def test_a_drawn_batch_carries_the_masks_of_its_own_next_states(trained):
    learner = trained.learner
    g = torch.Generator().manual_seed(0)
    obs, action, reward, next_obs, done, from_srmb, masks = learner.replay.sample_with_masks(16, 0.5, g)
    assert masks is not None and masks.shape == (*next_obs.shape[:2], learner.replay.next_blocked.shape[2])
    ready = learner.replay.ready(16)
    assert ready.any() and masks[ready].any()
    assert torch.equal(masks[ready], learner.blocked(next_obs[ready]))


def test_a_draw_depends_on_its_generator_only(trained):
    """Reproducible training: the replay draws from the generator it is given, never the global one."""
    replay = trained.learner.replay
    first = replay.sample(16, 0.5, torch.Generator().manual_seed(7))
    torch.rand(1000)  # the global generator moves on
    again = replay.sample(16, 0.5, torch.Generator().manual_seed(7))
    for a, b in zip(first, again, strict=True):
        assert torch.equal(a, b)
