"""``dreus experiment calibrate``: does the world leave room to learn and to tell swarm sizes apart?

No training: the non-learning baselines (random, greedy, lawnmower) fly the preset at each swarm
size on the same held-out seeds, and the report checks the separation that the paper's figures
imply (its coverage of 65 / 92 / 97 % at 50 / 100 / 150 UAVs is what independent UAVs visiting one
cell a step would reach when 50 UAVs x 300 steps make about as many visits as there are free
cells). A world where a baseline already covers everything cannot show what learning buys, nor
which swarm size is better: that is what this experiment guards against.
"""

from __future__ import annotations

import numpy as np

from services.env.config import load_scenario
from services.experiments import figures
from services.experiments.base import Context
from services.experiments.measure import first_reaching, spread
from services.experiments.report import Claim, Report, Table, fmt, pm

POLICIES = ("random", "greedy", "lawnmower")
#: Why the paper preset is what it is (deploy/scenarios/paper.yaml), printed in the report.
CHOICES = [
    "Coverage is the paper's rule: a cell is visited when a UAV is over it. Under the camera rule "
    "(`wide-camera`, the preset before) one UAV marked up to 49 cells a step and 50 UAVs covered 99.8 %.",
    "128x128 cells of 10 m and 300 steps: 50 UAVs make 15,000 cell visits for about 14,500 free cells (1x), "
    "100 UAVs 2x, 150 UAVs 3x, the capacity the paper's 65 / 92 / 97 % imply.",
    "A step is 2 s, so UAVs fly 5 m/s (a survey pace for small multirotors) and walkers 1.0-1.4 m/s cover "
    "0.2-0.3 cells a step: no survivor outruns a UAV.",
    "30 % of the towers reach the top flight level (high-rises, masts, cranes) and 1,500 debris cubes (1 % of "
    "the air) drift 0.5 m/s: flying high is not free of obstacles, and low flight is blocked by every tower.",
    "The camera recognises a person within one cell of the nadir from 50 m up (footprint slope 0.2, a 3x3 "
    "square) with probability 0.95 exp(-0.3 (d - 1)), d in cells: wide, high views trade off against a "
    "lower chance of recognition, and survivors found no longer saturate with 50 UAVs.",
]
LEVELS = (50, 90)  # % of the area covered / of the survivors found


def steps_to(per_step: list[float], level: float) -> int | None:
    """The first step (1-based) at which a per-step percentage reaches ``level`` (None: never)."""
    hit = first_reaching(np.asarray(per_step, dtype=float), level)
    return None if hit is None else hit + 1


def summarise(episodes: list[dict], survivors: int) -> dict:
    """End-of-episode means and steps to 50 / 90 % of coverage and survivors found, per episode."""
    out = {"coverage_pct": spread([e["coverage_pct"] for e in episodes]),
           "survivors_found_pct": spread([e["survivors_found_pct"] for e in episodes]),
           "collisions": spread([e["collisions"] for e in episodes]),
           "per_seed": [{k: e[k] for k in ("seed", "coverage_pct", "survivors_found_pct", "collisions")}
                        for e in episodes]}
    for level in LEVELS:
        out[f"steps_to_{level}_coverage"] = [steps_to(e["coverage_per_step"], level) for e in episodes]
        found = [np.asarray(e["found_per_step"]) / max(survivors, 1) * 100 for e in episodes]
        out[f"steps_to_{level}_found"] = [steps_to(f, level) for f in found]
    out["coverage_per_step"] = np.mean([e["coverage_per_step"] for e in episodes], axis=0).round(2).tolist()
    out["found_per_step_pct"] = np.mean([np.asarray(e["found_per_step"]) / max(survivors, 1) * 100
                                         for e in episodes], axis=0).round(2).tolist()
    return out


def _steps(values: list[int | None]) -> str:
    reached = [v for v in values if v is not None]
    if not reached:
        return "never"
    text = fmt(float(np.mean(reached)), 0)
    return text if len(reached) == len(values) else f"{text} ({len(reached)}/{len(values)})"


def targets(res: dict[int, dict[str, dict]]) -> list[Claim]:
    """The separation the world must show (the world-fidelity issue's targets), each met or not."""
    sizes = sorted(res)
    cov = {n: {p: res[n][p]["coverage_pct"]["mean"] for p in POLICIES} for n in sizes}
    claims = []

    def claim(text: str, ours: str, ok: bool) -> None:
        claims.append(Claim(text, ours, "agrees" if ok else "differs"))

    lo, hi = sizes[0], sizes[-1]
    for p in ("greedy", "lawnmower"):
        claim(f"{p} covers less than 90 % with {lo} UAVs (room to learn)", f"{fmt(cov[lo][p])} %", cov[lo][p] < 90)
    if len(sizes) > 1:
        mid = sizes[1]
        claim(f"greedy with {mid} UAVs covers at least 5 points more than with {lo}",
              f"{fmt(cov[mid]['greedy'])} vs {fmt(cov[lo]['greedy'])} %", cov[mid]["greedy"] >= cov[lo]["greedy"] + 5)
    claim(f"random covers less than 90 % with {hi} UAVs", f"{fmt(cov[hi]['random'])} %", cov[hi]["random"] < 90)
    steps = [cov[n]["random"] for n in sizes]
    rising = all(b >= a + 5 for a, b in zip(steps, steps[1:], strict=False))
    claim("random coverage rises with swarm size by at least 5 points a size",
          " < ".join(f"{fmt(v)}" for v in steps) + " %", rising)
    return claims


def calibrate(ctx: Context) -> Report:
    cfg = load_scenario(ctx.scale.scenario)
    res = {n: {p: summarise(ctx.evaluate(n, p), cfg.survivors) for p in POLICIES} for n in ctx.scale.uavs}
    report = Report("calibrate", "Calibration: the baselines at every swarm size", "(none: the world's own check)",
                    {k: v for k, v in ctx.scale.describe().items() if k != "training episodes"}, ctx.command)
    rows = []
    for n, per in res.items():
        for p, s in per.items():
            rows.append([n, p, pm(s["coverage_pct"]), pm(s["survivors_found_pct"]), pm(s["collisions"], 0),
                         *(_steps(s[f"steps_to_{lv}_{what}"]) for what in ("coverage", "found") for lv in LEVELS)])
    header = ["UAVs", "policy", "coverage %", "survivors found %", "collisions",
              *(f"steps to {lv} % {what}" for what in ("covered", "found") for lv in LEVELS)]
    report.tables.append(Table("calibration", f"End of episode ({cfg.max_steps} steps) and steps to 50 / 90 %, "
                               f"{ctx.scale.eval_episodes} held-out seeds", header, rows))
    units = cfg.units()
    report.tables.append(Table("world", "The preset's rules and physical units", ["field", "value"],
                               [[k, fmt(v, 3) if isinstance(v, float) else v] for k, v in {
                                   "coverage_rule": cfg.coverage_rule,
                                   "grid": f"{cfg.size_x}x{cfg.size_y}x{cfg.size_z}",
                                   "survivors": cfg.survivors, "buildings": cfg.buildings,
                                   "tall_share": cfg.tall_share, "debris": cfg.debris,
                                   "footprint_slope": cfg.footprint_slope, "detect_decay": cfg.detect_decay,
                                   **units}.items()]))
    report.claims.extend(targets(res))
    fig, axes = figures.figure(2)
    for j, (n, per) in enumerate(res.items()):
        for k, (p, s) in enumerate(per.items()):
            style = ("-", "--", ":")[k]
            axes[0].plot(np.arange(1, len(s["coverage_per_step"]) + 1), s["coverage_per_step"], style,
                         color=f"C{j}", label=f"{p}, {n} UAVs")
            axes[1].plot(np.arange(1, len(s["found_per_step_pct"]) + 1), s["found_per_step_pct"], style,
                         color=f"C{j}", label=f"{p}, {n} UAVs")
    for ax, label in zip(axes, ("area covered (%)", "survivors found (%)"), strict=True):
        ax.set_xlabel("step")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    report.figures.append(figures.save(fig, ctx.out / "calibration.png"))
    report.data["results"] = {str(n): per for n, per in res.items()}
    report.data["world"] = {"coverage_rule": cfg.coverage_rule, **units}
    report.notes.append(f"Scenario `{cfg.name}`: colour = swarm size, line style = policy (solid random, "
                        "dashed greedy, dotted lawnmower).")
    report.notes.extend(CHOICES)
    return report
