"""n-step returns for a batch of agents: one step's transitions in, n-step transitions out.

With n = 1 a DQN target is r + gamma * max Q(s'), and a reward k steps ahead reaches the value of
a state only after k rounds of bootstrapping. An n-step transition carries the discounted sum of
the next n rewards, R = r_0 + gamma r_1 + ... + gamma^(n-1) r_(n-1), and bootstraps from the state
n steps later with gamma^n (Sutton and Barto, ch. 7; Rainbow's "multi-step" component). What is
paid sooner (a survivor found at step 40 rather than 60) reaches the estimate in fewer updates.

Trade-off: the sum is of the behaviour policy's rewards (epsilon-greedy, no importance
correction), as in Rainbow and Ape-X: a small bias for faster credit. The last n - 1 steps of an
episode that is cut off (truncated, not terminated) are dropped rather than stored with shorter
horizons: that keeps one discount for every stored transition, at the cost of n - 1 of the
episode's steps (2 of 300 for n = 3).

All agents step together, so the window is one ring of n steps of [A, ...] tensors; nothing loops
over agents.
"""

from __future__ import annotations

import torch
from torch import Tensor


class NStep:
    """The last ``n`` steps of every agent, turned into n-step transitions once n steps are in."""

    def __init__(self, n: int, gamma: float) -> None:
        self.n, self.gamma = n, gamma
        self.reset()

    def reset(self) -> None:
        """Forget the window (the end of an episode: no transition spans two episodes)."""
        self._steps: list[tuple[Tensor, Tensor, Tensor, Tensor, Tensor]] = []

    def push(self, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor, done: Tensor,
             encounter: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor] | None:
        """Add one step of every agent; return the n-step transition that starts n - 1 steps ago
        ``(obs, action, return, next_obs, done, encounter)``, or None while fewer than n steps are in.

        ``return`` sums rewards up to and including the first ``done`` in the window (none after it
        counts, and ``done`` then holds, so the target does not bootstrap); ``encounter`` is whether
        any step of the window was one, as a collision or a detection within it shaped the return.
        """
        self._steps.append((obs, action, reward, done, encounter))
        if len(self._steps) < self.n:
            return None
        first_obs, first_action = self._steps[0][0], self._steps[0][1]
        ret = torch.zeros_like(reward)
        alive = torch.ones_like(done)
        any_encounter = torch.zeros_like(encounter)
        for k, (_, _, r, d, e) in enumerate(self._steps):
            ret = ret + alive * (self.gamma ** k) * r
            any_encounter = any_encounter | (alive & e)
            alive = alive & ~d
        self._steps.pop(0)
        return first_obs, first_action, ret, next_obs, ~alive, any_encounter
