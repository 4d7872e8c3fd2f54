"""``dreus experiment NAME``: one command per figure and table of the paper, plus our baselines.

Each experiment has a full scale (what ``docs/results/`` was made with, stated in every report)
and a ``--quick`` scale that finishes in seconds on the tiny preset, for CI. ``--uavs``,
``--episodes``, ``--seeds`` and ``--eval-episodes`` override the scale. Training runs are kept in
``--runs`` (default ``runs/experiments``) and shared between experiments and invocations, so an
interrupted experiment resumes and ``coverage`` after ``detection`` trains nothing.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from rich.console import Console

from services.common.config import ConfigError, positive_int
from services.env.config import DISASTERS
from services.experiments import algorithms, calibrate, clearance, levers, looks, recipe, swarm, sweeps, traffic
from services.experiments import report as rep
from services.experiments.archive import ARCHIVE
from services.experiments.base import Context, Scale

SMALL = dict(scenario="small", uavs=(10,), episodes=(200,), eval_episodes=5, tail=50)
QUICK = dict(scenario="tiny", uavs=(3,), episodes=(4,), seeds=1, eval_episodes=1, tail=2)

#: name -> (function, full scale, quick scale)
EXPERIMENTS = {
    "algorithms": (
        algorithms.algorithms,
        Scale("small", (10,), (100,), eval_episodes=5, values=DISASTERS),
        Scale(**{**QUICK, "values": ("earthquake", "wildfire")}),
    ),
    "calibrate": (
        calibrate.calibrate,
        Scale("paper", (50, 100, 150), (1,), eval_episodes=5),
        Scale(**{**QUICK, "uavs": (2, 3)}),
    ),
    "detection": (
        swarm.detection,
        Scale("paper", (50, 100, 150), (1000,), eval_episodes=5),
        Scale(**{**QUICK, "uavs": (2, 3)}),
    ),
    "coverage": (
        swarm.coverage,
        Scale("paper", (50, 100, 150), (1000,), eval_episodes=5),
        Scale(**{**QUICK, "uavs": (2, 3)}),
    ),
    "levers": (levers.experiment, Scale("paper", (50,), (200,), eval_episodes=5), Scale(**QUICK)),
    "recipe": (recipe.recipe, Scale("paper", (50,), (500,), seeds=3, eval_episodes=5), Scale(**{**QUICK, "seeds": 2})),
    "traffic": (traffic.traffic, Scale("paper", (50,), (500,), seeds=2, eval_episodes=5), Scale(**QUICK)),
    "looks": (looks.looks, Scale("paper", (50, 100, 150), (500,), seeds=3, seeds_by_size=(3, 2, 2), eval_episodes=5),
              Scale(**{**QUICK, "uavs": (2, 3), "seeds_by_size": (2, 1)})),
    "clearance": (clearance.clearance, Scale("paper", (50,), (500,), seeds=1, eval_episodes=5),
                  Scale(**{**QUICK, "uavs": (2, 3)})),
    "baselines": (swarm.baselines, Scale("paper", (50, 100, 150), (1000,), eval_episodes=5), Scale(**QUICK)),
    "rpr": (sweeps.rpr, Scale(**SMALL, seeds=2, values=(0.5, 1, 2, 5, 10)), Scale(**QUICK, values=(0.5, 2))),
    "improved": (sweeps.improved, Scale(**SMALL, seeds=3), Scale(**{**QUICK, "seeds": 2})),
    "srmb": (
        sweeps.srmb,
        Scale(**SMALL, seeds=3, values=((0.0, 0.25, 0.5, 0.75, 1.0), (0.0, 0.33, 0.66, 1.0))),
        Scale(**QUICK, values=((0.0, 1.0), (0.0, 1.0))),
    ),
    "aggregators": (
        sweeps.aggregators,
        Scale(**SMALL, seeds=3, values=(1, 6, 12)),
        Scale(**QUICK, values=(1, 2)),
    ),
}


def run_experiment(
    name: str,
    out: Path,
    runs: Path,
    quick: bool = False,
    uavs: tuple[int, ...] | None = None,
    episodes: tuple[int, ...] | None = None,
    seeds: tuple[int, ...] | None = None,
    eval_episodes: int | None = None,
    threads: int = 1,
    command: str = "",
    console: Console | None = None,
    archive: Path | None = None,
) -> dict[str, Path]:
    """Run one experiment and write its report into ``out``; the written files. With ``archive``,
    finished runs are restored from it and new ones saved to it (``services.experiments.archive``)."""
    if name not in EXPERIMENTS:
        raise ConfigError(f"experiment: unknown {name!r} (known: {', '.join(EXPERIMENTS)})")
    func, full, small = EXPERIMENTS[name]
    scale = (small if quick else full).override(uavs, episodes, seeds, eval_episodes)
    console = console or Console()
    ctx = Context(name, scale, Path(out), Path(runs), command or f"dreus experiment {name}", threads, quick, console,
                  archive=Path(archive) if archive else None)
    t0 = time.perf_counter()
    report = func(ctx)
    report.episodes, report.runs = ctx.used, ctx.described
    report.data["seconds"] = round(time.perf_counter() - t0, 1)
    report.notes.append(
        f"This run took {report.data['seconds']:,.0f} s on this machine, training runs reused from `{runs}` included."
    )
    paths = rep.write(report, Path(out))
    paths.update({f: Path(out) / f for f in report.figures})
    return paths


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="reproduce one of the paper's figures or tables: CSV, PNG, report.md")
    p.add_argument("name", choices=sorted(EXPERIMENTS), help="which figure or table")
    p.add_argument("--quick", action="store_true", help="a seconds-long smoke test on the tiny preset")
    p.add_argument("--uavs", type=positive_int, nargs="+", help="swarm sizes (default: the experiment's)")
    p.add_argument("--episodes", type=positive_int, nargs="+", help="training episodes: one count, or one per size")
    p.add_argument("--seeds", type=positive_int, nargs="+",
                   help="training seeds per configuration: one count, or one per size (looks)")
    p.add_argument("--eval-episodes", type=positive_int, help="epsilon-0 episodes per evaluated policy")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads of each training run")
    p.add_argument("--out", help="report folder (default runs/reports/NAME)")
    p.add_argument("--runs", default="runs/experiments", help="the store of training runs (shared, resumable)")
    p.add_argument("--archive", default=str(ARCHIVE),
                   help="where finished runs are kept in the repository (config, rows, global model) and restored "
                        "from; default docs/results/runs (not with --quick)")
    p.add_argument("--no-archive", action="store_true", help="neither restore runs from the archive nor save them")

    def run(a: argparse.Namespace) -> int:
        console = Console(width=None if sys.stdout.isatty() else 120)
        command = (
            "dreus " + " ".join(shlex.quote(x) for x in sys.argv[1:])
            if sys.argv[1:2] == ["experiment"]
            else f"dreus experiment {a.name}"
        )
        paths = run_experiment(
            a.name,
            Path(a.out or f"runs/reports/{a.name}"),
            Path(a.runs),
            a.quick,
            tuple(a.uavs) if a.uavs else None,
            tuple(a.episodes) if a.episodes else None,
            tuple(a.seeds) if a.seeds else None,
            a.eval_episodes,
            a.threads,
            command,
            console,
            None if a.quick or a.no_archive else Path(a.archive),
        )
        sections = paths["md"].read_text().split("## ", 2)
        if len(sections) > 1:  # the claims table, as text: no image links, no rich markup in it
            claims = "\n".join(line for line in sections[1].splitlines() if not line.startswith("!["))
            console.print(claims.rstrip() + "\n", markup=False, highlight=False)
        console.print("report: " + "  ".join(str(v) for v in paths.values()))
        return 0

    p.set_defaults(func=run)
