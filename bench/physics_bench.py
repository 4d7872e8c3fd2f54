"""Physics benchmark: how much faster than real time the quadrotor simulation runs, 10 UAVs on small.

    python -m bench.physics_bench --out bench/results/physics.json [--steps N] [--quick]

Measures, in one process on this machine: (1) the simulator alone (MuJoCo + the controllers, wind
and GPS, 10 quadrotors flying moves, no policy); (2) a whole flown episode as ``dreus validate
physics`` runs it (the shipped checkpoint choosing moves from the synced grid world, the grid world
stepping, the quadrotors flying) at the preset's 2 s step and at 3 s. The figure is the ratio of
simulated to wall-clock seconds; the issue's target is at least 10x for 10 UAVs on small.
"""

from __future__ import annotations

import argparse
import os
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from rich.table import Table

from bench.common import finish, log, machine
from services.env.config import load_scenario
from services.env.world import World
from services.physics.config import DEFAULT_CHECKPOINT, PhysicsConfig
from services.physics.mujoco_sim import MujocoSim
from services.physics.seam import cube_centres
from services.physics.validate import Flight, flown_episode, layout_of

ROOT = Path(__file__).resolve().parents[1]
TARGET = 10.0
HEADLINE = "flown episode, Hummingbird, 2 s steps"  # the default platform, at the preset's step


def simulator_only(steps: int, phys: PhysicsConfig, step_s: float = 2.0) -> dict:
    """10 quadrotors flying seeded random horizontal moves (and holds) on small's layout, no policy."""
    cfg = load_scenario("small")
    world = World(cfg)
    world.reset(0)
    sim = MujocoSim(phys)
    sim.reset(layout_of(world), 0)
    rng = np.random.default_rng(0)
    cells = world.pos.copy()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        d = rng.integers(-1, 2, size=(len(cells), 3)) * [1, 1, 0]
        nxt = cells + d
        ok = ((nxt >= [0, 0, 1]) & (nxt < [cfg.size_x, cfg.size_y, cfg.size_z])).all(1)
        cells = np.where(ok[:, None], nxt, cells)
        sim.command(cube_centres(cells, cfg.cell_m), np.zeros((len(cells), 3)))
        sim.advance(step_s)
    return _rates(cfg.uavs, steps, step_s, steps * step_s, time.perf_counter() - t0, time.process_time() - c0)


def _rates(uavs: int, steps: int, step_s: float, sim_s: float, wall: float, cpu: float) -> dict:
    """Simulated seconds per wall second (what this busy machine gave) and per CPU second of this process
    (what one free core gives: the machine is shared, so the wall figure moves with the others' load)."""
    return {"uavs": uavs, "steps": steps, "step_s": step_s, "sim_s": sim_s, "wall_s": wall, "cpu_s": cpu,
            "real_time_ratio": sim_s / wall, "real_time_ratio_per_cpu_s": sim_s / max(cpu, 1e-9)}


def flown(steps: int, phys: PhysicsConfig, step_s: float) -> dict:
    """One flown episode of the shipped checkpoint, as ``dreus validate physics`` runs it."""
    from services.uav.policies import make_policy

    cfg = load_scenario("small", step_s=step_s)
    policy = make_policy("dqn", cfg, 0, str(ROOT / DEFAULT_CHECKPOINT))
    flight = Flight()
    t0, c0 = time.perf_counter(), time.process_time()
    flown_episode(cfg, policy, MujocoSim(phys), phys, 0, steps, flight)
    out = _rates(cfg.uavs, steps, step_s, flight.sim_s, time.perf_counter() - t0, time.process_time() - c0)
    return {**out, "moves_completed_pct": flight.summary(cfg.step_s)["moves_completed_pct"]}


def plot(report: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    names = list(report["runs"])
    y = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(8, 3.8))
    ax.barh(y - 0.2, [report["runs"][n]["real_time_ratio"] for n in names], 0.4, label="per wall second")
    ax.barh(y + 0.2, [report["runs"][n]["real_time_ratio_per_cpu_s"] for n in names], 0.4, label="per CPU second")
    ax.set_yticks(y, names, fontsize=8)
    ax.axvline(TARGET, ls="--", c="C3", label=f"target {TARGET:g}x")
    ax.set_xlabel("simulated seconds per wall-clock second")
    ax.set_title("10 quadrotors on small (MuJoCo), this machine")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def table(report: dict) -> Table:
    t = Table(title="physics: speed against real time, 10 UAVs on small")
    for col in ("run", "sim s", "wall s", "x real time", "CPU s", "x real time per CPU s"):
        t.add_column(col, justify="left" if col == "run" else "right")
    for name, r in report["runs"].items():
        t.add_row(name, f"{r['sim_s']:.0f}", f"{r['wall_s']:.1f}", f"{r['real_time_ratio']:.1f}", f"{r['cpu_s']:.1f}",
                  f"{r['real_time_ratio_per_cpu_s']:.1f}")
    return t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "physics.json")
    p.add_argument("--steps", type=int, default=100, help="grid steps per measurement (small: 100 an episode)")
    p.add_argument("--quick", action="store_true", help="5 steps each (smoke test)")
    a = p.parse_args(argv)
    steps = 5 if a.quick else a.steps
    t_start = time.perf_counter()
    phys = PhysicsConfig(platform="iris")  # the other runs fly the Iris, as they always have
    report: dict = {"date": datetime.now(UTC).isoformat(timespec="seconds"), "machine": machine(), "quick": a.quick,
                    "physics": phys.__dict__, "runs": {}}
    log.log(f"simulator alone: 10 quadrotors, {steps} moves of 2 s")
    report["runs"]["simulator alone, 2 s moves"] = simulator_only(steps, phys)
    for step_s in (2.0, 3.0):
        log.log(f"flown episode: shipped checkpoint, {steps} steps of {step_s:g} s")
        report["runs"][f"flown episode, {step_s:g} s steps"] = flown(steps, phys, step_s)
    log.log("flown episode with the controllers at 50 Hz")
    report["runs"]["flown episode, 2 s steps, 50 Hz control"] = flown(steps, phys.replace(control_hz=50.0), 2.0)
    log.log("flown episode: the Hummingbird, 2 s steps")
    report["runs"][HEADLINE] = flown(steps, PhysicsConfig(), 2.0)
    run = report["runs"][HEADLINE]
    report["headline"] = {"real_time_ratio": run["real_time_ratio"],
                          "real_time_ratio_per_cpu_s": run["real_time_ratio_per_cpu_s"],
                          "what": f"{HEADLINE}, 10 UAVs, small, control at 100 Hz",
                          "load_average": list(os.getloadavg())}
    report["targets"] = {f"real_time_ratio >= {TARGET:g}": run["real_time_ratio"] >= TARGET,
                         f"real_time_ratio_per_cpu_s >= {TARGET:g}": run["real_time_ratio_per_cpu_s"] >= TARGET}
    return finish(report, a.out, "physics.png", plot, table, t_start)


if __name__ == "__main__":
    raise SystemExit(main())
