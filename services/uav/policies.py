"""Baseline swarm policies: the yardsticks a learned policy has to beat.

All three act on observations only (the same vectors a DQN sees, plus the scenario's geometry),
so they run unchanged in the trainer and in a UAV process. Each is vectorised over the batch.

- ``random``: uniform over the 11 actions.
- ``greedy``: climbs to a survey altitude, then heads where the shared reward map (egocentric
  window, then the coarse summary) holds the most value, avoiding cubes its observation shows
  blocked. Ties are broken by seeded noise so that neighbours do not move in lock-step. Where the
  observation holds the look map (``look_window``), greedy reads it too: it also heads where the
  cameras' looks so far were few or far (``LOOK_WEIGHT``), so that it sees the same map a learner does.
- ``lawnmower``: the ground is split into one rectangle per UAV (more UAVs than rectangles share
  them), each swept in a boustrophedon whose lanes are as far apart as one pass covers: the top
  level's camera footprint under the "seen" rule, one cell under the paper's "visited" rule.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from services.common.actions import DELTAS, HOVER, N_ACTIONS
from services.env.config import WorldConfig
from services.env.observe import ObsLayout, blocked_moves, forbidden_moves
from services.uav.traffic import contested_moves


class Policy(Protocol):
    def reset(self, seed: int | None = None) -> None: ...
    def act(self, obs: np.ndarray) -> np.ndarray: ...


def traffic_moves(obs: np.ndarray, layout: ObsLayout, cfg: WorldConfig) -> np.ndarray:
    """(A, 11) the moves the traffic shield forbids for a batch holding one world's UAVs."""
    return contested_moves(_positions(obs, layout, cfg), (cfg.size_x, cfg.size_y, cfg.size_z))


def _positions(obs: np.ndarray, layout: ObsLayout, cfg: WorldConfig) -> np.ndarray:
    scale = np.maximum(np.array([cfg.size_x, cfg.size_y, cfg.size_z]) - 1, 1)
    return np.rint(obs[:, layout.slices["position"]] * scale).astype(np.intp)


class RandomPolicy:
    def __init__(self, cfg: WorldConfig, seed: int | None = 0) -> None:
        self.cfg = cfg
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.integers(0, N_ACTIONS, size=len(obs))


def survey_altitude(cfg: WorldConfig) -> int:
    """The altitude that maximises footprint area times detection probability at the footprint edge."""
    z = np.arange(1, cfg.size_z)
    half = np.array([cfg.camera_half(int(h)) for h in z], dtype=float)
    edge = np.sqrt(2 * half**2 + z**2)
    gain = (2 * half + 1) ** 2 * cfg.detect_p_max * np.exp(-cfg.detect_decay * (edge - 1))
    return int(z[np.argmax(gain)])


def shielded(obs: np.ndarray, layout: ObsLayout, cfg: WorldConfig, traffic: bool) -> np.ndarray:
    """(A, 11) the moves a heuristic never takes: those its observation shows blocked, and with
    ``traffic`` those the traffic shield forbids (``services.uav.traffic``)."""
    blocked = blocked_moves(obs, layout)
    return blocked | traffic_moves(obs, layout, cfg) if traffic else blocked


#: greedy's weight on the look map's window against the reward map's (both in [0, 1] a cell),
#: chosen on training seeds 0-4 of the paper preset at 50 UAVs (see the levers report)
LOOK_WEIGHT = 1.0


class GreedyPolicy:
    def __init__(self, cfg: WorldConfig, seed: int | None = 0, traffic: bool = False,
                 look_weight: float = LOOK_WEIGHT) -> None:
        self.cfg, self.layout, self.traffic = cfg, ObsLayout.of(cfg), traffic
        self.altitude = survey_altitude(cfg)
        self.look_weight = look_weight
        # how much each window cell / summary block counts toward each of the 11 moves
        self._w_window = self._square_weights(cfg.reward_window)
        self._w_looks = self._square_weights(cfg.look_window)
        C = cfg.summary_cells
        self._block_xy = (np.arange(C) + 0.5) / C  # block centres as fractions of the grid
        self.reset(seed)

    @classmethod
    def _square_weights(cls, half: int) -> np.ndarray:
        o = np.arange(-half, half + 1)
        ox, oy = (g.ravel() for g in np.meshgrid(o, o, indexing="ij"))
        return cls._direction_weights(ox, oy)

    @staticmethod
    def _direction_weights(ox: np.ndarray, oy: np.ndarray) -> np.ndarray:
        d = DELTAS[:, :2].astype(float)
        dist = np.hypot(ox, oy)
        cos = (d @ np.stack([ox, oy])) / np.maximum(np.linalg.norm(d, axis=1)[:, None] * dist, 1e-9)
        w = np.clip(cos, 0, None) ** 2 / np.maximum(dist, 1.0)
        w[np.linalg.norm(d, axis=1) == 0] = 0.0
        return w  # (11, cells)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        cfg, parts = self.cfg, self.layout.unflatten(obs)
        pos = _positions(obs, self.layout, cfg)
        score = np.clip(parts["window"], 0, None) @ self._w_window.T
        if "looks" in parts and self.look_weight:
            score = score + self.look_weight * (np.clip(parts["looks"], 0, None) @ self._w_looks.T)
        # far-away work: blocks of the summary, seen from the UAV's position
        C = cfg.summary_cells
        bx = self._block_xy[None, :] * cfg.size_x - pos[:, 0, None]  # (A, C)
        by = self._block_xy[None, :] * cfg.size_y - pos[:, 1, None]
        ox = np.repeat(bx, C, axis=1)
        oy = np.tile(by, (1, C))
        d = DELTAS[:, :2].astype(float)
        dist = np.maximum(np.hypot(ox, oy), 1.0)
        cos = (ox[:, None, :] * d[None, :, 0, None] + oy[:, None, :] * d[None, :, 1, None]) / (
            dist[:, None, :] * np.maximum(np.linalg.norm(d, axis=1), 1e-9)[None, :, None])
        far = (np.clip(cos, 0, None) ** 2 / dist[:, None, :] * np.clip(parts["summary"], 0, None)[:, None, :])
        score = score + 0.5 * far.sum(-1) + 1e-3 * self.rng.random(score.shape)
        score[:, [0, 1]] = -np.inf  # vertical moves are decided by altitude below
        blocked = shielded(obs, self.layout, cfg, self.traffic)
        score[blocked] = -np.inf
        actions = np.argmax(score, axis=1)
        actions[~np.isfinite(score.max(axis=1))] = HOVER
        z = pos[:, 2]
        actions = np.where((z < self.altitude) & ~blocked[:, 0], 0, actions)
        actions = np.where((z > self.altitude) & ~blocked[:, 1], 1, actions)
        return actions


def _split(n: int, X: int, Y: int) -> tuple[int, int]:
    """Rows x columns of rectangles, at least n of them, as square as the grid allows."""
    best = None
    for rows in range(1, n + 1):
        cols = math.ceil(n / rows)
        if rows > X or cols > Y:
            continue
        waste = abs((X / rows) - (Y / cols)) + (rows * cols - n)
        if best is None or waste < best[0]:
            best = (waste, rows, cols)
    if best is None:  # more UAVs than cells along an axis: one rectangle per cell, shared
        return min(X, n), min(Y, math.ceil(n / min(X, n)))
    return best[1], best[2]


class LawnmowerPolicy:
    def __init__(self, cfg: WorldConfig, seed: int | None = 0, traffic: bool = False) -> None:
        self.cfg, self.layout, self.traffic = cfg, ObsLayout.of(cfg), traffic
        # under the "seen" rule the top level's footprint sets the lane spacing; under "visited" a pass
        # covers one cell whatever the altitude, so it flies at the camera's best survey altitude
        self.altitude = (max(1, cfg.size_z - 1 if cfg.footprint_slope > 0 else 1) if cfg.coverage_rule == "seen"
                         else survey_altitude(cfg))
        half = cfg.coverage_half(self.altitude)
        lane = 2 * half + 1
        rows, cols = _split(cfg.uavs, cfg.size_x, cfg.size_y)
        xs = np.linspace(0, cfg.size_x, rows + 1).astype(int)
        ys = np.linspace(0, cfg.size_y, cols + 1).astype(int)
        paths = []
        for i in range(cfg.uavs):
            r, c = divmod(i % (rows * cols), cols)
            x_lanes = list(range(xs[r] + half, xs[r + 1], lane)) or [(xs[r] + xs[r + 1] - 1) // 2]
            x_lanes[-1] = min(x_lanes[-1], xs[r + 1] - 1)
            y_lo, y_hi = ys[c] + min(half, ys[c + 1] - ys[c] - 1), max(ys[c + 1] - 1 - half, ys[c])
            path = []
            for k, x in enumerate(x_lanes):
                path += [(x, y_lo), (x, y_hi)] if k % 2 == 0 else [(x, y_hi), (x, y_lo)]
            paths.append(path)
        longest = max(len(p) for p in paths)
        self.waypoints = np.array([p + p[-1:] * (longest - len(p)) for p in paths], dtype=np.intp)
        self.lengths = np.array([len(p) for p in paths])
        self.reset(seed)

    STALL_STEPS = 4  # steps without getting closer to a waypoint after which it is given up

    def reset(self, seed: int | None = None) -> None:
        self.pointer = np.zeros(self.cfg.uavs, dtype=np.intp)
        self.best = np.full(self.cfg.uavs, np.iinfo(np.intp).max)  # closest approach to the waypoint
        self.stall = np.zeros(self.cfg.uavs, dtype=np.intp)
        self.rng = np.random.default_rng(seed)
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def act(self, obs: np.ndarray) -> np.ndarray:
        pos = _positions(obs, self.layout, self.cfg)
        rows = np.arange(len(obs))
        target = self.waypoints[rows, self.pointer]
        gap = np.abs(pos[:, :2] - target).max(axis=1)
        self.stall = np.where(gap < self.best, 0, self.stall + 1)
        self.best = np.minimum(gap, self.best)
        # a waypoint under a tall building (or behind a crowd) cannot be reached: move on to the next
        reached = (gap == 0) | (self.stall >= self.STALL_STEPS)
        self.pointer = np.where(reached, (self.pointer + 1) % self.lengths, self.pointer)
        self.best[reached], self.stall[reached] = np.iinfo(np.intp).max, 0
        target = np.concatenate([self.waypoints[rows, self.pointer],
                                 np.full((len(obs), 1), self.altitude)], axis=1)
        blocked = shielded(obs, self.layout, self.cfg, self.traffic)
        actions = steer(pos, target, blocked, self.rng)
        if self._last is not None:  # a move refused last step (two UAVs wanted one cube): dodge at random
            last_pos, last_action = self._last
            stuck = (pos == last_pos).all(axis=1) & (last_action != HOVER)
            if stuck.any():
                dodge = np.where(blocked[stuck], -1.0, self.rng.random((int(stuck.sum()), N_ACTIONS)))
                actions[stuck] = np.argmax(dodge, axis=1)
        self._last = (pos, actions)
        return actions


def steer(pos: np.ndarray, target: np.ndarray, blocked: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The unblocked action that brings each UAV closest to its target (altitude first)."""
    nxt = pos[:, None, :] + DELTAS[None, :, :]
    gap = np.abs(target[:, None, :] - nxt)
    cost = gap[..., :2].max(-1) + gap[..., :2].sum(-1) * 0.01 + 4.0 * gap[..., 2]
    cost = cost + 1e-3 * rng.random(cost.shape)
    cost[blocked] = np.inf
    return np.argmin(cost, axis=1)


class DQNPolicy:
    """A trained swarm from a model checkpoint, acting greedily (epsilon 0).

    With ``shield`` (the default, as for the learner and the baselines) the argmax is over the
    moves the observation does not show blocked; ``traffic`` also removes the moves the traffic
    shield forbids (an acting-time filter: the network learned without it); ``clearance`` > 0 keeps
    out of cubes next to debris when a safe move is within that margin of Q (``services.uav.clearance``).
    """

    def __init__(self, cfg: WorldConfig, checkpoint: str, seed: int | None = 0, shield: bool = True,
                 traffic: bool = False, clearance: float = 0.0) -> None:
        import torch

        from services.uav import qnet
        from services.uav.clearance import clearance as clearance_shield
        from services.uav.model_file import load_policy
        from services.uav.unstick import Unstick

        self._torch, self._qnet = torch, qnet
        self.params, self.band = load_policy(checkpoint, cfg)  # the band it learned under, if any
        self.layout, self.shield, self.size_z = ObsLayout.of(cfg), shield, cfg.size_z
        self.cfg, self.traffic, self.clearance, self._clearance_shield = cfg, traffic, clearance, clearance_shield
        self.unstick = Unstick(self.layout, torch.Generator().manual_seed(seed or 0))

    def reset(self, seed: int | None = None) -> None:
        self.unstick.reset()
        if seed is not None:
            self.unstick.generator.manual_seed(seed)

    def act(self, obs: np.ndarray) -> np.ndarray:
        with self._torch.no_grad():
            obs_t = self._torch.from_numpy(obs)
            q = self._qnet.forward(self.params, obs_t.unsqueeze(1)).squeeze(1)
            blocked = forbidden_moves(obs_t, self.layout, self.size_z, self.shield, self.band)
            if self.traffic:
                blocked = blocked | self._torch.from_numpy(traffic_moves(obs, self.layout, self.cfg))
            if not self.shield:
                return (q if blocked is None else q.masked_fill(blocked, -self._torch.inf)).argmax(dim=1).numpy()
            if self.clearance:
                blocked = self._clearance_shield(q, blocked, obs_t, self.layout, self.size_z, self.clearance)
            return self.unstick.greedy(q, obs_t, blocked).numpy()


POLICIES = {"random": RandomPolicy, "greedy": GreedyPolicy, "lawnmower": LawnmowerPolicy}


def make_policy(name: str, cfg: WorldConfig, seed: int | None = 0, checkpoint: str | None = None,
                traffic: bool = False, clearance: float = 0.0) -> Policy:
    """A baseline by name, or the trained swarm of ``checkpoint`` when name is 'dqn'; ``traffic``
    adds the traffic shield (``services.uav.traffic``) to greedy, lawnmower and the swarm,
    ``clearance`` the clearance shield's margin (``services.uav.clearance``) to the swarm."""
    if name == "dqn":
        if not checkpoint:
            raise ValueError("policy: 'dqn' needs a checkpoint")
        return DQNPolicy(cfg, checkpoint, seed, traffic=traffic, clearance=clearance)
    if clearance:
        raise ValueError(f"policy: the clearance shield is for a trained swarm (it reads Q values), not {name}")
    if name not in POLICIES:
        raise ValueError(f"policy: unknown {name!r} (known: {', '.join(POLICIES)}, dqn)")
    if traffic and name == "random":
        raise ValueError("policy: the traffic shield is for greedy, lawnmower and dqn, not random")
    return POLICIES[name](cfg, seed, traffic=traffic) if traffic else POLICIES[name](cfg, seed)
