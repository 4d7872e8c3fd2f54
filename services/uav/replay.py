"""Per-agent replay memory: a regular ring buffer and an SRMB, both preallocated tensors.

The SRMB (significant replay memory buffer, the paper's Section V-D) keeps the experiences in which
a survivor or an obstacle was near. The **sorter** decides, per agent and step, which buffer an
experience goes to: it is significant when a survivor or an obstacle lies within
``ceil(phi * L)`` layers of the UAV in its cube observation, or when the step was an actual
encounter (a collision or a paid detection); phi = 0 keeps only actual encounters. Neither the
ground below the UAV nor the sky above the top flight level is an obstacle for this purpose (every
low or high flight would be "significant"); the grid's side walls are, since leaving the grid is a
collision.
``phi`` can be raised step by step by ``delta = (phi_max - phi_min) / L``.

The **sampler** draws ``round(B * sigma)`` experiences from an agent's SRMB and the rest from its
regular buffer; while the SRMB holds fewer than that many, those draws come from the regular
buffer instead (and the other way round), so training starts as soon as an agent has B
experiences in all.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from services.common.memory import advise_huge_pages
from services.env.observe import ObsLayout


class Replay:
    """Both buffers of A agents in one preallocated store: [A, regular + srmb, ...] tensors.

    Slots [0, regular) of an agent's row are its regular ring, slots [regular, regular + srmb) its
    SRMB ring. One store means one ``index_copy_`` to add a transition for every agent (whichever
    buffer each goes to) and one ``index_select`` to draw a mixed batch: the per-step cost does not
    depend on how the sorter split the swarm. A transition's observation and next observation lie
    side by side in one row of ``pair`` ([A, slots, 2, D]): one gather of 2D-wide rows draws both,
    2.3x faster here than two gathers of D-wide rows (8 against 18 ms for 150 agents x 64 from a
    full paper-preset replay), the largest cost of a gradient step after the matmuls.
    """

    def __init__(self, n_agents: int, regular: int, srmb: int, obs_dim: int,
                 dtype: torch.dtype = torch.float32, mask_width: int = 0) -> None:
        """``mask_width`` > 0 also keeps, per transition, the moves forbidden in its next state (the
        learner computes them once, when the transition arrives, instead of at every draw)."""
        self.n_agents, self.regular_capacity, self.srmb_capacity = n_agents, regular, srmb
        slots = regular + srmb
        self.pair = _store(n_agents, slots, 2 * obs_dim, dtype).view(n_agents, slots, 2, obs_dim)
        self.action = torch.zeros(n_agents, slots, dtype=torch.int64)
        self.reward = torch.zeros(n_agents, slots)
        self.done = torch.zeros(n_agents, slots, dtype=torch.bool)
        self.next_blocked = torch.zeros(n_agents, slots, mask_width, dtype=torch.bool) if mask_width else None
        self.regular_size = torch.zeros(n_agents, dtype=torch.int64)
        self.srmb_size = torch.zeros(n_agents, dtype=torch.int64)
        self._regular_head = torch.zeros(n_agents, dtype=torch.int64)
        self._srmb_head = torch.zeros(n_agents, dtype=torch.int64)
        self._row = torch.arange(n_agents) * slots

    def add(self, significant: Tensor, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor,
            done: Tensor, next_blocked: Tensor | None = None) -> None:
        """One transition per agent: into its SRMB where ``significant``, else its regular buffer;
        ``next_blocked`` [A, mask_width] is required when the store keeps masks."""
        slot = torch.where(significant, self.regular_capacity + self._srmb_head, self._regular_head)
        flat = self._row + slot
        pair = torch.stack([obs, next_obs], dim=1).to(self.pair.dtype)  # [A, 2, D]
        self.pair.view(-1, *self.pair.shape[2:]).index_copy_(0, flat, pair)
        self.action.view(-1).index_copy_(0, flat, action)
        self.reward.view(-1).index_copy_(0, flat, reward)
        self.done.view(-1).index_copy_(0, flat, done)
        if self.next_blocked is not None:
            self.next_blocked.view(-1, self.next_blocked.shape[2]).index_copy_(0, flat, next_blocked)
        s = significant.long()
        self._srmb_head = (self._srmb_head + s) % self.srmb_capacity
        self._regular_head = (self._regular_head + 1 - s) % self.regular_capacity
        self.srmb_size = torch.clamp(self.srmb_size + s, max=self.srmb_capacity)
        self.regular_size = torch.clamp(self.regular_size + 1 - s, max=self.regular_capacity)

    def ready(self, batch: int) -> Tensor:
        """[A] bool: the agent holds at least ``batch`` experiences in its two buffers together."""
        return (self.regular_size + self.srmb_size) >= batch

    def sample(self, batch: int, sigma: float, generator: torch.Generator) -> tuple[Tensor, ...]:
        """(obs, action, reward, next_obs, done, from_srmb) for every agent, [A, B, ...] each."""
        return self.sample_with_masks(batch, sigma, generator)[:6]

    def sample_with_masks(self, batch: int, sigma: float, generator: torch.Generator) -> tuple[Tensor, ...]:
        """``sample``'s six, then the drawn transitions' ``next_blocked`` [A, B, W] (None when the
        store keeps no masks)."""
        from_srmb, i_regular, i_srmb = sample_indices(self.regular_size, self.srmb_size, batch, sigma,
                                                      generator)
        flat = (self._row.unsqueeze(1) + torch.where(from_srmb, self.regular_capacity + i_srmb, i_regular))
        flat = flat.view(-1)
        A = self.n_agents
        take = lambda t: t.view(-1, *t.shape[2:]).index_select(0, flat)  # noqa: E731
        pair = take(self.pair).view(A, batch, 2, -1).float()
        obs, next_obs = pair[:, :, 0], pair[:, :, 1]  # strided views: baddbmm reads them as they are
        masks = None if self.next_blocked is None else take(self.next_blocked).view(A, batch, -1)
        return (obs, take(self.action).view(A, batch),
                take(self.reward).view(A, batch), next_obs, take(self.done).view(A, batch), from_srmb, masks)

    @property
    def obs(self) -> Tensor:
        """[A, slots, D] the stored observations (a view: writing to it writes the store)."""
        return self.pair[:, :, 0]

    @property
    def next_obs(self) -> Tensor:
        """[A, slots, D] the stored next observations (a view)."""
        return self.pair[:, :, 1]

    def state(self) -> dict[str, Tensor]:
        return {k: v for k, v in self.__dict__.items() if isinstance(v, Tensor)}

    def load_state(self, state: dict[str, Tensor]) -> None:
        state = dict(state)
        if "obs" in state:  # a checkpoint from before obs and next_obs shared one store
            state["pair"] = torch.stack([state.pop("obs"), state.pop("next_obs")], dim=2)
        for k, v in state.items():
            setattr(self, k, v.clone())



def _store(n_agents: int, slots: int, obs_dim: int, dtype: torch.dtype) -> Tensor:
    """A zeroed [A, slots, D] tensor, backed by huge pages where the kernel allows."""
    t = torch.empty(n_agents, slots, obs_dim, dtype=dtype)
    advise_huge_pages(t)
    return t.zero_()


class SignificanceSorter:
    """Which experiences are significant, from the cube part of the observations."""

    def __init__(self, layout: ObsLayout, size_z: int, phi: float, phi_min: float = 0.0,
                 phi_max: float = 1.0) -> None:
        if not 0.0 <= phi_min <= phi <= phi_max <= 1.0:
            raise ValueError(f"phi: need 0 <= phi_min <= phi <= phi_max <= 1, got {phi_min}, {phi}, "
                             f"{phi_max}")
        self.layout, self.phi, self.phi_min, self.phi_max = layout, phi, phi_min, phi_max
        L = layout.layers
        r = torch.arange(-L, L + 1)
        d = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
        self._ring = d.abs().max(dim=1).values  # Chebyshev layer of each cube cell
        self._dz = d[:, 2]
        self._z_scale = float(max(size_z - 1, 1))
        self.delta = (phi_max - phi_min) / L

    @property
    def reach(self) -> int:
        """Layers within which a survivor or obstacle makes an experience significant (0: none)."""
        return math.ceil(round(self.phi * self.layout.layers, 9))

    def raise_phi(self) -> float:
        """Raise phi by one increment delta (up to phi_max); returns the new phi."""
        self.phi = min(self.phi_max, self.phi + self.delta)
        return self.phi

    def significant(self, obs: Tensor, encounter: Tensor) -> Tensor:
        """[A] bool: experience with observation obs [A, D] is significant (or was an encounter)."""
        if self.reach == 0:
            return encounter
        parts = self.layout.unflatten(obs)
        cube = parts["cube"]  # [A, cells, 3]: obstacle, survivor, uav
        z = torch.round(parts["position"][:, 2] * self._z_scale)
        level = z.unsqueeze(1) + self._dz
        in_air = (level > 0) & (level <= self._z_scale)  # neither the ground nor the sky
        near = (self._ring <= self.reach) & (self._ring > 0)
        hit = ((cube[..., 0] > 0) & in_air) | (cube[..., 1] > 0)
        return encounter | (hit & near).any(dim=1)


def sample_indices(regular_size: Tensor, srmb_size: Tensor, batch: int, sigma: float,
                   generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """Per-agent sample of ``batch`` transitions: (from_srmb [A, B] bool, idx_regular, idx_srmb).

    Slot j < round(B * sigma) is an SRMB slot. An agent whose SRMB holds fewer than that many
    experiences draws all its slots from its regular buffer, and an agent whose regular buffer is
    short draws all from its SRMB; agents with fewer than B experiences in all are not trained.
    """
    A = regular_size.shape[0]
    n_srmb = int(round(batch * sigma))
    slot_srmb = (torch.arange(batch) < n_srmb).expand(A, batch)
    srmb_ok = (srmb_size >= max(n_srmb, 1)).unsqueeze(1)
    regular_ok = (regular_size >= max(batch - n_srmb, 1)).unsqueeze(1)
    # both buffers can serve their share: slots as assigned; otherwise the one that can serves all
    only_srmb = (~regular_ok & (srmb_size > 0).unsqueeze(1)).expand(A, batch)
    from_srmb = torch.where(srmb_ok & regular_ok, slot_srmb, only_srmb)
    u = torch.rand(A, batch, generator=generator)
    idx_regular = (u * regular_size.clamp(min=1).unsqueeze(1)).long()
    idx_srmb = (u * srmb_size.clamp(min=1).unsqueeze(1)).long()
    return from_srmb, idx_regular, idx_srmb
