"""The disaster world: a seeded, vectorised voxel simulation of a UAV swarm over a damaged area.

``World`` is the batched array API that trainers use: ``reset(seed) -> (obs[A, D], info)`` and
``step(actions[A]) -> (obs, rewards[A], terminated[A], truncated[A], info)``, with no per-agent
dicts and no Python loop over UAVs, survivors or debris in ``step``. The PettingZoo wrapper and
the env service sit on top of it.

One step, in order:
1. UAVs move. A move is refused (the UAV stays, and pays ``r_s / RPR``) when it would leave the
   grid or touch the ground, enter a building or a debris cube, enter a cube another UAV occupied
   at the start of the step, or enter the same cube as another UAV's move. The "occupied at the
   start" rule also forbids swaps and tailgating; in exchange, conflicts resolve in one pass.
2. Debris moves one cube in a random 3D direction (or stays), never into buildings or out of the
   grid. Debris that lands on a UAV strikes it (another penalty). Debris and survivors move
   independently of what the UAVs do, so one seed gives every policy the same world to search.
3. Survivors walk (``mobility.SurvivorMobility``).
4. Ground cells are covered. Under the paper's rule (``coverage_rule: visited``) the cell below each
   UAV is visited: its UAV (the lowest, when several hover over one cell) collects the cell's
   reward-map value and the map resets to 0 there. Under ``seen`` every cell in a camera footprint
   counts as covered instead, and is credited the same way.
5. Cameras look down. Each ground cell in some footprint is seen by one UAV (the lowest, then the
   highest index): the first look at a building's roof pays its damage-assessment reward; survivors
   in the cell are detected with a probability that falls with their distance to that UAV's camera.
   What is seen (detection, assessment) is apart from what is visited (coverage, map reward). With
   ``look_window`` on, each seen cell's look map (the chance that a survivor there is still missed)
   is multiplied by the chance that this look missed.

The ground reward map is stored lazily as the step of last coverage (``value = t - stamp``), so the
"+1 on every cell each step" costs nothing and no per-step work grows with the grid's area.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from services.common.actions import DELTAS, HOVER, check_actions
from services.common.config import ConfigError
from services.env import layout as lay
from services.env.config import WorldConfig
from services.env.geometry import Geometry
from services.env.metrics import EpisodeStats
from services.env.mobility import SurvivorMobility, load_mobility_params
from services.env.observe import BOUNDARY, BUILDING, DEBRIS, SURVIVOR, UAV, ObsLayout, build_observations
from services.env.views import WorldView

NEVER = np.float32(1e12)  # stamp of cells that are not free ground: their value is hugely negative
# collision kind (index into COLLISION_KINDS) of a refused move, from the bits of the cube it entered
_KIND_OF_BITS = np.zeros(32, dtype=np.int8)
for _bits in range(1, 32):
    _KIND_OF_BITS[_bits] = next((k for k, b in ((1, BOUNDARY), (2, BUILDING), (3, DEBRIS), (4, UAV))
                                 if _bits & b), 0)
_DEBRIS_DELTAS = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)


def episode_seed(seed: int, episode: int) -> int:
    """The world seed of episode ``episode`` of a run seeded ``seed``: a pure function of both, so
    a resumed run, or the env service, meets exactly the worlds an uninterrupted run would."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


class World:
    """``n_envs`` independent disaster areas, each with ``config.uavs`` UAVs, stepped as one batch.

    With the default ``n_envs=1`` this is one world. A batch of E worlds shares one array program,
    so the fixed cost of a step (numpy call overhead, survivors, debris) is paid once for all of
    them: it is how several seeds are run at once. Agents are numbered world by world
    (``agent = e * uavs + i``); positions are local to each world. Layouts come from per-world
    seeds; the per-step randomness (debris, survivors, detections) is one stream for the batch, so
    a batch is reproducible from its seed but world e of a batch is not the same as a lone world.
    """

    def __init__(self, config: WorldConfig, seed: int | None = None, n_envs: int = 1,
                 obs_buffer: np.ndarray | None = None) -> None:
        """``obs_buffer``: an (N, D) float32 array that observations are written into and returned as
        (e.g. shared memory read by another process); by default each step returns a new array."""
        if not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs: expected a positive integer, got {n_envs!r}")
        cfg = self.cfg = config
        self.n_envs, self.uavs_per_env = n_envs, cfg.uavs
        self.n_agents = n_envs * cfg.uavs
        self.agent_env = np.repeat(np.arange(n_envs), cfg.uavs)
        self.layout = ObsLayout.of(cfg)
        if obs_buffer is not None and (obs_buffer.shape != (self.n_agents, self.layout.size)
                                       or obs_buffer.dtype != np.float32):
            raise ValueError(f"obs_buffer: expected float32 ({self.n_agents}, {self.layout.size}), "
                             f"got {obs_buffer.dtype} {obs_buffer.shape}")
        self._obs_buffer = obs_buffer
        self.radius_by_z = np.floor(np.arange(cfg.size_z) * cfg.footprint_slope + 1e-9).astype(np.intp)
        geo = self.geo = Geometry(cfg.size_x, cfg.size_y, cfg.size_z,
                                  ground_pad=max(int(self.radius_by_z[-1]), cfg.reward_window, cfg.look_window))
        self._agent_voff = self.agent_env * geo.vol_size
        self._agent_goff = self.agent_env * geo.ground_size
        self._cube_off = geo.cube_offsets(cfg.layers)
        # footprint offsets of every altitude, concatenated: altitude z uses
        # _foot_all[_foot_start[z]:_foot_start[z] + _foot_count[z]]
        foot_off, cheb = geo.square_offsets(int(self.radius_by_z[-1]))
        per_z = [foot_off[cheb <= r] for r in self.radius_by_z]
        self._foot_all = np.concatenate(per_z)
        self._foot_count = np.array([len(o) for o in per_z], dtype=np.intp)
        self._foot_start = np.cumsum(self._foot_count) - self._foot_count
        # squared distance from a camera at altitude z to each footprint cell, less z^2
        foot_dx, foot_dy = np.divmod(foot_off + int(self.radius_by_z[-1]) * (geo.ground_strides[0] + 1),
                                     geo.ground_strides[0])
        foot_h2 = (foot_dx - self.radius_by_z[-1]) ** 2 + (foot_dy - self.radius_by_z[-1]) ** 2
        self._foot_h2 = np.concatenate([foot_h2[cheb <= r] for r in self.radius_by_z]).astype(np.float64)
        self._arange = np.arange(self.n_agents * int(self._foot_count.max()), dtype=np.intp)
        self._move_off = DELTAS @ geo.vol_strides
        self._debris_off = _DEBRIS_DELTAS @ geo.vol_strides
        self.value_scale = 1.0 / (cfg.initial_cell_reward + cfg.max_steps)
        self._pos_scale = (1.0 / np.maximum(np.array([cfg.size_x, cfg.size_y, cfg.size_z]) - 1, 1)
                           ).astype(np.float32)
        self._mobility = load_mobility_params(cfg.mobility_params or None)[cfg.disaster]
        if self._mobility.speed_mps > cfg.uav_speed_mps:
            raise ConfigError(f"step_s: survivors walk {self._mobility.speed_mps} m/s ({cfg.disaster}), faster than a "
                              f"UAV's {cfg.uav_speed_mps:.3g} m/s (cell_m / step_s = {cfg.cell_m} / {cfg.step_s})")
        self._seeds = np.random.SeedSequence(seed)
        self.report_cells = False  # set by the env service: step() then fills covered_now
        self.covered_now = np.zeros(0, dtype=np.intp)
        self.t = -1  # no episode yet

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode in every world. The same seed gives the same episodes, step for step.

        Without a seed, the next episode of the sequence started by the last seed is used.
        """
        if seed is not None:
            self._seeds = np.random.SeedSequence(seed)
        cfg, geo, E = self.cfg, self.geo, self.n_envs
        streams = [np.random.Generator(np.random.PCG64(s)) for s in self._seeds.spawn(1)[0].spawn(E + 3)]
        layout_rngs, (debris_rng, survivor_rng, self._detect_rng) = streams[:E], streams[E:]
        self._debris_rng = debris_rng
        self.env_buildings = [lay.place_buildings(cfg, r) for r in layout_rngs]
        spawned = [lay.spawn_positions(cfg, b.height_map, r) for b, r in zip(self.env_buildings, layout_rngs,
                                                                            strict=True)]
        heights = np.stack([b.height_map for b in self.env_buildings])
        counts = np.array([len(b) for b in self.env_buildings])
        first_id = np.cumsum(counts) - counts
        id_maps = np.stack([np.where(b.id_map >= 0, b.id_map + f, -1)
                            for b, f in zip(self.env_buildings, first_id, strict=True)])
        self.severity = np.concatenate([b.severity for b in self.env_buildings]).astype(np.intp)
        self.building_env = np.repeat(np.arange(E), counts)

        code = np.full((E, *geo.vol_shape), BOUNDARY, dtype=np.uint8)
        inner = geo.interior_vol(code)
        inner[..., 1:] = 0
        levels = np.arange(cfg.size_z)
        inner[(levels >= 1) & (levels <= heights[..., None])] = BUILDING
        self.code = code.ravel()
        self.pos = np.concatenate([u for u, _ in spawned])
        self._uav_v = geo.vol_index(self.pos) + self._agent_voff
        self.code[self._uav_v] |= UAV
        debris = np.concatenate([d for _, d in spawned])
        self._debris_env = np.repeat(np.arange(E), cfg.debris)
        self._debris_v = geo.vol_index(debris) + self._debris_env * geo.vol_size
        self.code[self._debris_v] |= DEBRIS

        blocked = id_maps >= 0
        self.mobility = SurvivorMobility(self._mobility, cfg.survivors, blocked, cfg.cell_m, cfg.step_s,
                                         survivor_rng)
        self.survivor_env = self.mobility.area
        self._surv_voff = geo.vol_origin + self.survivor_env * geo.vol_size
        self._surv_goff = geo.ground_origin + self.survivor_env * geo.ground_size
        self._surv_v = self.mobility.cells @ geo.vol_strides[:2] + self._surv_voff
        self.code[self._surv_v] |= SURVIVOR

        self.stamp = np.full((E, *geo.ground_shape), NEVER, dtype=np.float32)
        geo.interior_ground(self.stamp)[~blocked] = -cfg.initial_cell_reward
        q, W = geo.ground_pad, cfg.reward_window
        self._stamp_windows = sliding_window_view(self.stamp, (2 * W + 1, 2 * W + 1), axis=(1, 2)
                                                  )[:, q - W:, q - W:]
        self.stamp = self.stamp.ravel()
        self.looks = None  # the padded look maps, when observed or rewarded
        self._looked = np.zeros(self.n_agents)  # the look map each UAV removed this step
        if cfg.look_window or cfg.look_reward:
            self.looks = np.full((E, *geo.ground_shape), -1.0, dtype=np.float32)
            geo.interior_ground(self.looks)[~blocked] = 1.0
            V = cfg.look_window
            self._look_windows = sliding_window_view(self.looks, (2 * V + 1, 2 * V + 1), axis=(1, 2)
                                                     )[:, q - V:, q - V:]
            self.looks = self.looks.ravel()
        self._owner = np.full(self.stamp.shape, -1, dtype=np.int64)
        self._building_g = np.full(self.stamp.shape, -1, dtype=np.int32)
        geo.interior_ground(self._building_g)[:] = id_maps
        C = cfg.summary_cells
        local_block = ((np.arange(cfg.size_x) * C // cfg.size_x)[:, None] * C
                       + (np.arange(cfg.size_y) * C // cfg.size_y)[None, :])
        blocks = local_block + (np.arange(E) * C * C)[:, None, None]
        self._block_g = np.zeros(self.stamp.shape, dtype=np.int16 if E * C * C < 2**15 else np.int32)
        geo.interior_ground(self._block_g)[:] = blocks
        self._block_free = np.bincount(blocks[~blocked], minlength=E * C * C).astype(np.float64)
        self._block_stamp = -cfg.initial_cell_reward * self._block_free
        self.n_free = (~blocked).sum(axis=(1, 2))

        self.assessed = np.zeros(len(self.severity), dtype=bool)
        self.detected = np.zeros(len(self.survivor_env), dtype=bool)
        self._last_rewarded = np.full(len(self.survivor_env), -np.iinfo(np.int64).max // 2, dtype=np.int64)
        self._visited = np.zeros((self.n_agents, cfg.size_x * cfg.size_y), dtype=bool)
        self.stats = EpisodeStats.start(self.agent_env, self.n_free, cfg.survivors, counts)
        self._mark_visited()
        self.t = 0
        return self._observe(), {"t": 0}

    # ------------------------------------------------------------------ step
    def step(self, actions: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Advance the world one step for all UAVs at once. See the module docstring for the order."""
        if self.t < 0 or self.t >= self.cfg.max_steps:
            raise RuntimeError("step() called outside an episode: call reset() first")
        a = check_actions(actions, self.n_agents)
        kind = self._move_uavs(a)
        strikes = self._move_debris()
        self._move_survivors()
        ground, assess, ids_assessed, assessed_by = self._look_down()
        det_reward, detections = self._detect()
        self.t += 1

        ground *= self.cfg.ground_reward_scale
        looked = self.cfg.look_reward * self._looked  # zeros without a look reward
        penalty = ((kind > 0) + strikes) * self.cfg.collision_penalty
        rewards = ground + assess + det_reward + looked - penalty
        self.stats.add_step(rewards, kind, strikes, self.survivor_env, detections,
                            self.building_env[ids_assessed])
        self._mark_visited()
        over = self.t >= self.cfg.max_steps
        info = {"t": self.t, "collisions": kind, "strikes": strikes, "detections": detections,
                "assessed": ids_assessed, "assessed_by": assessed_by,
                "reward_parts": {"ground": ground, "assessment": assess, "survivor": det_reward, "looks": looked,
                                 "penalty": penalty}}
        if over:
            info["metrics"] = self.metrics()
        truncated = np.full(self.n_agents, over)
        return self._observe(), rewards, np.zeros(self.n_agents, dtype=bool), truncated, info

    def _move_uavs(self, a: np.ndarray) -> np.ndarray:
        old = self._uav_v
        prop = old + self._move_off[a]
        bits = self.code[prop] & (BOUNDARY | BUILDING | DEBRIS | UAV)
        bits[a == HOVER] = 0  # a hovering UAV "enters" its own cube
        kind = _KIND_OF_BITS[bits]
        tgt = np.where(kind == 0, prop, old)
        order = np.argsort(tgt, kind="stable")
        same = tgt[order[1:]] == tgt[order[:-1]]
        if same.any():  # two moves into one free cube: both refused
            clash = np.zeros(self.n_agents, dtype=bool)
            clash[order[1:][same]] = True
            clash[order[:-1][same]] = True
            clash &= tgt != old
            kind[clash] = 4
            tgt = np.where(clash, old, tgt)
        moved = kind == 0
        self.pos = self.pos + DELTAS[a] * moved[:, None]
        self.code[old] &= ~np.uint8(UAV)
        self.code[tgt] |= UAV
        self._uav_v = tgt
        return kind

    def _move_debris(self) -> np.ndarray:
        n = len(self._debris_v)
        rng = self._debris_rng
        # one uniform draw per cube decides both whether it moves and where (13 = stay)
        p = self.cfg.debris_move_prob
        u = rng.random(n)
        direction = np.where(u < p, np.minimum(u * (27.0 / max(p, 1e-12)), 26).astype(np.intp), 13)
        prop = self._debris_v + self._debris_off[direction]
        stay = (self.code[prop] & (BOUNDARY | BUILDING)) > 0
        self.code[self._debris_v] &= ~np.uint8(DEBRIS)
        self._debris_v = np.where(stay, self._debris_v, prop)
        self.code[self._debris_v] |= DEBRIS
        return ((self.code[self._uav_v] & DEBRIS) > 0).astype(np.float64)

    def _move_survivors(self) -> None:
        self.mobility.step()
        self.code[self._surv_v] &= ~np.uint8(SURVIVOR)
        self._surv_v = self.mobility.cells @ self.geo.vol_strides[:2] + self._surv_voff
        self.code[self._surv_v] |= SURVIVOR

    def _look_down(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Credit footprint cells to UAVs; return ground value and assessment reward per UAV, and the
        buildings assessed for the first time with the UAV that assessed each."""
        A, t = self.n_agents, self.t
        # the lowest UAV writes last and owns shared cells (a stable int8 sort is a radix sort)
        order = np.argsort((self.cfg.size_z - self.pos[:, 2]).astype(np.int8), kind="stable")
        z = self.pos[order, 2]
        count = self._foot_count[z]
        first = np.cumsum(count) - count
        uav = np.repeat(order, count)  # cells are grouped by UAV, in `order`
        k = self._arange[:uav.size] - np.repeat(first - self._foot_start[z], count)
        cells = np.repeat(self._uav_g_of(order), count) + self._foot_all[k]
        key = uav + t * A
        self._owner[cells] = key
        won = self._owner[cells] == key
        value = t - self.stamp[cells]
        if self.cfg.coverage_rule == "seen":
            ground = np.empty(A)
            ground[order] = self._cover(cells, won, value, first)
        else:  # the cell below each UAV; the lowest UAV over a cell comes last in `order`
            below = self._uav_g_of(order)
            _, from_end = np.unique(below[::-1], return_index=True)
            lowest = A - 1 - from_end
            won_below = np.zeros(A, dtype=bool)
            won_below[lowest] = True
            ground = np.empty(A)
            ground[order] = self._cover(below, won_below, t - self.stamp[below], np.arange(A))
        if self.looks is not None:
            seen = won & (value >= 0)
            self._looked = self._update_looks(cells[seen], z.repeat(count)[seen], k[seen], uav[seen])
        roof = np.flatnonzero(won & (value < 0))
        if not roof.size:
            return ground, np.zeros(A), roof, roof
        bid = self._building_g[cells[roof]]
        fresh = bid >= 0
        bid, by = bid[fresh], uav[roof[fresh]]
        fresh = ~self.assessed[bid]
        bid, first = np.unique(bid[fresh], return_index=True)
        by = by[fresh][first]
        self.assessed[bid] = True
        rewards = np.asarray(self.cfg.assessment_rewards)[self.severity[bid]]
        return ground, np.bincount(by, weights=rewards, minlength=A), bid, by

    def _update_looks(self, cells: np.ndarray, z: np.ndarray, k: np.ndarray, uav: np.ndarray) -> np.ndarray:
        """Multiply the look map of free ground ``cells`` (distinct: one look each) by the chance that
        the look missed, the camera at altitude ``z`` and the cell at footprint offset ``k``. Returns
        the map each UAV (``uav`` per cell) removed: what ``look_reward`` pays (else zeros, not computed)."""
        d = np.sqrt(self._foot_h2[k] + z.astype(np.float64) ** 2)
        p = np.minimum(self.cfg.detect_p_max * np.exp(-self.cfg.detect_decay * (d - 1.0)), 1.0)
        before = self.looks[cells]
        self.looks[cells] = before * (1.0 - p).astype(np.float32)
        if not self.cfg.look_reward:
            return self._looked
        return np.bincount(uav, weights=before * p, minlength=self.n_agents)

    def _cover(self, cells: np.ndarray, won: np.ndarray, value: np.ndarray, first: np.ndarray) -> np.ndarray:
        """Cover ground ``cells`` (grouped by UAV, group g starting at ``first[g]``): each free cell's
        map value goes to the UAV that ``won`` it, and its stamp becomes t + 1. Returns the value per group."""
        t = self.t
        collect = won & (value >= 0)
        gain = np.where(collect, value, 0)
        per_group = np.add.reduceat(gain, first) if len(cells) else np.zeros(len(first))
        # every copy of a free cell writes t + 1 and every copy of a building cell its old stamp,
        # so duplicates (overlapping footprints) agree and no boolean selection is needed
        self.stamp[cells] = np.where(value >= 0, t + 1, t - value)
        gain += collect
        self._block_stamp += np.bincount(self._block_g[cells], weights=gain, minlength=self._block_stamp.size)
        if self.report_cells:  # the free cells covered this step (world e's cell x * Y + y is e * X * Y + x * Y + y)
            env, local = np.divmod(cells[collect], self.geo.ground_size)
            x, y = np.divmod(local - self.geo.ground_origin, self.geo.ground_shape[1])
            self.covered_now = np.unique(env * (self.cfg.size_x * self.cfg.size_y) + x * self.cfg.size_y + y)
        return per_group

    def _detect(self) -> tuple[np.ndarray, dict]:
        """Detect survivors in owned footprint cells; reward first detections and reacquaintances."""
        A, t, cfg = self.n_agents, self.t, self.cfg
        u = self._detect_rng.random(len(self.detected))  # drawn for all: the stream never depends on policy
        key = self._owner[self.mobility.cells @ self.geo.ground_strides + self._surv_goff]
        cand = np.flatnonzero(key >= t * A)
        uav = key[cand] - t * A
        d = np.sqrt(((self.pos[uav, :2] - self.mobility.cells[cand]) ** 2).sum(1) + self.pos[uav, 2] ** 2)
        hit = u[cand] < cfg.detect_p_max * np.exp(-cfg.detect_decay * (d - 1.0))
        sid, uav, d = cand[hit], uav[hit], d[hit]
        first = ~self.detected[sid]
        again = ~first & (t - self._last_rewarded[sid] >= cfg.reacquaintance_steps)
        paid = first | again
        self.detected[sid] = True
        self._last_rewarded[sid[paid]] = t
        value = cfg.survivor_reward * (2.0 * first + again)
        detections = {"survivor": sid, "uav": uav, "distance": d, "first": first, "paid": paid,
                      "missed": cand[~hit]}
        return np.bincount(uav, weights=value, minlength=A), detections

    # ------------------------------------------------------------------ placement
    def place_uavs(self, positions: np.ndarray) -> None:
        """Move every UAV to the given (N, 3) local cells, e.g. when the env service re-admits a swarm.

        The cells must be distinct, in free air, and free of debris; raises ``ValueError`` otherwise.
        """
        pos = np.asarray(positions, dtype=np.intp)
        if pos.shape != (self.n_agents, 3):
            raise ValueError(f"positions: expected shape ({self.n_agents}, 3), got {pos.shape}")
        v = self.geo.vol_index(pos) + self._agent_voff
        self.code[self._uav_v] &= ~np.uint8(UAV)
        bad = (self.code[v] & (BOUNDARY | BUILDING | DEBRIS)) > 0
        if bad.any() or len(np.unique(v)) < len(v):
            self.code[self._uav_v] |= UAV
            where = pos[np.argmax(bad)] if bad.any() else "a duplicate"
            raise ValueError(f"positions: {where} is not a distinct free air cell")
        self.pos, self._uav_v = pos.copy(), v
        self.code[v] |= UAV

    def place_debris(self, positions: np.ndarray) -> None:
        """Put the debris cubes at the given (D, 3) local cells (not checked against UAVs: a strike)."""
        pos = np.asarray(positions, dtype=np.intp).reshape(len(self._debris_v), 3)
        v = self.geo.vol_index(pos) + self._debris_env * self.geo.vol_size
        if ((self.code[v] & (BOUNDARY | BUILDING)) > 0).any():
            raise ValueError("positions: debris must be in free air")
        self.code[self._debris_v] &= ~np.uint8(DEBRIS)
        self._debris_v = v
        self.code[v] |= DEBRIS

    def place_survivors(self, cells: np.ndarray) -> None:
        """Put the survivors on the given (S, 2) local ground cells (not inside buildings)."""
        cells = np.asarray(cells, dtype=np.intp).reshape(len(self.survivor_env), 2)
        self.mobility.teleport(cells)  # refuses building cells
        self.code[self._surv_v] &= ~np.uint8(SURVIVOR)
        self._surv_v = cells @ self.geo.vol_strides[:2] + self._surv_voff
        self.code[self._surv_v] |= SURVIVOR

    def observe(self) -> np.ndarray:
        """The current observations (N, D), e.g. after placing things by hand."""
        return self._observe()

    # ------------------------------------------------------------------ views
    def _uav_g_of(self, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        return self.pos[idx, :2] @ self.geo.ground_strides + self.geo.ground_origin + self._agent_goff[idx]

    def _mark_visited(self) -> None:
        cell = self.pos[:, 0] * self.cfg.size_y + self.pos[:, 1]
        rows = np.arange(self.n_agents)
        self.stats.unique_cells += ~self._visited[rows, cell]
        self._visited[rows, cell] = True

    def _observe(self) -> np.ndarray:
        summary = np.where(self._block_free > 0, (self.t * self._block_free - self._block_stamp)
                           / np.maximum(self._block_free, 1) * self.value_scale, -1.0).astype(np.float32)
        summary = summary.reshape(self.n_envs, -1)
        return build_observations(self.code, self._uav_v, self._cube_off, self._stamp_windows, self.agent_env,
                                  self.pos, self.t, self.value_scale,
                                  summary[0] if self.n_envs == 1 else summary[self.agent_env],
                                  self.pos * self._pos_scale, out=self._obs_buffer,
                                  look_windows=self._look_windows if self.cfg.look_window else None)

    # ------------------------------------------------------------------ per-world views
    def env(self, e: int) -> WorldView:
        """World ``e`` of the batch, with the attributes of a lone world (for rendering, tests)."""
        if not 0 <= e < self.n_envs:
            raise IndexError(f"env: {e} is not in [0, {self.n_envs})")
        self._require_episode()
        return WorldView(self, e)

    def _require_episode(self) -> None:
        if self.t < 0:
            raise RuntimeError("no episode yet: call reset() first (the layout is drawn from its seed)")

    @property
    def buildings(self) -> lay.Buildings:
        """World 0's buildings (the only world unless ``n_envs > 1``; see :meth:`env`)."""
        return self.env_buildings[0]

    @property
    def debris_positions(self) -> np.ndarray:
        return self.env(0).debris_positions

    @property
    def survivor_cells(self) -> np.ndarray:
        return self.env(0).survivor_cells

    @property
    def survivor_positions(self) -> np.ndarray:
        return self.env(0).survivor_positions

    def reward_map(self, e: int = 0) -> np.ndarray:
        """World e's shared ground reward map (X, Y) as float32; NaN on buildings."""
        value = self.t - self.geo.interior_ground(self.stamp)[e]
        return np.where(value >= 0, value, np.nan).astype(np.float32)

    def look_map(self, e: int = 0) -> np.ndarray:
        """(X, Y) world e's look map: the chance a survivor in each cell is still missed (-1: building)."""
        if self.looks is None:
            raise RuntimeError("look_map: this world's look_window and look_reward are 0 (no look map is kept)")
        return self.geo.interior_ground(self.looks)[e].copy()

    def covered_map(self, e: int = 0) -> np.ndarray:
        """(X, Y) bool: world e's ground cells that some camera has covered this episode."""
        stamp = self.geo.interior_ground(self.stamp)[e]
        return (stamp >= 1) & (stamp < NEVER)

    def metrics(self, e: int = 0) -> dict:
        """World e's metrics of the episode so far (coverage %, survivors found %, collisions, ...)."""
        self._require_episode()
        self.stats.covered[e] = self.covered_map(e).sum()  # counted here, not on every step
        return self.stats.summary(e, full=True)

    def all_metrics(self) -> list[dict]:
        return [self.metrics(e) for e in range(self.n_envs)]
