"""``dreus validate physics``'s work: fly the episodes, run the grid beside them, write the results.

Writes into the output folder: ``results.json`` (the configuration, the platform, the flown and the
grid summaries, per-episode rows), ``episodes.csv``, ``moves.csv`` (one row per UAV-step: episode,
step, UAV, move kind, arrival time, error at the step's end), ``tracking.png`` and ``flight.gif``.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np

from services.common.config import ConfigError
from services.env.config import REPO_ROOT, WorldConfig, load_scenario
from services.physics import picture
from services.physics.config import PhysicsConfig, ValidateConfig
from services.physics.mujoco_sim import MujocoSim
from services.physics.validate import MOVE_KINDS, Flight, flown_episode, grid_episode

GRID_KEYS = ("coverage_pct", "survivors_found_pct", "collisions")


def default_out(v: ValidateConfig, p: PhysicsConfig, cfg: WorldConfig) -> Path:
    platform = "" if p.platform == PhysicsConfig.platform else f"-{p.platform}"
    return Path(v.out or f"runs/physics-{cfg.name}{platform}-t{cfg.step_s:g}-w{p.wind_mps:g}-g{p.gps_sigma_m:g}"
                         f"-s{v.seed}")


def validate_physics(v: ValidateConfig, phys: PhysicsConfig, console=None) -> dict:
    """Fly ``v.episodes`` episodes of the checkpoint's swarm in MuJoCo beside the pure grid runs on the same
    seeds; write the results into the output folder and return the summary (see the module docstring)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from services.uav.policies import make_policy

    v = v.effective()
    cfg = load_scenario(v.scenario, **({"step_s": v.step_s} if v.step_s else {}))
    steps = v.steps or cfg.max_steps
    if steps > cfg.max_steps:
        raise ConfigError(f"steps: {steps} is more than an episode of {cfg.name} ({cfg.max_steps} steps)")
    checkpoint = Path(v.checkpoint)
    if not checkpoint.exists() and (REPO_ROOT / checkpoint).exists():  # the shipped one, from anywhere
        checkpoint = REPO_ROOT / checkpoint
    if not checkpoint.exists():
        raise ConfigError(f"checkpoint: {v.checkpoint} does not exist")
    out = default_out(v, phys, cfg)
    out.mkdir(parents=True, exist_ok=True)
    policy = make_policy("dqn", cfg, v.seed, str(checkpoint))
    sim = MujocoSim(phys)
    flight, rows, anim = Flight(), [], {}
    t0 = time.perf_counter()
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} steps"),
                  TimeRemainingColumn(), console=console, transient=console is None) as progress:
        what = f"flying {cfg.uavs} quadrotors, wind {phys.wind_mps:g} m/s, GPS {phys.gps_sigma_m:g} m"
        task = progress.add_task(what, total=steps * v.episodes)
        for e in range(v.episodes):
            seed = v.seed + e
            grid = grid_episode(cfg, policy, seed, steps)
            before = {k: flight.contacts[k] for k in flight.contacts}
            steps_before = flight.collision_steps
            n_moves = len(flight.arrival)
            flown, a = flown_episode(cfg, policy, sim, phys, seed, steps, flight,
                                     frames=v.gif_frames if e == 0 and v.gif_uavs else 0,
                                     on_step=lambda: progress.advance(task))
            anim = anim or a
            arrival = np.concatenate(flight.arrival[n_moves:])
            kinds = np.concatenate(flight.kinds[n_moves:])
            moves = kinds > 0
            rows.append({"episode": e, "seed": seed,
                         **{f"grid_{k}": grid[k] for k in GRID_KEYS},
                         **{f"flown_{k}": flown[k] for k in GRID_KEYS},
                         "collisions_continuous": sum(flight.contacts[k] - before[k] for k in flight.contacts),
                         "collision_uav_steps": flight.collision_steps - steps_before,
                         "moves": int(moves.sum()),
                         "moves_completed_pct": 100.0 * float((arrival[moves] <= cfg.step_s).mean()) if moves.any()
                         else float("nan"),
                         "thrust_ns_per_uav": float(flight.thrust_ns[-1].mean())})
    summary = flight.summary(cfg.step_s)
    mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k not in ("episode", "seed")}
    tilt, speed = phys.limits(sim.platform)
    result = {"command": "dreus validate physics", "scenario": cfg.name, "checkpoint": v.checkpoint,
              "episodes": v.episodes, "steps": steps, "seed": v.seed, "step_s": cfg.step_s, "cell_m": cfg.cell_m,
              "uavs": cfg.uavs, "physics": phys.__dict__,
              "platform": {**sim.platform.describe(), "tilt_max_deg": tilt, "max_speed_mps": speed},
              "flown": summary, "mean": mean, "episodes_rows": rows,
              "hover_thrust_ns_per_uav_episode": sim.platform.mass_kg * 9.81 * steps * cfg.step_s,
              "seconds": round(time.perf_counter() - t0, 1)}
    (out / "results.json").write_text(json.dumps(result, indent=1, default=float))
    with open(out / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    _write_moves(out / "moves.csv", flight, cfg.uavs, steps)
    first = flight.tracking[0]
    picture.plot_tracking(out / "tracking.png", first[:, :min(4, first.shape[1])], phys.control_dt,
                          np.concatenate([t.ravel() for t in flight.tracking]), cfg.step_s,
                          f"{cfg.name}, {cfg.uavs} UAVs, wind {phys.wind_mps:g} m/s, GPS sigma {phys.gps_sigma_m:g} m")
    if anim:
        picture.write_gif(out / "flight.gif", anim["layout"], anim["trail"], anim["debris"], v.gif_uavs,
                          f"wind {phys.wind_mps:g} m/s, GPS {phys.gps_sigma_m:g} m;")
    result["out"] = str(out)
    return result


def _write_moves(path: Path, flight: Flight, uavs: int, steps: int) -> None:
    arrival, kinds, err = (np.concatenate(x) for x in (flight.arrival, flight.kinds, flight.end_error))
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "step", "uav", "move", "arrival_s", "end_error_m"])
        for i in range(len(arrival)):
            e, rest = divmod(i, steps * uavs)
            w.writerow([e, rest // uavs, rest % uavs, MOVE_KINDS[kinds[i]],
                        "" if not np.isfinite(arrival[i]) else round(float(arrival[i]), 3), round(float(err[i]), 3)])
