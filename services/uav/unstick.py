"""Breaking the deadlocks of a deterministic swarm policy.

The world refuses both moves when two UAVs move into the same free cube. Two neighbours that run
the same greedy policy (a federated swarm shares one model) and see mirror-image states pick that
cube again on the next step, and the next: with epsilon 0 nothing ever changes. An evaluation of a
40-episode paper-preset model showed 31,004 such refused moves in one episode against 56 for a
random swarm. ``Unstick`` spots a UAV whose last move left it where it was and gives it one random
move among those its observation shows free, other than the one just refused. It adds no
knowledge of the world (the lawnmower baseline dodges the same way) and is a no-op for UAVs that
move, so an epsilon-0 policy stays deterministic wherever it is not stuck.
"""

from __future__ import annotations

import torch
from torch import Tensor

from services.common.actions import HOVER
from services.env.observe import ObsLayout


class Unstick:
    def __init__(self, layout: ObsLayout, generator: torch.Generator) -> None:
        self.position = layout.slices["position"]
        self.generator = generator
        self.reset()

    def reset(self) -> None:
        """Forget the last step (a new episode, or UAVs that joined or left)."""
        self._last: tuple[Tensor, Tensor] | None = None

    def __call__(self, obs: Tensor, actions: Tensor, blocked: Tensor) -> Tensor:
        pos = obs[:, self.position]
        if self._last is not None and self._last[0].shape == pos.shape:
            last_pos, last_action = self._last
            stuck = (pos == last_pos).all(dim=1) & (last_action != HOVER)
            if bool(stuck.any()):
                free = ~blocked[stuck]
                free[torch.arange(len(free)), last_action[stuck]] = False
                free[:, HOVER] = True
                actions = actions.clone()
                actions[stuck] = torch.multinomial(free.float(), 1, generator=self.generator).squeeze(1)
        self._last = (pos.clone(), actions)
        return actions

    def greedy(self, q: Tensor, obs: Tensor, blocked: Tensor) -> Tensor:
        """The shielded greedy choice: the best move not shown blocked, unless stuck (then a dodge)."""
        return self(obs, q.masked_fill(blocked, -torch.inf).argmax(dim=1), blocked)
