"""``dreus plot RUN_DIR...``: learning curves of training runs side by side (PNG + CSV summary).

A run directory of the trainer holds ``metrics.jsonl`` (one line per episode) and ``config.json``.
Each chosen metric gets a panel; every run is one line, the raw episodes faint and a trailing mean
over ``smooth`` episodes solid, so noisy DQN curves can still be compared by eye. The CSV beside
the PNG gives, per run and metric, the mean of the last ``smooth`` episodes (what "where did it end
up" usually means) and the best episode.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from services.common.config import ConfigError, positive_int

DEFAULT_METRICS = ("reward", "coverage_pct", "survivors_found_pct", "collisions")
LABELS = {"reward": "total reward", "coverage_pct": "coverage %", "survivors_found_pct": "survivors found %",
          "collisions": "collisions", "detection_failures": "detection failures",
          "detection_distance_mean": "mean detection distance", "epsilon": "epsilon"}


def read_run(run: Path) -> tuple[str, list[dict]]:
    """A run's label (its folder name, with scenario and aggregator when known) and its episode rows;
    ConfigError naming the folder when it is not a training run."""
    path = run / "metrics.jsonl"
    if not path.is_file():
        raise ConfigError(f"{run}: not a training run (no metrics.jsonl)")
    try:
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except ValueError as err:
        raise ConfigError(f"{path}: not one JSON object per line ({err})") from None
    if not rows:
        raise ConfigError(f"{path}: no episode yet")
    label = run.name
    try:
        cfg = json.loads((run / "config.json").read_text())
        train, world = cfg.get("train", {}), cfg.get("world", {})
        agg = train.get("aggregator", {})
        label += f" ({world.get('name', '?')}, {world.get('uavs', '?')} UAVs, {agg.get('name', '?')})"
    except (OSError, ValueError, AttributeError):
        pass
    return label, rows


def trailing_mean(values: np.ndarray, n: int) -> np.ndarray:
    """Mean of the last ``n`` values at each point (fewer at the start), NaNs ignored."""
    out = np.full(len(values), np.nan)
    for i in range(len(values)):
        window = values[max(0, i - n + 1):i + 1]
        if np.isfinite(window).any():
            out[i] = np.nanmean(window)
    return out


def series(rows: list[dict], metric: str) -> tuple[np.ndarray, np.ndarray]:
    x = np.array([r.get("episode", i) for i, r in enumerate(rows)], float)
    y = np.array([float(r[metric]) if isinstance(r.get(metric), (int, float)) else np.nan for r in rows])
    return x, y


def plot_runs(runs: list[Path], out: Path, metrics: tuple[str, ...] = DEFAULT_METRICS, smooth: int = 10
              ) -> dict[str, Path]:
    """Draw the runs' curves into ``out`` (PNG) and write the summary CSV beside it; the two paths."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not runs:
        raise ConfigError("runs: give at least one run directory")
    loaded = [(run, *read_run(run)) for run in runs]
    unknown = [m for m in metrics if not any(m in r for _, _, rows in loaded for r in rows)]
    if unknown:
        raise ConfigError(f"metric: {', '.join(unknown)} in none of the runs")
    cols = min(2, len(metrics))
    rows_n = (len(metrics) + cols - 1) // cols
    fig = Figure(figsize=(6.5 * cols, 3.6 * rows_n), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows_n, cols, squeeze=False).ravel()
    summary = []
    for k, metric in enumerate(metrics):
        ax = axes[k]
        for j, (_, label, rows) in enumerate(loaded):
            x, y = series(rows, metric)
            colour = f"C{j % 10}"
            ax.plot(x, y, color=colour, alpha=0.25, linewidth=0.8)
            ax.plot(x, trailing_mean(y, smooth), color=colour, linewidth=1.8, label=label)
            tail = y[-smooth:]
            summary.append({"run": label, "metric": metric, "episodes": len(y),
                            f"mean_last_{smooth}": round(float(np.nanmean(tail)), 4) if np.isfinite(tail).any() else "",
                            "best": round(float(np.nanmax(y)), 4) if np.isfinite(y).any() else ""})
        ax.set_title(LABELS.get(metric, metric))
        ax.set_xlabel("episode")
        ax.grid(alpha=0.3)
    for ax in axes[len(metrics):]:
        ax.set_visible(False)
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(f"{len(runs)} run{'s' if len(runs) > 1 else ''}; solid: mean of the last {smooth} episodes")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    table = out.with_suffix(".csv")
    with open(table, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(summary[0]))
        writer.writeheader()
        writer.writerows(summary)
    return {"png": out, "csv": table}


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="learning curves of training runs side by side (PNG + CSV)")
    p.add_argument("runs", nargs="+", help="run directories (each with metrics.jsonl)")
    p.add_argument("--out", default="runs/plot.png", help="the PNG to write (a CSV of each run's tail beside it)")
    p.add_argument("--metric", action="append", help=f"a metrics.jsonl column (repeatable; default {DEFAULT_METRICS})")
    p.add_argument("--smooth", type=positive_int, default=10, help="episodes in the trailing mean")

    def run(a: argparse.Namespace) -> int:
        paths = plot_runs([Path(r) for r in a.runs], Path(a.out), tuple(a.metric or DEFAULT_METRICS), a.smooth)
        print(f"plot: {paths['png']}  summary: {paths['csv']}")
        return 0

    p.set_defaults(func=run)
