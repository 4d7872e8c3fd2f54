"""Environment benchmark: agent-steps/s of the world, its scaling and memory, beside the DSSE peer.

    python -m bench.env_bench --out bench/results/env.json [--seconds S] [--no-peer] [--quick]

Every timed loop draws random actions from a seeded numpy Generator (sampling included, as in the
peer script) and includes the resets at the end of each episode; observations are built inside
``World.step``. Writes the JSON, a PNG beside it (``env_scaling.png``) and prints a summary table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import tracemalloc
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from rich.table import Table

from bench.common import finish, log, machine, run_peer, shared_dir, vm_kb
from services.env.config import load_scenario
from services.env.vector import ParallelWorlds
from services.env.world import World

ROOT = Path(__file__).resolve().parents[1]
PEER_VENV = ROOT / "bench" / ".peer-venv"
DSSE_PIN = "DSSE==1.1.9"
UAV_SWEEP = (50, 100, 150, 500)
GRID_SWEEP = (64, 128, 256)
BATCH_SWEEP = (1, 4, 8, 16)
PARALLEL_SWEEP = (16, 32)
RATIO_KEY = f"step_time_ratio_{GRID_SWEEP[-1]}_over_{GRID_SWEEP[0]}"


def measure(cfg, seconds: float, seed: int = 0, n_envs: int = 1, workers: int = 0) -> dict:
    """Random-action loop on a world, a batch of worlds, or (workers > 0) a batch over worker
    processes, for ``seconds`` (construction and the first reset are not timed)."""
    world = (ParallelWorlds(cfg, n_envs, workers, seed=seed, copy=False) if workers
             else World(cfg, seed=seed, n_envs=n_envs))
    world.reset(seed)
    rng = np.random.default_rng(seed)
    steps = resets = 0
    reset_s = 0.0
    t0 = time.perf_counter()
    while True:
        _, _, _, truncated, _ = world.step(rng.integers(0, 11, size=world.n_agents, dtype=np.int8))
        steps += 1
        if truncated.all():
            r0 = time.perf_counter()
            world.reset()
            reset_s += time.perf_counter() - r0
            resets += 1
        if time.perf_counter() - t0 >= seconds:
            break
    dt = time.perf_counter() - t0
    if workers:
        world.close()
    return {"uavs": cfg.uavs, "n_envs": n_envs, "workers": workers,
            "grid": [cfg.size_x, cfg.size_y, cfg.size_z], "steps": steps,
            "resets": resets, "seconds": dt, "agent_steps_per_s": steps * world.n_agents / dt,
            "us_per_step": dt / steps * 1e6, "us_per_step_excl_reset": (dt - reset_s) / steps * 1e6}


def headline(seconds: float, repeats: int = 3) -> dict:
    cfg = load_scenario("paper", uavs=150)
    runs = []
    for i in range(repeats):
        runs.append(measure(cfg, seconds, seed=i))
        log.log(f"headline repeat {i + 1}/{repeats}: {runs[-1]['agent_steps_per_s']:,.0f} agent-steps/s")
    rates = [r["agent_steps_per_s"] for r in runs]
    return {"config": {"preset": "paper", "uavs": 150, "grid": runs[0]["grid"], "seconds_per_repeat": seconds,
                       "repeats": repeats, "actions": "uniform random, numpy default_rng(repeat index)",
                       "includes": "action sampling, observations, resets"},
            "agent_steps_per_s": float(np.median(rates)), "repeats": rates,
            "us_per_step": float(np.median([r["us_per_step"] for r in runs]))}


def batched(seconds: float) -> dict:
    """A batch of paper worlds (150 UAVs each) stepped as one array program: several seeds at once."""
    cfg = load_scenario("paper", uavs=150)
    runs = []
    for n in BATCH_SWEEP:
        runs.append(measure(cfg, seconds, n_envs=n))
        log.log(f"batch of {n} paper worlds: {runs[-1]['agent_steps_per_s']:,.0f} agent-steps/s")
    for n in PARALLEL_SWEEP:
        runs.append(measure(cfg, seconds, n_envs=n, workers=2))
        log.log(f"{n} paper worlds over 2 processes: {runs[-1]['agent_steps_per_s']:,.0f} agent-steps/s")
    best = max(runs, key=lambda r: r["agent_steps_per_s"])
    return {"config": {"preset": "paper", "uavs_per_world": 150, "seconds": seconds,
                       "includes": "action sampling, observations, resets",
                       "workers": "0 = one process; 2 = ParallelWorlds over 2 processes (shared memory, "
                                  "observations not copied out of it)"},
            "runs": runs, "best": {k: best[k] for k in ("n_envs", "workers", "agent_steps_per_s")}}


def scaling(seconds: float) -> dict:
    by_uavs = []
    for n in UAV_SWEEP:
        by_uavs.append(measure(load_scenario("paper", uavs=n), seconds))
        log.log(f"uavs {n}: {by_uavs[-1]['us_per_step']:,.0f} us/step")
    x = np.array(UAV_SWEEP, dtype=float)
    y = np.array([r["us_per_step"] for r in by_uavs])
    slope, intercept = np.polyfit(x, y, 1)
    r2 = 1.0 - float(np.sum((y - (slope * x + intercept)) ** 2) / np.sum((y - y.mean()) ** 2))

    # the same counts on every grid, so that only the area changes; the preset's buildings are capped
    # to what the smallest grid accepts (the config refuses buildings * max_side^2 >= ground cells)
    base = load_scenario("paper", uavs=150)
    cap = (GRID_SWEEP[0] ** 2 - 1) // base.building_max_side**2
    counts = {"survivors": base.survivors, "debris": base.debris, "buildings": min(base.buildings, cap)}
    by_grid = []
    for g in GRID_SWEEP:
        by_grid.append(measure(load_scenario("paper", uavs=150, size_x=g, size_y=g, **counts), seconds))
        log.log(f"grid {g}x{g}: {by_grid[-1]['us_per_step']:,.0f} us/step")
    ratio = by_grid[-1]["us_per_step_excl_reset"] / by_grid[0]["us_per_step_excl_reset"]
    ratio_with_resets = by_grid[-1]["us_per_step"] / by_grid[0]["us_per_step"]
    return {
        "uavs": {"config": {"preset": "paper", "grid": [base.size_x, base.size_y, base.size_z],
                            "seconds": seconds}, "runs": by_uavs,
                 "fit_us_per_step_vs_uavs": {"slope_us_per_uav": float(slope),
                                             "intercept_us": float(intercept), "r2": r2}},
        "grid": {"config": {"preset": "paper", "uavs": 150, "seconds": seconds, **counts,
                            "note": "survivor, debris and building counts are the same on every grid (only "
                                    f"the area changes); buildings capped from {base.buildings} to "
                                    f"{counts['buildings']} so the {GRID_SWEEP[0]}-cell grid is valid"},
                 "runs": by_grid,
                 RATIO_KEY: ratio,
                 "step_time_ratio_with_resets": ratio_with_resets},
    }


def memory_probe(steps: int = 10) -> dict:
    """Run in a fresh interpreter (see ``memory``): RSS delta first, then tracemalloc on a second world."""
    cfg = load_scenario("paper", uavs=150)
    rng = np.random.default_rng(0)
    rss0 = vm_kb("VmRSS")
    world = World(cfg, seed=0)
    world.reset(0)
    for _ in range(steps):
        obs, *_ = world.step(rng.integers(0, 11, size=cfg.uavs))
    rss_delta = (vm_kb("VmRSS") - rss0) / 1024
    tracemalloc.start()
    world2 = World(cfg, seed=1)
    world2.reset(1)
    for _ in range(steps):
        world2.step(rng.integers(0, 11, size=cfg.uavs))
    current, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"config": {"preset": "paper", "uavs": cfg.uavs, "steps_after_reset": steps},
            "tracemalloc_current_mb": current / 2**20, "tracemalloc_peak_mb": peak / 2**20,
            "rss_delta_mb": rss_delta, "rss_mb": vm_kb("VmRSS") / 1024,
            "obs_mb": obs.nbytes / 2**20, "obs_shape": list(obs.shape)}


def memory() -> dict:
    """The world's memory, measured in a fresh process so earlier worlds do not blur the RSS delta."""
    out = subprocess.run([sys.executable, "-m", "bench.env_bench", "--memory-probe"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    if out.returncode != 0:
        raise RuntimeError(f"memory probe failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def peer(seconds: float) -> dict:
    """DSSE, 150 drones on 128x128, in its own venv."""
    return run_peer(PEER_VENV, [DSSE_PIN], "DSSE", shared_dir() / "bench" / "peer_dsse.py",
                    ["--drones", "150", "--grid", "128", "--seconds", f"{seconds:g}"], seconds + 600,
                    env={"SDL_VIDEODRIVER": "dummy"})


def plot(report: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    runs = report["scaling"]["uavs"]["runs"]
    left.plot([r["uavs"] for r in runs], [r["agent_steps_per_s"] for r in runs], "o-",
              label="DREUS (128x128)")
    grid_runs = report["scaling"]["grid"]["runs"]
    right.plot([r["grid"][0] for r in grid_runs], [r["us_per_step"] for r in grid_runs], "o-",
               label="DREUS, 150 UAVs")
    dsse = report["peer"].get("result")
    if dsse:
        left.plot([dsse["drones"]], [dsse["agent_steps_per_s"]], "r*", ms=14, label="DSSE 1.1.9 (128x128)")
        right.plot([dsse["grid"]], [1e6 / dsse["env_steps_per_s"]], "r*", ms=14,
                   label="DSSE 1.1.9, 150 drones")
    left.set(xlabel="UAVs", ylabel="agent-steps/s", title="Throughput vs swarm size (random actions)")
    right.set(xlabel="grid side (cells)", ylabel="us per env step", title="Step time vs area", xscale="log")
    right.minorticks_off()
    right.set_xticks(list(GRID_SWEEP), [str(g) for g in GRID_SWEEP])
    for ax in (left, right):
        ax.set_ylim(0, ax.get_ylim()[1] * 1.25)
    for ax in (left, right):
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary(report: dict) -> Table:
    table = Table(title="DREUS environment benchmark")
    for col in ("measurement", "agent-steps/s", "us/step", "note"):
        table.add_column(col, justify="left" if col in ("measurement", "note") else "right")
    h = report["headline"]
    table.add_row("headline: paper, 150 UAVs", f"{h['agent_steps_per_s']:,.0f}", f"{h['us_per_step']:,.0f}",
                  f"median of {h['config']['repeats']}")
    dsse = report["peer"].get("result")
    if dsse:
        table.add_row("DSSE 1.1.9, 150 drones, 128", f"{dsse['agent_steps_per_s']:,.0f}",
                      f"{1e6 / dsse['env_steps_per_s']:,.0f}",
                      f"ratio ours/DSSE = {report['peer']['ratio']:.2f}")
    else:
        table.add_row("DSSE", "-", "-", report["peer"].get("error", "skipped")[:60])
    for r in report["batched"]["runs"]:
        where = f"over {r['workers']} processes" if r["workers"] else "in one process"
        table.add_row(f"{r['n_envs']} paper worlds {where}", f"{r['agent_steps_per_s']:,.0f}",
                      f"{r['us_per_step']:,.0f}", f"{r['n_envs'] * 150} UAVs in all")
    fit, grid = report["scaling"]["uavs"]["fit_us_per_step_vs_uavs"], report["scaling"]["grid"]
    for r in report["scaling"]["uavs"]["runs"] + grid["runs"]:
        table.add_row(f"{r['uavs']} UAVs, {r['grid'][0]}x{r['grid'][1]}", f"{r['agent_steps_per_s']:,.0f}",
                      f"{r['us_per_step']:,.0f}", f"{r['us_per_step_excl_reset']:,.0f} us/step excl. resets")
    table.add_row("fit us/step vs UAVs", "", "", f"{fit['slope_us_per_uav']:.2f} us/UAV + "
                  f"{fit['intercept_us']:.0f} us, R^2 {fit['r2']:.3f}")
    table.add_row(f"step time {GRID_SWEEP[-1]} / {GRID_SWEEP[0]} grid", "", "",
                  f"{grid[RATIO_KEY]:.2f} (excl. resets)")
    m = report["memory"]
    table.add_row("memory, paper preset", "", "", f"tracemalloc {m['tracemalloc_current_mb']:.1f} MB, "
                  f"RSS delta {m['rss_delta_mb']:.1f} MB")
    for name, ok in report["targets"].items():
        table.add_row(f"target {name}", "", "", {True: "met", False: "NOT met", None: "not measured"}[ok])
    return table


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "env.json")
    p.add_argument("--seconds", type=float, default=4.0, help="wall time per measurement")
    p.add_argument("--no-peer", action="store_true", help="skip the DSSE peer")
    p.add_argument("--quick", action="store_true", help="tiny durations (smoke test)")
    p.add_argument("--memory-probe", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.memory_probe:
        print(json.dumps(memory_probe()))
        return 0
    seconds = 0.1 if a.quick else a.seconds
    t_start = time.perf_counter()
    report: dict = {"date": datetime.now(UTC).isoformat(timespec="seconds"), "machine": machine(),
                    "seconds_per_measurement": seconds, "quick": a.quick}
    log.log(f"headline: paper preset, 150 UAVs, 3 x {seconds:g} s")
    report["headline"] = headline(seconds)
    log.log(f"batched: {BATCH_SWEEP} paper worlds in one batch")
    report["batched"] = batched(seconds)
    log.log("scaling: UAVs on 128x128, then grids at 150 UAVs")
    report["scaling"] = scaling(seconds)
    log.log("memory: paper preset in a fresh process")
    report["memory"] = memory()
    if a.no_peer:
        report["peer"] = {"skipped": "--no-peer"}
    else:
        report["peer"] = peer(1.0 if a.quick else max(seconds, 5.0))
        if "result" in report["peer"]:
            dsse = report["peer"]["result"]["agent_steps_per_s"]
            report["peer"]["ratio"] = report["headline"]["agent_steps_per_s"] / dsse
            report["peer"]["ratio_note"] = "ours / DSSE agent-steps/s, 150 agents on 128x128, same run"
        else:
            log.log(f"[yellow]peer not measured: {report['peer'].get('error', '')[:200]}")
    ratio = report["peer"].get("ratio")
    mem = max(report["memory"]["tracemalloc_current_mb"], report["memory"]["rss_delta_mb"])
    grid = report["scaling"]["grid"]
    report["targets"] = {
        "agent_steps_per_s >= 1e6": report["headline"]["agent_steps_per_s"] >= 1e6,
        "batched or 2 processes agent_steps_per_s >= 1e6":
            report["batched"]["best"]["agent_steps_per_s"] >= 1e6,
        "memory_mb < 200": mem < 200,
        "faster than DSSE (ratio >= 1)": None if ratio is None else ratio >= 1.0,
        "step time linear in UAVs (R^2 >= 0.95)":
            report["scaling"]["uavs"]["fit_us_per_step_vs_uavs"]["r2"] >= 0.95,
        "step time independent of area (256/64 ratio <= 1.25)": grid[RATIO_KEY] <= 1.25,
    }
    report["targets_note"] = ("memory_mb = the larger of tracemalloc current and RSS delta; the 1e6 and "
                              "200 MB targets come from the issue; the other thresholds are this bench's own")
    return finish(report, a.out, "env_scaling.png", plot, summary, t_start)


if __name__ == "__main__":
    sys.exit(main())
