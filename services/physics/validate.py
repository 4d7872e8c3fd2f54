"""The grid policy flown in continuous time, beside the pure grid run on the same seed.

Each step of a flown episode:
1. the policy picks moves from the observations of the grid world, whose UAVs stand in the cubes the
   quadrotors are actually in (synced at the end of the previous step);
2. the grid world steps (it refuses moves into obstacles, moves debris and survivors, covers cells,
   detects survivors: coverage and survivors found are its own);
3. the simulator is told where the debris goes and where each UAV's move ends (the target cube's
   centre, passed at ``PhysicsConfig.pass_speed`` of the move's mean speed), and flies ``step_s`` seconds;
4. each UAV whose quadrotor ended in another valid cube than the grid's is moved there.

What the flight measured is pooled over UAVs, steps and episodes: the time each move took to come
within ``arrive_m`` of its target, tracking error (true position against the reference), contact
onsets by kind, thrust integral. The pure grid run is the same policy on a lone world, same seed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from services.common.actions import DELTAS
from services.env.config import WorldConfig
from services.env.observe import BOUNDARY, BUILDING, DEBRIS, UAV
from services.env.rollout import rollout
from services.env.world import World
from services.physics.config import PhysicsConfig
from services.physics.mujoco_sim import KINDS
from services.physics.seam import Layout, Simulator, cube_centres, cubes_of

#: move classes, by the action's delta
MOVE_KINDS = ("hold", "straight", "diagonal", "up", "down")


def move_kind(actions_delta: np.ndarray) -> np.ndarray:
    """(N,) index into MOVE_KINDS of (N, 3) executed cube deltas."""
    d = np.asarray(actions_delta)
    horizontal = np.abs(d[:, :2]).sum(1)
    return np.select([horizontal == 2, horizontal == 1, d[:, 2] > 0, d[:, 2] < 0], [2, 1, 3, 4], 0)


def layout_of(world: World) -> Layout:
    """The simulator's scene of a (lone) world's current layout."""
    b = world.buildings
    sev = np.full(b.height_map.shape, 3)
    sev[b.id_map >= 0] = b.severity[b.id_map[b.id_map >= 0]]
    cfg = world.cfg
    return Layout(cfg.cell_m, (cfg.size_x, cfg.size_y, cfg.size_z), b.height_map.astype(int), sev,
                  world.pos.copy(), world.debris_positions)


def sync_cells(world: World, actual: np.ndarray) -> np.ndarray:
    """Where each UAV stands for the next observation: its quadrotor's cube where that is a free air cube
    inside the grid that no other UAV takes, else the grid's own cube. Pure (does not move anything)."""
    grid = world.pos
    cfg = world.cfg
    inside = ((actual >= [0, 0, 1]) & (actual < [cfg.size_x, cfg.size_y, cfg.size_z])).all(1)
    ok = inside.copy()
    cells = np.where(inside[:, None], actual, grid)
    ok[inside] = (world.code[world.geo.vol_index(cells[inside])] & (BOUNDARY | BUILDING | DEBRIS)) == 0
    new = np.where(ok[:, None], actual, grid)
    for _ in range(len(new)):  # a cube two UAVs would share: the one that moved goes back to its grid cube
        key = new @ np.array([cfg.size_y * cfg.size_z, cfg.size_z, 1])
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        clash = (counts[inverse] > 1) & (new != grid).any(1)
        if not clash.any():
            break
        new[clash] = grid[clash]
    return new


def detour_vias(world: World, before: np.ndarray, delta: np.ndarray, offset: float = 0.25,
                counts: dict | None = None) -> np.ndarray:
    """(A, 3) via points in m (NaN where none) for the diagonal moves the grid allows but a straight flight
    would not survive; ``counts`` (if given) adds up the corners, crossings and squeezes met.

    * Past an obstacle's corner: the grid lets a UAV move diagonally between two cubes that share only
      an edge; the straight line between their centres grazes that edge, so if one of the two cubes
      beside the move is a building or debris the quadrotor would clip its corner. The via point is
      the move's midpoint shifted ``offset`` cubes towards the free side cube. Where both side cubes
      are blocked there is no way through (no via: the flight shows the collision the grid missed).
    * Crossing another UAV: two diagonal moves through the same edge (an X) meet at its midpoint at
      the same time; the grid sees two different target cubes. Both keep right (``offset`` cubes to
      the right of their heading, 3.5 m apart at 10 m cubes), as aircraft do."""
    c = world.cfg.cell_m
    via = np.full(before.shape, np.nan)
    diag = (np.abs(delta[:, :2]).sum(1) == 2) & (delta[:, 2] == 0)
    if not diag.any():
        return via
    idx = np.flatnonzero(diag)
    mid = (cube_centres(before[idx], c) + cube_centres(before[idx] + delta[idx], c)) / 2
    key = np.round(mid / c * 2).astype(np.int64) @ np.array([1 << 40, 1 << 20, 1])
    _, inverse, same = np.unique(key, return_inverse=True, return_counts=True)
    cross = same[inverse] > 1
    heading = delta[idx].astype(float) / np.sqrt(2.0)
    right = np.stack([heading[:, 1], -heading[:, 0], np.zeros(len(idx))], 1)
    via[idx[cross]] = mid[cross] + offset * c * right[cross]
    side_x = before[idx] + delta[idx] * [1, 0, 0]
    side_y = before[idx] + delta[idx] * [0, 1, 0]
    solid = BOUNDARY | BUILDING | DEBRIS
    bx = (world.code[world.geo.vol_index(side_x)] & solid) > 0
    by = (world.code[world.geo.vol_index(side_y)] & solid) > 0
    one = bx ^ by
    away = (np.where(bx[:, None], side_y, side_x) - np.where(bx[:, None], side_x, side_y)) / np.sqrt(2.0)
    via[idx[one]] = mid[one] + offset * c * away[one]
    if counts is not None:
        for name, n in (("corner", one.sum()), ("crossing", cross.sum()), ("squeeze", (bx & by).sum())):
            counts[name] = counts.get(name, 0) + int(n)
    return via


def place(world: World, cells: np.ndarray) -> None:
    """Stand the UAVs in ``cells`` (from ``sync_cells``). ``World.place_uavs`` refuses a cube holding debris,
    and a UAV the debris struck this step still stands in one: only the UAVs that move are checked
    (by ``sync_cells``), the struck ones stay where the grid put them."""
    try:
        world.place_uavs(cells)
    except ValueError:
        world.code[world._uav_v] &= ~np.uint8(UAV)
        world.pos, world._uav_v = cells.copy(), world.geo.vol_index(cells)
        world.code[world._uav_v] |= UAV


@dataclass
class Flight:
    """What one or more flown episodes measured, pooled (the ``summary`` is what reports show)."""

    arrival: list = field(default_factory=list)  # per move: seconds to come within arrive_m (inf: never)
    kinds: list = field(default_factory=list)  # per move: index into MOVE_KINDS
    end_error: list = field(default_factory=list)  # per move: distance to the target at the step's end
    tracking: list = field(default_factory=list)  # per episode: (T, A) tracking error
    contacts: dict = field(default_factory=lambda: {k: 0 for k in KINDS})
    thrust_ns: list = field(default_factory=list)  # per episode: (A,) thrust integral
    desynced: int = 0  # UAV-steps that ended in another cube than the grid's
    collision_steps: int = 0  # UAV-steps with at least one contact onset (the grid counts per UAV-step too)
    upsets: list = field(default_factory=list)  # (episode, step, uav) of each loss of control's onset
    detours: dict = field(default_factory=dict)  # diagonal moves past a corner, crossing, squeezed between two
    sim_s: float = 0.0
    wall_s: float = 0.0

    def summary(self, step_s: float) -> dict:
        arrival, kinds = np.concatenate(self.arrival), np.concatenate(self.kinds)
        moves = kinds > 0
        done = np.isfinite(arrival) & (arrival <= step_s)
        track = np.concatenate([t.ravel() for t in self.tracking])
        thrust = np.concatenate(self.thrust_ns)
        out = {
            "moves": int(moves.sum()), "holds": int((~moves).sum()),
            "moves_completed_pct": 100.0 * float(done[moves].mean()) if moves.any() else float("nan"),
            "moves_late": int((~done & moves).sum()),
            "holds_kept_pct": 100.0 * float(done[~moves].mean()) if (~moves).any() else float("nan"),
            "move_time_p50_s": _pct(arrival[moves & done], 50), "move_time_p95_s": _pct(arrival[moves & done], 95),
            "move_time_max_s": _pct(arrival[moves & done], 100),
            "end_error_p50_m": _pct(np.concatenate(self.end_error), 50),
            "end_error_p95_m": _pct(np.concatenate(self.end_error), 95),
            "tracking_p50_m": _pct(track, 50), "tracking_p95_m": _pct(track, 95), "tracking_max_m": _pct(track, 100),
            "collisions_continuous": int(sum(self.contacts.values())),
            "collisions_by_kind": dict(self.contacts),
            "collision_uav_steps": self.collision_steps,
            "losses_of_control": len(self.upsets), "losses_of_control_at": [list(u) for u in self.upsets],
            "desynced_uav_steps": self.desynced,
            "diagonal_detours": dict(self.detours),
            "thrust_ns_per_uav_episode": float(thrust.mean()),
            "sim_s": self.sim_s, "wall_s": self.wall_s, "real_time_ratio": self.sim_s / max(self.wall_s, 1e-9),
        }
        out["by_move"] = {name: {"n": int((kinds == k).sum()),
                                 "completed_pct": 100.0 * float(done[kinds == k].mean()) if (kinds == k).any()
                                 else float("nan")} for k, name in enumerate(MOVE_KINDS)}
        return out


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def grid_episode(cfg: WorldConfig, policy, seed: int, steps: int) -> dict:
    """The pure grid run: ``steps`` steps of the policy on a lone world from ``reset(seed)``."""
    return rollout(World(cfg), policy, seed, steps=steps)


def flown_episode(cfg: WorldConfig, policy, sim: Simulator, phys: PhysicsConfig, seed: int, steps: int,
                  flight: Flight, frames: int = 0, on_step: Callable[[], None] | None = None) -> tuple[dict, dict]:
    """One flown episode from ``reset(seed)``; adds its measurements to ``flight``; returns the synced grid
    world's metrics and, when ``frames`` > 0, the animation data (layout, trail, debris per frame)."""
    world = World(cfg)
    obs, _ = world.reset(seed)
    policy.reset(seed)
    layout = layout_of(world)
    sim.reset(layout, seed)
    c, step_s = cfg.cell_m, cfg.step_s
    per_step = max(1, int(np.ceil(frames / max(steps, 1)))) if frames else 0
    tracking, thrust, trail, debris = [], np.zeros(cfg.uavs), [], []
    t0 = time.perf_counter()
    for t in range(steps):
        before = world.pos.copy()
        obs, *_ = world.step(policy.act(obs))
        delta = world.pos - before
        target = cube_centres(world.pos, c)
        sim.set_debris(world.debris_positions, step_s)
        via = detour_vias(world, before, delta, counts=flight.detours)
        sim.command(target, phys.pass_speed * delta * c / step_s, via)
        log = sim.advance(step_s, per_step)
        flight.arrival.append(log.arrival_s)
        flight.kinds.append(move_kind(delta))
        flight.end_error.append(log.end_error_m)
        tracking.append(log.tracking_m)
        thrust += log.thrust_ns
        for k, v in log.contacts.items():
            flight.contacts[k] += int(v.sum())
        flight.collision_steps += int((sum(log.contacts.values()) > 0).sum())
        if log.upsets is not None:
            flight.upsets += [(len(flight.tracking), t, int(u)) for u in np.flatnonzero(log.upsets)]
        if log.trail is not None and frames:
            trail.append(log.trail)
            debris.append(np.repeat(cube_centres(world.debris_positions, c)[None], len(log.trail), 0))
        pos, _, _ = sim.poses()
        cells = sync_cells(world, cubes_of(pos, c))
        moved = (cells != world.pos).any(1)
        if moved.any():
            flight.desynced += int(moved.sum())
            place(world, cells)
            obs = world.observe()
        flight.sim_s += step_s
        if on_step is not None:
            on_step()
    flight.wall_s += time.perf_counter() - t0
    flight.tracking.append(np.concatenate(tracking))
    flight.thrust_ns.append(thrust)
    anim = {}
    if frames and trail:
        tr, de = np.concatenate(trail), np.concatenate(debris)
        keep = np.linspace(0, len(tr) - 1, min(frames, len(tr))).round().astype(int)
        anim = {"layout": layout, "trail": tr[keep], "debris": de[keep]}
    return world.metrics(), anim


def deltas_of(actions: np.ndarray) -> np.ndarray:
    """The cube deltas of actions (for tests and tools)."""
    return DELTAS[np.asarray(actions)]
