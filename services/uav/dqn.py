"""A batch of independent DQN learners (one per UAV) with SRMB replay, trained in one batched pass.

Modelled on CleanRL's dqn.py: one readable learner, seeded, nothing hidden. What is batched:
the Q-networks (stacked weights, ``qnet.py``), the replay (``replay.py``), the loss (each agent's
Huber loss is the mean over its own batch; the agents' losses are summed, so each agent's gradient
is exactly its own), gradient clipping (per agent: a global norm would couple the agents) and Adam
(elementwise, so one optimiser over stacked tensors is A independent optimisers).

Per environment step: ``act`` (epsilon-greedy), ``observe`` (sort each transition into the
regular buffer or the SRMB), every ``train_freq`` steps one gradient step for every agent that
holds at least B experiences, the target networks copied every ``target_update`` steps; at the
end of each episode ``episode_updates`` more gradient steps (the paper's Algorithm 1, line 34).
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from services.common.actions import N_ACTIONS
from services.common.config import check, setting
from services.env.observe import ObsLayout, forbidden_moves
from services.uav import qnet
from services.uav.nstep import NStep
from services.uav.replay import Replay, SignificanceSorter
from services.uav.traffic import contested_moves
from services.uav.unstick import Unstick


@dataclass(frozen=True)
class DQNConfig:
    """The learner's hyperparameters (the paper's B, N, epsilon, gamma, phi, sigma and the rest)."""

    hidden: tuple = (64, 64)
    lr: float = setting(5e-4, 1e-8, 1.0)
    gamma: float = setting(0.95, 0.0, 1.0)
    batch_size: int = setting(64, 1, 65536, doc="B")
    train_freq: int = setting(4, 1, 1_000_000)
    target_update: int = setting(500, 1, 1_000_000_000, doc="N: steps between target copies")
    eps_start: float = setting(1.0, 0.0, 1.0)
    eps_end: float = setting(0.05, 0.0, 1.0)
    eps_decay_steps: int = setting(20_000, 1, 1_000_000_000, doc="steps from eps_start to eps_end")
    double: bool = False
    grad_clip: float = setting(10.0, 0.0, 1e9, doc="per-agent gradient norm; 0 = off")
    huber_delta: float = setting(1.0, 1e-6, 1e9)
    buffer_size: int = setting(5000, 1, 100_000_000, doc="regular buffer per agent")
    srmb_size: int = setting(2000, 1, 100_000_000, doc="SRMB per agent")
    phi: float = setting(0.75, 0.0, 1.0, doc="SRMB sorting parameter")
    phi_every: int = setting(0, 0, 1_000_000, doc="raise phi by delta every this many episodes (0: fixed)")
    sigma: float = setting(0.66, 0.0, 1.0, doc="share of each batch drawn from the SRMB")
    episode_updates: int = setting(1, 0, 10_000, doc="gradient steps at the end of each episode")
    replay_dtype: str = setting("float32", choices=("float32", "float16"))
    shield: bool = True  # never pick a move the observation shows blocked (acting and targets)
    srmb: bool = True  # False: plain DQN (the paper's DRL): no sorter, one regular buffer of both sizes
    common_init: bool = True  # every agent starts from one network (the paper's global model at episode 0)
    altitude_band: tuple = ()  # (lo, hi): head for the band, then stay in it (the camera's survey band)
    traffic: bool = False  # the traffic shield while acting (services/uav/traffic.py); not in the targets
    n_step: int = setting(1, 1, 100, doc="n-step returns (services/uav/nstep.py); 1 = the paper's one-step target")

    def __post_init__(self) -> None:
        check(self)
        from services.common.config import ConfigError

        if not self.hidden or not all(isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 65536
                                       for h in self.hidden):
            raise ConfigError(f"hidden: expected layer widths in [1, 65536], got {self.hidden!r}")
        if self.eps_end > self.eps_start:
            raise ConfigError(f"eps_end: {self.eps_end} is above eps_start {self.eps_start}")
        band = tuple(self.altitude_band)
        if band and not (len(band) == 2 and all(isinstance(z, int) and not isinstance(z, bool) for z in band)
                         and 1 <= band[0] <= band[1]):
            raise ConfigError(f"altitude_band: expected (lo, hi) with 1 <= lo <= hi, got {self.altitude_band!r}")
        object.__setattr__(self, "altitude_band", band)


class BatchedDQN:
    """A DQN learners, one per agent, for observations laid out as ``layout``."""

    def __init__(self, n_agents: int, layout: ObsLayout, size_z: int, cfg: DQNConfig, seed: int = 0,
                 init_seed: int | None = None, grid: tuple[int, int] | None = None) -> None:
        """``init_seed`` draws the initial networks from a generator of their own (UAV processes with
        different ``seed`` then still start from one common network); by default ``seed``'s stream.
        ``grid`` (X, Y): the world's ground size, which the traffic shield needs to read positions; a
        batch with it holds every UAV of one world (the in-process trainer), as the shield assumes."""
        if cfg.traffic and grid is None:
            from services.common.config import ConfigError

            raise ConfigError("traffic: the traffic shield needs every UAV of a world in one batch (dreus train), "
                              "not a UAV service's share of them")
        self.cfg, self.n_agents, self.layout, self.size_z = cfg, n_agents, layout, size_z
        self.grid = grid
        self.generator = torch.Generator().manual_seed(seed)
        self.sizes = qnet.layer_sizes(layout.size, tuple(cfg.hidden), N_ACTIONS)
        init_gen = self.generator if init_seed is None else torch.Generator().manual_seed(init_seed)
        init = qnet.init_params(1 if cfg.common_init else n_agents, self.sizes, init_gen)
        self.params = {k: v.expand(n_agents, *v.shape[1:]).clone().requires_grad_() for k, v in init.items()}
        self.target = {k: v.detach().clone() for k, v in self.params.items()}
        self.optimizer = torch.optim.Adam(self.params.values(), lr=cfg.lr, fused=True)
        # without the SRMB the regular buffer gets the SRMB's memory too, so both variants hold as much
        regular, srmb = (cfg.buffer_size, cfg.srmb_size) if cfg.srmb else (cfg.buffer_size + cfg.srmb_size, 1)
        # the forbidden moves of each next state are kept with it: computed once, not at every draw
        masked = cfg.shield or bool(cfg.altitude_band)
        self.replay = Replay(n_agents, regular, srmb, layout.size, getattr(torch, cfg.replay_dtype),
                             mask_width=N_ACTIONS if masked else 0)
        self._next_blocked: tuple[Tensor, Tensor] | None = None  # (the last next_obs seen, its mask)
        self.sigma = cfg.sigma if cfg.srmb else 0.0
        self.sorter = SignificanceSorter(layout, size_z, cfg.phi)
        self.unstick = Unstick(layout, self.generator)
        self.nstep = NStep(cfg.n_step, cfg.gamma) if cfg.n_step > 1 else None
        self.steps = 0  # environment steps seen
        self.updates = 0  # gradient steps taken
        self.experience = torch.zeros(n_agents)  # transitions seen per agent (FedAvg weights)
        self.local_training = True  # False under FedSGD: the agents only send gradients

    # ------------------------------------------------------------------ acting
    def blocked(self, obs: Tensor) -> Tensor | None:
        """(..., 11) moves never taken nor bootstrapped from: those the observation shows blocked
        (the shield) and those leaving the altitude band; None when neither is on."""
        return forbidden_moves(obs, self.layout, self.size_z, self.cfg.shield, self.cfg.altitude_band)

    def _traffic(self, obs: Tensor) -> Tensor:
        scale = torch.tensor([self.grid[0] - 1, self.grid[1] - 1, self.size_z - 1], dtype=obs.dtype).clamp(min=1)
        pos = torch.round(obs[:, self.layout.slices["position"]] * scale).long().numpy()
        return torch.from_numpy(contested_moves(pos, (*self.grid, self.size_z)))

    @property
    def epsilon(self) -> float:
        c = self.cfg
        frac = min(1.0, self.steps / c.eps_decay_steps)
        return c.eps_start + frac * (c.eps_end - c.eps_start)

    @torch.no_grad()
    def act(self, obs: Tensor, epsilon: float | None = None) -> Tensor:
        """Epsilon-greedy actions [A] for observations [A, D] (epsilon 0: greedy).

        With the shield on, both the greedy and the random choice are among the moves the
        observation does not show blocked, and a UAV whose last move was refused dodges at random
        (``Unstick``). Without it a greedy policy that overrates one refused move repeats it
        forever (the state does not change), which is what made early paper-preset checkpoints
        collide thousands of times an episode at epsilon 0.
        """
        eps = self.epsilon if epsilon is None else epsilon
        q = qnet.forward(self.params, obs.unsqueeze(1)).squeeze(1)
        cached = self._next_blocked
        # the trainer acts on the very tensor it passed to observe() as next_obs: its mask is known
        blocked = cached[1] if cached is not None and cached[0] is obs else self.blocked(obs)
        if self.cfg.traffic:  # acting only: a target's next state is judged without the others' positions
            blocked = self._traffic(obs) if blocked is None else blocked | self._traffic(obs)
        greedy = q.argmax(dim=1) if blocked is None else self.unstick.greedy(q, obs, blocked)
        if eps <= 0:
            return greedy
        explore = torch.rand(self.n_agents, generator=self.generator) < eps
        if blocked is None:
            random = torch.randint(0, N_ACTIONS, (self.n_agents,), generator=self.generator)
        else:
            random = torch.multinomial((~blocked).float(), 1, generator=self.generator).squeeze(1)
        return torch.where(explore, random, greedy)

    # ------------------------------------------------------------------ learning
    def observe(self, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor, done: Tensor,
                encounter: Tensor) -> dict[str, float]:
        """Store one transition per agent (with ``n_step``, the n-step one that ends here), then train if
        it is time. Returns training stats."""
        next_blocked = self.blocked(next_obs)
        self._next_blocked = None if next_blocked is None else (next_obs, next_blocked)
        stored = (obs, action, reward, next_obs, done, encounter)
        if self.nstep is not None:
            stored = self.nstep.push(*stored)  # an n-step transition ends at this next_obs too
        if stored is not None:
            obs, action, reward, next_obs, done, encounter = stored
            significant = self.sorter.significant(obs, encounter) if self.cfg.srmb else torch.zeros_like(encounter)
            self.replay.add(significant, obs, action, reward, next_obs, done, next_blocked)
        self.experience += 1
        self.steps += 1
        stats = {}
        if self.local_training and self.steps % self.cfg.train_freq == 0:
            stats = self.train_step()
        if self.steps % self.cfg.target_update == 0:
            self.sync_target()
        return stats

    def end_episode(self, episode: int) -> dict[str, float]:
        """The end-of-episode training pass, and phi raised on schedule."""
        stats = {}
        self.unstick.reset()
        if self.nstep is not None:
            self.nstep.reset()
        for _ in range(self.cfg.episode_updates if self.local_training else 0):
            stats = self.train_step()
        if self.cfg.phi_every and (episode + 1) % self.cfg.phi_every == 0:
            self.sorter.raise_phi()
        return stats

    def sync_target(self) -> None:
        with torch.no_grad():
            for k, v in self.params.items():
                self.target[k].copy_(v)

    @torch.no_grad()
    def next_values(self, next_obs: Tensor, blocked: Tensor | None = None) -> Tensor:
        """The bootstrap value [A, B] of next states [A, B, D]: the target network's value of the move
        the policy would take there, so with the shield (or a band) the max is over allowed moves
        only (Double DQN: the online network picks the move, the target values it). ``blocked``: the
        next states' forbidden moves where they are known (the replay keeps them), else computed."""
        next_target = qnet.forward(self.target, next_obs)
        if blocked is None:
            blocked = self.blocked(next_obs)
        if blocked is not None:  # the value of the next state is that of a move it would take
            next_target = next_target.masked_fill(blocked, -torch.inf)
        if not self.cfg.double:
            return next_target.max(dim=2).values
        online = qnet.forward(self.params, next_obs)
        if blocked is not None:
            online = online.masked_fill(blocked, -torch.inf)
        return next_target.gather(2, online.argmax(dim=2, keepdim=True)).squeeze(2)

    def _loss(self) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
        """Each agent's Huber loss on a fresh batch of its own replay: (per_agent, live, q, from_srmb)."""
        c = self.cfg
        live = self.replay.ready(c.batch_size)
        if not live.any():
            return None
        obs, action, reward, next_obs, done, from_srmb, next_blocked = self.replay.sample_with_masks(
            c.batch_size, self.sigma, self.generator)
        q = qnet.forward(self.params, obs).gather(2, action.unsqueeze(2)).squeeze(2)
        with torch.no_grad():
            y = reward + c.gamma ** c.n_step * (~done) * self.next_values(next_obs, next_blocked)
        per_agent = torch.nn.functional.huber_loss(q, y, reduction="none", delta=c.huber_delta).mean(dim=1)
        return per_agent, live, q, from_srmb

    def train_step(self, frozen: int = 0) -> dict[str, float]:
        """One gradient step for every agent with at least B experiences; layers below ``frozen`` keep
        their weights (FedMA's retraining above the layers already matched)."""
        out = self._loss()
        if out is None:
            return {}
        per_agent, live, q, from_srmb = out
        loss = (per_agent * live).sum()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for layer in range(frozen):  # no gradient: Adam leaves them exactly as they are
            self.params[f"w{layer}"].grad = self.params[f"b{layer}"].grad = None
        if self.cfg.grad_clip > 0:
            self._clip_per_agent(self.cfg.grad_clip)
        self.optimizer.step()
        self.updates += 1
        with torch.no_grad():
            return {"loss": per_agent[live].mean().item(), "q": q[live].mean().item(),
                    "srmb_share": from_srmb[live].float().mean().item(), "trained_agents": int(live.sum())}

    def gradients(self, batches: int) -> dict[str, Tensor]:
        """Each agent's gradient of its loss at its current network, averaged over ``batches`` fresh
        minibatches of its own replay (FedSGD's client computation); zero for agents not yet ready.
        Nothing is updated."""
        self.optimizer.zero_grad(set_to_none=True)
        for _ in range(batches):
            out = self._loss()
            if out is None:
                break
            per_agent, live, _, _ = out
            ((per_agent * live).sum() / batches).backward()
        grads = {k: (v.grad.detach().clone() if v.grad is not None else torch.zeros_like(v))
                 for k, v in self.params.items()}
        self.optimizer.zero_grad(set_to_none=True)
        return grads

    def _clip_per_agent(self, max_norm: float) -> None:
        grads = [p.grad for p in self.params.values() if p.grad is not None]
        norms = torch.stack([torch.linalg.vector_norm(g.flatten(1), dim=1) for g in grads])
        scale = (max_norm / (torch.linalg.vector_norm(norms, dim=0) + 1e-6)).clamp(max=1.0)
        for g in grads:
            g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))

    # ------------------------------------------------------------------ models and state
    def load_params(self, params: dict[str, Tensor]) -> None:
        """Adopt new weights (e.g. the global model broadcast after aggregation); Adam state is kept."""
        with torch.no_grad():
            for k, v in params.items():
                self.params[k].copy_(v)

    def state(self, with_replay: bool = True) -> dict:
        out = {"params": {k: v.detach().clone() for k, v in self.params.items()},
               "target": {k: v.clone() for k, v in self.target.items()},
               "optimizer": copy.deepcopy(self.optimizer.state_dict()),  # no aliasing of live moments
               "generator": self.generator.get_state(),
               "steps": self.steps, "updates": self.updates, "experience": self.experience.clone(),
               "phi": self.sorter.phi, "config": asdict(self.cfg)}
        if with_replay:
            out["replay"] = self.replay.state()
        return out

    def load_state(self, state: dict) -> None:
        self.load_params(state["params"])
        for k, v in state["target"].items():
            self.target[k].copy_(v)
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.steps, self.updates = state["steps"], state["updates"]
        self.experience = state["experience"].clone()
        self.sorter.phi = state["phi"]
        if "replay" in state:
            self.replay.load_state(state["replay"])
            if self.replay.next_blocked is not None and "next_blocked" not in state["replay"]:
                self.replay.next_blocked = self.blocked(self.replay.next_obs)  # saved before masks were kept
