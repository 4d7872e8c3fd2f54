"""Evaluate a policy over seeded episodes and report metrics as a table, JSON and CSV.

Episode ``i`` of an evaluation with seed ``s`` uses world seed ``s + i`` and a policy seeded the
same way, so two policies evaluated with the same seed search identical worlds (debris and
survivors do not react to the UAVs) and their numbers compare like for like.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from services.env.config import WorldConfig
from services.env.rollout import rollout
from services.env.world import World
from services.uav.policies import make_policy

TABLE_KEYS = ("coverage_pct", "survivors_found_pct", "collisions", "reward", "buildings_assessed",
              "detection_distance_mean", "unique_cells_per_uav_mean")


def evaluate(cfg: WorldConfig, policy_name: str, episodes: int, seed: int,
             console: Console | None = None, checkpoint: str | None = None, traffic: bool = False,
             clearance: float = 0.0) -> list[dict]:
    """Run ``episodes`` seeded episodes with a live progress bar (``traffic``: with the traffic shield;
    ``clearance``: a checkpoint with the clearance shield of that margin)."""
    world = World(cfg, seed=seed)
    policy = make_policy(policy_name, cfg, seed, checkpoint, traffic, clearance)
    results = []
    columns = (TextColumn("[bold]{task.description}"), BarColumn(),
               TextColumn("{task.completed}/{task.total}"), TextColumn("{task.fields[last]}"),
               TimeElapsedColumn())
    with Progress(*columns, console=console) as progress:
        task = progress.add_task(f"{policy_name} on {cfg.name}", total=episodes, last="")
        for i in range(episodes):
            m = rollout(world, policy, seed + i)
            results.append(m)
            progress.update(task, advance=1, last=f"coverage {m['coverage_pct']:.1f}%  "
                            f"found {m['survivors_found_pct']:.1f}%  collisions {m['collisions']}")
    return results


def summarise(results: list[dict]) -> dict[str, dict[str, float]]:
    """Mean and standard deviation over episodes of each headline metric."""
    out = {}
    for key in TABLE_KEYS:
        values = np.array([r[key] for r in results], dtype=float)
        out[key] = {"mean": float(np.nanmean(values)) if np.isfinite(values).any() else float("nan"),
                    "std": float(np.nanstd(values)) if np.isfinite(values).any() else float("nan")}
    return out


def metrics_table(summary: dict[str, dict[str, float]], title: str) -> Table:
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("mean", justify="right")
    table.add_column("std", justify="right")
    for key, v in summary.items():
        table.add_row(key, f"{v['mean']:.2f}", f"{v['std']:.2f}")
    return table


def compare_table(summaries: dict[str, dict[str, dict[str, float]]], title: str) -> Table:
    """Policies side by side: mean +- std of each metric."""
    table = Table(title=title)
    table.add_column("metric")
    for name in summaries:
        table.add_column(name, justify="right")
    for key in TABLE_KEYS:
        table.add_row(key, *(f"{s[key]['mean']:.1f} ± {s[key]['std']:.1f}" for s in summaries.values()))
    return table


def write_results(out: Path, cfg: WorldConfig, policy_name: str, seed: int, results: list[dict]) -> dict:
    """Write ``evaluation.json`` (config, per-episode metrics, summary) and ``episodes.csv``."""
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(results)
    doc = {"policy": policy_name, "scenario": cfg.name, "seed": seed, "episodes": len(results),
           "config": cfg.__dict__, "summary": summary, "per_episode": results}
    (out / "evaluation.json").write_text(json.dumps(doc, indent=1, default=list))
    cols = ["seed", "steps", *TABLE_KEYS, "survivors_found", "detections", "detection_failures",
            "agent_steps_per_s"]
    with open(out / "episodes.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(results)
    return summary
