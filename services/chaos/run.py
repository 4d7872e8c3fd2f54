"""``dreus chaos``: a mission with all services under a fault profile, beside a fault-free run, and a report.

Both runs are ``dreus up`` missions of the same scenario and seed (so the same world), each in its
own folder and under its own mission id; the faulted one carries a :class:`ChaosHook`. Every
service process is started with ``DREUS_CHAOS=1`` so that its bus session follows the link rules
the hook publishes. After each run the invariants are checked from the files it left
(``invariants.py``) and from what the hook saw; ``report.py`` writes JSON, markdown and a PNG.
Exit code 0 when every invariant holds, 1 otherwise, 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console

from services.chaos.controller import ChaosHook
from services.chaos.invariants import rounds, writes
from services.chaos.profile import NO_FAULTS, Profile, load_profile
from services.common.config import add_field_option, check, config_from_args, setting
from services.launch import Mission, up


@dataclass(frozen=True)
class ChaosConfig:
    profile: str = "lossy-radio"
    scenario: str = "small"
    uavs: int | None = None
    seed: int = setting(0, 0, 2**32 - 1)
    episodes: int = setting(3, 1, 100_000)
    per_process: int = setting(2, 1, 100_000, doc="UAVs per UAV process (attrition kills processes)")
    time_scale: float = setting(1.0, 0.001, 1000.0, doc="multiplies every fault's start and duration")
    perception: str = setting("sim", choices=("sim", "real", "off"))
    deadline_ms: int = setting(500, 1, 600_000)
    k: int = setting(1, 0, 1000, doc="local steps between federated rounds, in episodes")
    recovery_s: float = setting(5.0, 0.1, 3600.0,
                                doc="the restart time reported against (a figure: the 2 cores are often busy)")
    strict_recovery: bool = False  # True: a restart slower than recovery_s fails the run (an invariant)
    baseline: bool = True
    out: Path = field(default_factory=lambda: Path("runs/chaos"))

    def __post_init__(self) -> None:
        check(self)


def run_mission(cfg: ChaosConfig, profile: Profile, out: Path, console: Console) -> dict[str, Any]:
    """One mission under ``profile`` (``NO_FAULTS`` for the baseline); its run record with invariants."""
    from services.env.config import load_scenario

    world = load_scenario(cfg.scenario, **({"uavs": cfg.uavs} if cfg.uavs else {}))
    mission = f"chaos-{profile.name}-{cfg.seed}"[:64]
    # a fresh mission: a previous run's database, outboxes and aggregator state in this folder would be
    # counted as this run's writes (or resumed as its rounds)
    shutil.rmtree(out, ignore_errors=True)
    hook = ChaosHook(profile, cfg.seed, mission, db_file=out / "dreus.sqlite")
    m = Mission(scenario=cfg.scenario, uavs=cfg.uavs, episodes=cfg.episodes, per_process=cfg.per_process,
                aggregator="fedavg", k=cfg.k, mission=mission, seed=cfg.seed, deadline_ms=cfg.deadline_ms,
                restarts=10, perception=cfg.perception, out=out)
    saved = {v: os.environ.get(v) for v in ("DREUS_CHAOS", "DREUS_CHAOS_SEED")}
    os.environ.update(DREUS_CHAOS="1", DREUS_CHAOS_SEED=str(cfg.seed))
    start, wall0 = time.monotonic(), time.time()
    try:
        rc = up(m, console, hook)
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value
    wall_s = time.monotonic() - start
    seen = hook.record()
    episodes = _episodes(out, hook)
    written, pending = writes(out)
    record = {"profile": profile.name, "scenario": cfg.scenario, "seed": cfg.seed, "uavs": world.uavs,
              "episodes_planned": cfg.episodes, "episodes": episodes, "time_scale": cfg.time_scale,
              "wall_s": round(wall_s, 1), "returncode": rc, "faults": seen["faults"], "samples": seen["samples"],
              "restarts": seen["restarts"], "skipped": seen["skipped"], "proxy": seen["proxy"], "netns": seen["netns"],
              "writes": written, "outbox_pending": pending,
              "rounds": _rounds(out, seen["faults"], wall0, (hook.t0 or start) - start)}
    record["invariants"] = invariants(cfg, record, hook)
    return record


def _episodes(out: Path, hook: ChaosHook) -> list[dict]:
    """The env's episode rows, each with the time (s from the run's start) its last tick was seen."""
    path = out / "episodes.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
    for r in rows:
        r["t"] = next((t for t, tick in hook.ticks if tick >= r["tick"]), hook.ticks[-1][0] if hook.ticks else 0.0)
    return rows


def _rounds(out: Path, faults: list[dict], wall0: float, offset: float) -> dict[str, int]:
    """Federated rounds done by the start of the first windowed fault, by its end, and at the end."""
    done = [(t - wall0 - offset, r) for t, r in rounds(out / "aggregator.log")]
    windows = [f for f in faults if f["end_s"] > f["start_s"]]

    def by(t: float) -> int:
        return max((r for s, r in done if s <= t), default=0)

    if not windows:
        return {"at_end": by(float("inf"))}
    return {"at_fault_start": by(windows[0]["start_s"]), "at_fault_end": by(max(f["end_s"] for f in windows)),
            "at_end": by(float("inf"))}


def invariants(cfg: ChaosConfig, rec: dict, hook: ChaosHook) -> list[dict]:
    out = []

    def add(name: str, ok: bool, value: Any, detail: str) -> None:
        out.append({"name": name, "ok": bool(ok), "value": value, "detail": detail})

    done = len(rec["episodes"])
    add("mission completed", rec["returncode"] == 0 and done == cfg.episodes, done,
        f"{done} of {cfg.episodes} episodes, dreus up exit code {rec['returncode']}")
    for what in ("sightings", "cells", "damage"):
        w = rec["writes"][what]
        if w["produced"]:
            add(f"no {what} write lost", w["lost"] == 0, w["lost"],
                f"{w['produced']} produced, {w['committed']} committed, {w['dead_letters']} dead-lettered")
            add(f"no {what} write applied twice", w["duplicates"] == 0, w["duplicates"], "by write id")
            add(f"no {what} write refused", w["dead_letters"] == 0, w["dead_letters"],
                "faults delay and drop messages; none should make the database refuse a write")
    end = rec["episodes"][-1]["t"] if rec["episodes"] else 0.0
    late = [f["label"] for f in rec["faults"] if f["end_s"] > end]
    add("every fault ended before the mission did", not late, len(late),
        "otherwise the run cannot show recovery (more --episodes, or a smaller --time-scale): " + "; ".join(late)
        if late else f"mission ended at {end:.1f} s")
    last = rec["episodes"][-1]["uavs_alive"] if rec["episodes"] else 0
    add("every UAV back in the swarm at the end", last == rec["uavs"], last,
        f"UAVs the env saw on the bus in the last episode, of {rec['uavs']}")
    pending = rec["outbox_pending"]
    add("outboxes empty at the end", pending == 0, pending, "writes still waiting for an ack")
    for r in rec["restarts"]:  # coming back is an invariant; how fast is a figure unless --strict-recovery
        back, bound = r["back_s"], cfg.recovery_s
        when = f"SIGKILLed at {r['at_s']:.1f} s; " + ("never back" if back is None else
                                                      f"token back after {back:.2f} s")
        if cfg.strict_recovery:
            add(f"{r['service']} back within {bound:g} s", back is not None and back <= bound, back, when)
            continue
        if back is not None:
            when += f" (within the {bound:g} s figure)" if back <= bound else \
                f" (over the {bound:g} s figure; an invariant only with --strict-recovery)"
        add(f"{r['service']} back after its SIGKILL", back is not None, back, when)
    for f in rec["faults"]:
        if f["end_s"] > f["start_s"]:
            ticks = hook.ticks_in(f["start_s"], f["end_s"])
            add(f"swarm kept flying: {f['label']}", ticks > 0, ticks,
                f"world ticks during {f['start_s']:.0f}-{f['end_s']:.0f} s")
    ground = [f for f in rec["faults"] if f["kind"] in ("partition", "proxy")]
    if ground and cfg.k and "at_fault_end" in rec["rounds"]:
        r = rec["rounds"]
        add("federated rounds resume after the ground station is back", r["at_end"] > r["at_fault_end"],
            r["at_end"] - r["at_fault_end"], f"rounds: {r['at_fault_start']} at the outage, {r['at_fault_end']} "
                                             f"at its end, {r['at_end']} at the mission's end")
    return out


def chaos(cfg: ChaosConfig, console: Console | None = None) -> int:
    from services.chaos.report import console_table, write_report

    console = console or Console()
    profile = load_profile(cfg.profile).scaled(cfg.time_scale)
    cfg.out.mkdir(parents=True, exist_ok=True)
    baseline = None
    if cfg.baseline:
        console.print(f"[bold]fault-free run[/] (seed {cfg.seed})")
        baseline = run_mission(cfg, NO_FAULTS, cfg.out / "baseline", console)
    console.print(f"[bold]{profile.name}[/]: " + "; ".join(f.describe() for f in profile.faults))
    run = run_mission(cfg, profile, cfg.out / "faulted", console)
    paths = write_report(cfg.out, run, baseline)
    console.print(console_table(run, baseline))
    failed = [i["name"] for i in run["invariants"] if not i["ok"]]
    console.print(("[green]all invariants hold[/]" if not failed else f"[red]failed:[/] {'; '.join(failed)}")
                  + f"  (report: {paths.get('md', cfg.out / 'report.md')})")
    return 0 if not failed else 1


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("chaos", help="a mission under a fault profile beside a fault-free run: invariants + report")
    p.add_argument("--profile", required=True, help="a profile name (deploy/faults/NAME.yaml) or a YAML path")
    option = functools.partial(add_field_option, p, ChaosConfig)
    option("scenario", help="preset name (tiny, small, paper) or YAML path")
    p.add_argument("--uavs", type=int, help="swarm size (default: the scenario's)")
    option("seed", help="seeds the mission and the faults")
    option("episodes", help="episodes of each mission")
    for name in ("per_process", "time_scale"):
        option(name)
    option("perception", help="sim (light on 2 cores), or the real camera chain")
    option("deadline_ms", help="the env waits this long for actions each tick")
    option("k")
    option("recovery_s")
    option("strict_recovery", help="make --recovery-s an invariant: a slower restart fails the run")
    p.add_argument("--no-baseline", action="store_true", help="skip the fault-free run")
    option("out", metavar="DIR", help="the report, both runs' files and the figure go here")

    def run(a: argparse.Namespace) -> int:
        cfg = config_from_args(ChaosConfig, a, baseline=not a.no_baseline)
        load_profile(cfg.profile)  # a bad profile is a one-line error before anything starts
        return chaos(cfg)

    p.set_defaults(func=run)

