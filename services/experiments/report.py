"""An experiment's report: the scale it ran at, tables, figures, and the paper's claims beside ours.

``Report`` is filled by an experiment and written by ``write``: ``report.md`` (for people),
``results.json`` (for scripts) and one CSV per table. A ``Claim`` puts one sentence of the paper
next to what we measured and a plain verdict (``agrees``, ``partly``, ``differs``), so a reader
sees at a glance where the reproduction holds.
"""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from services.common.tables import fmt, md_table

VERDICTS = ("agrees", "partly", "differs", "not comparable")


@dataclass
class Claim:
    paper: str
    ours: str
    verdict: str

    def __post_init__(self) -> None:
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict: {self.verdict!r} is not one of {VERDICTS}")


@dataclass
class Table:
    name: str  # also the CSV's file name
    title: str
    header: list[str]
    rows: list[list]


@dataclass
class Report:
    experiment: str
    title: str
    figure: str  # which figure or table of the paper
    scale: dict  # scenario, UAVs, episodes, seeds, ...
    command: str
    claims: list[Claim] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)  # PNG file names beside the report
    notes: list[str] = field(default_factory=list)
    data: dict = field(default_factory=dict)  # anything else worth keeping, JSON-able
    episodes: dict = field(default_factory=dict)  # run key -> its per-episode rows (the training curves used)
    runs: dict = field(default_factory=dict)  # run key -> what it trained (written as episodes/index.csv)


def pm(stats: dict, digits: int = 1) -> str:
    """``mean ± std`` of a ``measure.spread`` dict."""
    if not stats.get("n"):
        return "-"
    if stats["n"] == 1:
        return fmt(stats["mean"], digits)
    return f"{fmt(stats['mean'], digits)} ± {fmt(stats['std'], digits)}"


def to_markdown(report: Report) -> str:
    s = report.scale
    lines = [
        f"# {report.title}",
        "",
        f"Reproduces the paper's {report.figure} on the DREUS world. Made by `{report.command}` "
        f"on {datetime.now(UTC).strftime('%Y-%m-%d')}.",
        "",
        "**Scale:** " + "; ".join(f"{k} {v}" for k, v in s.items()) + ".",
        "",
    ]
    if report.claims:
        lines += ["## The paper's claims beside ours", ""]
        lines += md_table(
            ["paper", "ours", "verdict"], [[c.paper, c.ours, f"**{c.verdict}**"] for c in report.claims]
        )
        lines.append("")
    for fig in report.figures:
        lines += [f"![{fig}]({fig})", ""]
    for t in report.tables:
        lines += [f"## {t.title}", "", *md_table(t.header, t.rows), "", f"(`{t.name}.csv`)", ""]
    if report.notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in report.notes] + [""]
    return "\n".join(lines)


#: the per-episode columns of a training run kept beside a report (the trainer's metrics.jsonl rows)
EPISODE_COLUMNS = ("episode", "coverage_pct", "survivors_found_pct", "survivors_found", "collisions", "reward",
                   "buildings_assessed", "detection_failures", "detection_distance_mean", "unique_cells_per_uav_mean",
                   "epsilon", "phi", "loss", "srmb_fill", "round")


def write(report: Report, out: Path) -> dict[str, Path]:
    """Write ``report.md``, ``results.json`` and the tables' CSVs into ``out``; their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / "report.md", "json": out / "results.json"}
    paths["md"].write_text(to_markdown(report))
    doc = asdict(report)
    doc["episodes"] = {key: {c: [r.get(c) for r in rows] for c in ("coverage_pct", "survivors_found_pct",
                                                                   "collisions", "reward")}
                       for key, rows in report.episodes.items()}
    paths["json"].write_text(json.dumps(doc, indent=1, default=_jsonable))
    if report.episodes:  # every run's curve, so that a reader can re-plot any figure
        folder = out / "episodes"
        folder.mkdir(exist_ok=True)
        for key, rows in report.episodes.items():
            path = folder / f"{key}.csv"
            with open(path, "w", newline="") as f:
                writer = csv.writer(f)
                writer.writerow(EPISODE_COLUMNS)
                writer.writerows([[r.get(c, "") for c in EPISODE_COLUMNS] for r in rows])
            paths[f"episodes/{key}"] = path
        if report.runs:
            columns = sorted({c for d in report.runs.values() for c in d})
            with open(folder / "index.csv", "w", newline="") as f:
                writer = csv.writer(f)
                writer.writerow(["run", *columns])
                writer.writerows([[key, *(d.get(c, "") for c in columns)] for key, d in report.runs.items()])
    for t in report.tables:
        path = out / f"{t.name}.csv"
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(t.header)
            writer.writerows(t.rows)
        paths[t.name] = path
    return paths


def _jsonable(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON-able: {type(value).__name__}")
