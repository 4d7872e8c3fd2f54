"""Bus benchmark: the swarm as separate processes over the real Zenoh router on loopback, beside in-process.

    python -m bench.bus_bench --out bench/results/bus.json [--procs 2] [--episodes 1] [--quick]

Per variant (UAVs acting only with ``--no-learn``, then learning), the bench starts a router
(``services.launch.start_router``), the UAV processes (``dreus uav``, ``--k 0``, no aggregator), waits
for every UAV's liveliness token, then starts ``dreus env``. Its own session (role ``bench``) stamps
every Tick on arrival (ticks/s, tick interval p50 / p99) and counts the bytes of the observations it
receives. Bytes/s per UAV is an estimate: encoded message sizes times the message rates. The same
scenario runs in-process (``Trainer.run_episode``; and World + ``BatchedDQN.act`` alone) for the
slowdown. Every process started is stopped (SIGTERM, SIGKILL after 5 s), on errors too.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from bench.common import machine
from services.aggregator.federated import AggregatorConfig
from services.common import codec
from services.common.bus import Bus, BusConfig
from services.env.config import load_scenario
from services.env.observe import ObsLayout
from services.env.world import World, episode_seed
from services.launch import CLI, Service, start_router
from services.train.trainer import TrainConfig, Trainer
from services.uav.dqn import BatchedDQN, DQNConfig

ROOT = Path(__file__).resolve().parents[1]
REPLAY = {"buffer_size": 2000, "srmb_size": 500}
DEADLINE_MS = 1000
TARGET_TICKS_PER_S = 10.0
VARIANTS = {"no_learn": False, "learn": True}
log = Console(stderr=True, log_path=False)


def message_sizes(cfg) -> dict:
    """Encoded payload bytes of one message of each kind on the tick's path (paper layout: 269 floats)."""
    dim, t, u = ObsLayout.of(cfg).size, cfg.max_steps // 2, cfg.uavs // 2
    msgs = {"obs": codec.obs_to_msg(t, 0, u, np.zeros(dim, np.float32)),
            "action": codec.Action(tick=t, uav_id=u, action=5),
            "state": codec.UavState(tick=t, uav_id=u, x=cfg.size_x // 2, y=cfg.size_y // 2, z=cfg.size_z // 2,
                                    reward=1.25, status=codec.UavState.FLYING),
            "tick": codec.Tick(mission="bench-learn", tick=t, deadline_ms=DEADLINE_MS, world_time_s=t * cfg.step_s)}
    return {"obs_dim": dim, **{k: len(codec.encode(m)) for k, m in msgs.items()}}


def interval_stats(stamps: list[float]) -> dict:
    if len(stamps) < 2:
        raise RuntimeError(f"only {len(stamps)} Tick messages reached the bench subscriber")
    gaps = np.diff(stamps) * 1e3
    at_deadline = gaps >= 0.95 * DEADLINE_MS
    return {"ticks": len(stamps), "seconds": stamps[-1] - stamps[0], "ticks_per_s": (len(stamps) - 1) /
            (stamps[-1] - stamps[0]), "interval_ms": {q: float(np.percentile(gaps, p)) for q, p in (
                ("p50", 50), ("p99", 99))} | {"max": float(gaps.max()), "mean": float(gaps.mean())},
            "ticks_at_deadline": int(at_deadline.sum()),
            "ticks_per_s_without_deadline_ticks": float(1e3 / gaps[~at_deadline].mean()) if (~at_deadline).any()
            else 0.0}


def in_process(scenario: str, learn: bool) -> dict:
    """One episode in this process: Trainer.run_episode (learning), or World + act only."""
    cfg, dqn = load_scenario(scenario), DQNConfig(**REPLAY)
    if learn:
        with tempfile.TemporaryDirectory() as tmp:
            trainer = Trainer(TrainConfig(scenario=scenario, episodes=1, dqn=dqn,
                                          aggregator=AggregatorConfig(name="none")), Path(tmp))
            rate = trainer.run_episode()["agent_steps_per_s"]
    else:
        torch.set_num_threads(2)
        world = World(cfg)
        learner = BatchedDQN(world.n_agents, world.layout, cfg.size_z, dqn)
        obs, _ = world.reset(episode_seed(0, 0))
        t0, done, steps = time.perf_counter(), False, 0
        while not done:
            obs, _, _, truncated, _ = world.step(learner.act(torch.from_numpy(obs)).numpy())
            steps, done = steps + 1, bool(truncated.all())
        rate = steps * world.n_agents / (time.perf_counter() - t0)
    what = "Trainer.run_episode (act, step, replay, training)" if learn else "World.step + BatchedDQN.act"
    return {"what": what, "agent_steps_per_s": rate, "ticks_per_s": rate / cfg.uavs}


def _tail(path: Path, n: int = 1500) -> str:
    return path.read_text(errors="replace")[-n:] if path.exists() else ""


def service_mode(scenario: str, procs: int, learn: bool, episodes: int, logs: Path, count_obs: bool = True) -> dict:
    """One mission over the router; the bench's own session stamps ticks and counts observation bytes."""
    cfg = load_scenario(scenario)
    mission = "bench-learn" if learn else "bench-nolearn"
    per = -(-cfg.uavs // procs)
    services: list[Service] = []
    stamps: list[float] = []
    obs = {"bytes": 0, "count": 0, "last": 0.0}
    alive: set[str] = set()
    ready = threading.Event()

    def on_tick(key: str, msg: codec.Tick) -> None:
        if not msg.mission_over:
            stamps.append(time.perf_counter())

    def on_obs(key: str, msg: codec.Observation) -> None:
        obs["bytes"] += msg.ByteSize()
        obs["count"] += 1
        obs["last"] = time.perf_counter()

    def on_alive(ident: str, up: bool) -> None:
        (alive.add if up else alive.discard)(ident)
        if len(alive) >= cfg.uavs:
            ready.set()

    load0 = os.getloadavg()[0]
    try:
        router, endpoint = start_router(logs)
        services.append(router)
        bus_args = ["--router", endpoint, "--mission", mission]
        for lo in range(0, cfg.uavs, per):
            ids = f"{lo}-{min(lo + per, cfg.uavs) - 1}"
            replay = ["--buffer-size", str(REPLAY["buffer_size"]), "--srmb-size", str(REPLAY["srmb_size"])]
            svc = Service(f"uav {ids}", [*CLI, "uav", "--ids", ids, "--scenario", scenario, "--k", "0", *bus_args,
                                         *replay, *([] if learn else ["--no-learn"])], True,
                          log=logs / f"{mission}-uav-{ids}.log")
            svc.start()
            services.append(svc)
        with Bus(BusConfig(mission=mission, connect=(endpoint,)), "bench", 0) as bus:
            bus.subscribe(bus.keys.tick, codec.Tick, on_tick)
            if count_obs:
                bus.subscribe(bus.keys.uav("*", "obs"), codec.Observation, on_obs)
            bus.watch_alive("uav", on_alive)
            t_up, end = time.perf_counter(), time.monotonic() + 300
            while not ready.wait(0.2):
                dead = [s.name for s in services if s.proc.poll() is not None]
                if dead or time.monotonic() > end:
                    raise RuntimeError(f"UAVs not up ({len(alive)}/{cfg.uavs}; dead: {dead}): "
                                       f"{_tail(logs / f'{mission}-uav-0-{per - 1}.log')}")
            up_s = time.perf_counter() - t_up
            env = Service("env", [*CLI, "env", "--scenario", scenario, "--episodes", str(episodes),
                                  "--deadline-ms", str(DEADLINE_MS), *bus_args], False, log=logs / f"{mission}-env.log")
            env.start(stdout=subprocess.PIPE)
            services.append(env)
            out, _ = env.proc.communicate(timeout=60 + 2 * episodes * cfg.max_steps * DEADLINE_MS / 1000)
            time.sleep(0.2)  # the last samples in flight
            counts = bus.stats()
        if env.proc.returncode != 0:
            raise RuntimeError(f"env exited with {env.proc.returncode}: {_tail(logs / f'{mission}-env.log')}")
    finally:
        for s in reversed(services):
            s.stop()
    rows = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    result = interval_stats(stamps)
    span = max(obs["last"] - stamps[0], 1e-9)
    expected = cfg.uavs * rows[-1]["tick"] if count_obs and rows else 0  # env ticks count every obs round
    return {**result, "uavs": cfg.uavs, "processes": len(services) - 2, "uavs_up_s": up_s,
            "episodes": rows, "late_actions": sum(r["late_actions"] for r in rows),
            "obs_received": {"messages": obs["count"], "bytes": obs["bytes"], "mean_bytes": obs["bytes"] /
                             max(obs["count"], 1), "bytes_per_uav_per_s": obs["bytes"] / cfg.uavs / span,
                             "expected": expected, "missed": expected - obs["count"] if expected else 0},
            "bench_bus_counts": {k: v for k, v in counts.items() if isinstance(v, int)},
            "loadavg_1m": {"before": load0, "after": os.getloadavg()[0]}}


def bytes_estimate(sizes: dict, ticks_per_s: float, uavs: int, procs: int) -> dict:
    per_tick = sizes["obs"] + sizes["action"] + sizes["state"] + sizes["tick"] * procs / uavs
    return {"bytes_per_uav_per_s": per_tick * ticks_per_s, "swarm_bytes_per_s": per_tick * ticks_per_s * uavs,
            "payload_bytes_per_uav_per_tick": per_tick, "obs_bytes_per_uav_per_s": sizes["obs"] * ticks_per_s}


def summary(report: dict) -> Table:
    c = report["config"]
    table = Table(title=f"DREUS bus benchmark: {c['uavs']} UAVs ({c['scenario']}), {c['processes']} UAV processes")
    for col in ("measurement", "ticks/s", "interval p50 ms", "p99 ms", "bytes/s per UAV", "note"):
        table.add_column(col, justify="left" if col in ("measurement", "note") else "right")
    for name, v in report["variants"].items():
        s, p = v["service"], v["in_process"]
        table.add_row(f"in-process, {name}", f"{p['ticks_per_s']:,.1f}", "", "", "",
                      f"{p['agent_steps_per_s']:,.0f} agent-steps/s")
        table.add_row(f"service, {name}", f"{s['ticks_per_s']:,.2f}", f"{s['interval_ms']['p50']:,.0f}",
                      f"{s['interval_ms']['p99']:,.0f}", f"{v['bytes']['bytes_per_uav_per_s']:,.0f} (est.)",
                      f"slowdown x{v['slowdown']:.1f}; obs {s['obs_received']['bytes_per_uav_per_s']:,.0f} B/s/UAV "
                      f"measured vs {v['bytes']['obs_bytes_per_uav_per_s']:,.0f} est.; "
                      f"late actions {s['late_actions']}, {s['ticks_at_deadline']} ticks at the deadline")
    for name, ok in report["targets"].items():
        table.add_row(f"target {name}", "", "", "", "", {True: "met", False: "NOT met", None: "not measured"}[ok])
    return table


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "bus.json")
    p.add_argument("--procs", type=int, help="UAV processes (default 2, one per core of this machine)")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="small preset, 2 UAV processes (smoke test)")
    p.add_argument("--no-count-obs", action="store_true", help="the bench subscribes to the Tick only")
    a = p.parse_args(argv)
    scenario, procs = ("small", a.procs or 2) if a.quick else ("paper", a.procs or 2)
    cfg = load_scenario(scenario)
    t_start = time.perf_counter()
    sizes = message_sizes(cfg)
    report: dict = {"date": datetime.now(UTC).isoformat(timespec="seconds"),
                    "machine": {**machine(), "loadavg_1m": os.getloadavg()[0]}, "quick": a.quick,
                    "config": {"scenario": scenario, "uavs": cfg.uavs, "processes": procs, "episodes": a.episodes,
                               "max_steps": cfg.max_steps, "deadline_ms": DEADLINE_MS, "replay": REPLAY,
                               "k": 0, "aggregator": "none", "transport": "tcp loopback via one dreus router",
                               "bench_subscriber": "role bench: Tick" + ("" if a.no_count_obs else
                                                                         " + every UAV's obs (the router fans them out "
                                                                         "to it too, an extra load that is included)")},
                    "message_bytes": sizes, "variants": {}}
    with tempfile.TemporaryDirectory(prefix="bus-bench-") as tmp:
        for name, learn in VARIANTS.items():
            log.log(f"{name}: in-process episode on {scenario}")
            inproc = in_process(scenario, learn)
            log.log(f"{name}: {inproc['ticks_per_s']:,.1f} ticks/s in-process; now {procs} UAV processes + env")
            svc = service_mode(scenario, procs, learn, a.episodes, Path(tmp), not a.no_count_obs)
            log.log(f"{name}: {svc['ticks_per_s']:,.2f} ticks/s over the bus, p99 {svc['interval_ms']['p99']:,.0f} ms")
            report["variants"][name] = {"in_process": inproc, "service": svc,
                                        "bytes": bytes_estimate(sizes, svc["ticks_per_s"], cfg.uavs, procs),
                                        "slowdown": inproc["ticks_per_s"] / svc["ticks_per_s"]}
    report["bytes_note"] = ("estimate: encoded payload bytes (obs + action + state + the tick's share, tick x "
                            "processes / UAVs) x ticks/s, one way; no Zenoh/TCP framing; every message crosses "
                            "loopback twice (to the router and from it). obs_received is measured by the bench.")
    report["targets"] = {f"{n} >= {TARGET_TICKS_PER_S:g} ticks/s (150 UAVs)":
                         None if a.quick else v["service"]["ticks_per_s"] >= TARGET_TICKS_PER_S
                         for n, v in report["variants"].items()}
    report["targets_note"] = "from the issue; not measured with --quick (small preset)"
    report["machine"]["loadavg_1m_end"] = os.getloadavg()[0]
    report["bench_seconds"] = time.perf_counter() - t_start
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(report, indent=2) + "\n")
    Console(width=None if sys.stdout.isatty() else 140).print(summary(report))
    log.log(f"wrote {a.out} in {report['bench_seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
