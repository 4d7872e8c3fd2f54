"""n-step returns (services/uav/nstep.py) and the learner's n-step target (DQNConfig.n_step)."""

from __future__ import annotations

import pytest
import torch

from services.common.config import ConfigError
from services.env.observe import ObsLayout
from services.uav import qnet
from services.uav.dqn import BatchedDQN, DQNConfig
from services.uav.nstep import NStep

LAYOUT = ObsLayout(layers=1, window=1, summary=2)


def _step(nstep: NStep, t: int, reward: list[float], done: list[bool] | None = None,
          encounter: list[bool] | None = None):
    A = len(reward)
    obs = torch.full((A, 2), float(t))
    return nstep.push(obs, torch.full((A,), t), torch.tensor(reward), obs + 1,
                      torch.tensor(done or [False] * A), torch.tensor(encounter or [False] * A))


def test_an_n_step_transition_sums_n_discounted_rewards_and_bootstraps_n_steps_later():
    nstep = NStep(3, 0.5)
    assert _step(nstep, 0, [1.0, 10.0]) is None
    assert _step(nstep, 1, [2.0, 20.0]) is None
    obs, action, ret, next_obs, done, encounter = _step(nstep, 2, [3.0, 30.0])
    assert obs[:, 0].tolist() == [0.0, 0.0] and action.tolist() == [0, 0]  # starts at the first step
    assert ret.tolist() == [1 + 0.5 * 2 + 0.25 * 3, 10 + 0.5 * 20 + 0.25 * 30]
    assert next_obs[:, 0].tolist() == [3.0, 3.0]  # the state after the third step
    assert not done.any() and not encounter.any()
    obs, _, ret, next_obs, _, _ = _step(nstep, 3, [4.0, 40.0])  # the window slides by one
    assert obs[:, 0].tolist() == [1.0, 1.0] and next_obs[:, 0].tolist() == [4.0, 4.0]
    assert ret.tolist() == [2 + 0.5 * 3 + 0.25 * 4, 20 + 0.5 * 30 + 0.25 * 40]


def test_nothing_after_a_done_counts_and_the_transition_does_not_bootstrap():
    nstep = NStep(3, 0.5)
    _step(nstep, 0, [1.0, 1.0])
    _step(nstep, 1, [2.0, 2.0], done=[True, False])  # agent 0's episode ends at its second step
    _, _, ret, _, done, _ = _step(nstep, 2, [100.0, 4.0])
    assert ret.tolist() == [1 + 0.5 * 2, 1 + 0.5 * 2 + 0.25 * 4]
    assert done.tolist() == [True, False]


def test_an_encounter_anywhere_in_the_window_marks_the_transition():
    nstep = NStep(2, 0.9)
    _step(nstep, 0, [0.0, 0.0, 0.0])
    _, _, _, _, _, encounter = _step(nstep, 1, [0.0, 0.0, 0.0], encounter=[False, True, False])
    assert encounter.tolist() == [False, True, False]


def test_no_transition_spans_two_episodes():
    nstep = NStep(2, 0.9)
    _step(nstep, 0, [1.0])
    nstep.reset()
    assert _step(nstep, 1, [1.0]) is None  # the window restarted: one step is not enough


def _learner(n_step: int, gamma: float = 0.5) -> BatchedDQN:
    """Random moves throughout (epsilon 1), so every action's value is trained; no shield, as the
    observation is not a world's."""
    cfg = DQNConfig(hidden=(16,), lr=1e-2, gamma=gamma, batch_size=8, train_freq=1, target_update=20,
                    buffer_size=200, srmb_size=10, sigma=0.0, n_step=n_step, eps_end=1.0, shield=False)
    return BatchedDQN(2, LAYOUT, 4, cfg, seed=0)


def _feed(learner: BatchedDQN, steps: int, reward: float = 1.0) -> None:
    obs = torch.zeros(2, LAYOUT.size)
    never = torch.zeros(2, dtype=torch.bool)
    for _ in range(steps):
        learner.observe(obs, learner.act(obs), torch.full((2,), reward), obs, never, never)


def test_the_replay_holds_n_step_returns_and_an_episode_stores_n_minus_1_fewer():
    learner = _learner(n_step=3)
    _feed(learner, 10)
    learner.end_episode(0)
    _feed(learner, 4)
    # 10 - 2 transitions from the first episode, 4 - 2 from the second (the window restarts)
    assert learner.replay.regular_size.tolist() == [10, 10]
    stored = learner.replay.reward[:, :10]
    assert torch.allclose(stored, torch.full_like(stored, 1 + 0.5 + 0.25))


def test_the_target_bootstraps_with_gamma_to_the_n():
    """A constant reward 1 forever is worth 1 / (1 - gamma) = 2 at gamma 0.5, whatever n is: the
    3-step return 1.75 bootstrapped with gamma^3 has the same fixed point, and with gamma it
    would settle at 1.75 / 0.5 = 3.5."""
    learner = _learner(n_step=3)
    _feed(learner, 3000)
    q = qnet.forward(learner.params, torch.zeros(2, 1, LAYOUT.size)).squeeze(1)
    assert torch.allclose(q, torch.full_like(q, 2.0), atol=0.15), q


@pytest.mark.parametrize("value", [0, 101])
def test_n_step_out_of_range_is_refused(value):
    with pytest.raises(ConfigError, match="n_step"):
        DQNConfig(n_step=value)
