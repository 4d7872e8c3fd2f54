"""The physics validation report: one table over the runs in a folder (``dreus validate physics`` outputs).

    python -m services.physics.report docs/results/physics

reads every ``*/results.json`` below the folder and writes ``report.md`` and ``summary.csv`` there:
the conditions side by side, and what wind and GPS error cost against calm air at the same step.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

COLUMNS = ("run", "platform", "step_s", "wind_mps", "gps_sigma_m", "moves", "moves_completed_pct", "moves_late",
           "move_time_p50_s", "move_time_p95_s", "tracking_p50_m", "tracking_p95_m", "tracking_max_m",
           "collisions_continuous_per_episode", "collision_uav_steps_per_episode", "grid_collisions_per_episode",
           "flown_grid_refusals_per_episode",
           "coverage_flown_pct", "coverage_grid_pct", "found_flown_pct", "found_grid_pct", "thrust_ns_per_uav",
           "hover_thrust_ns_per_uav", "desynced_uav_steps", "lost", "losses_of_control", "real_time_ratio")


def row(name: str, r: dict) -> dict:
    """The summary row of one run's results.json."""
    f, m, p, e = r["flown"], r["mean"], r["physics"], r["episodes"]
    return {"run": name, "platform": r["platform"]["platform"].split(" (")[0], "step_s": r["step_s"],
            "wind_mps": p["wind_mps"], "gps_sigma_m": p["gps_sigma_m"],
            "moves": f["moves"], "moves_completed_pct": f["moves_completed_pct"], "moves_late": f["moves_late"],
            "move_time_p50_s": f["move_time_p50_s"], "move_time_p95_s": f["move_time_p95_s"],
            "tracking_p50_m": f["tracking_p50_m"], "tracking_p95_m": f["tracking_p95_m"],
            "tracking_max_m": f["tracking_max_m"], "collisions_continuous_per_episode": f["collisions_continuous"] / e,
            "collision_uav_steps_per_episode": f["collision_uav_steps"] / e,
            "grid_collisions_per_episode": m["grid_collisions"],
            "flown_grid_refusals_per_episode": m["flown_collisions"],
            "coverage_flown_pct": m["flown_coverage_pct"], "coverage_grid_pct": m["grid_coverage_pct"],
            "found_flown_pct": m["flown_survivors_found_pct"], "found_grid_pct": m["grid_survivors_found_pct"],
            "thrust_ns_per_uav": f["thrust_ns_per_uav_episode"],
            "hover_thrust_ns_per_uav": r["hover_thrust_ns_per_uav_episode"],
            "desynced_uav_steps": f["desynced_uav_steps"], "real_time_ratio": f["real_time_ratio"], "uavs": r["uavs"],
            "detours": f.get("diagonal_detours", {}),
            "lost": r.get("lost_uavs", 0),
            "losses_of_control": f["losses_of_control"],
            "uavs_losing_control": len({(e, u) for e, _, u in f["losses_of_control_at"]}),
            "by_kind": f["collisions_by_kind"], "by_move": f["by_move"], "episodes": e}


def lost_uavs(moves_csv: Path, cell_m: float) -> int:
    """UAVs further than a cube from their target at their episode's last step (from ``moves.csv``): the
    quadrotors a collision or the air took out, which the grid flew on without."""
    last: dict = {}
    with open(moves_csv) as f:
        for r in csv.DictReader(f):
            last[(r["episode"], r["uav"])] = float(r["end_error_m"])
    return sum(e > cell_m for e in last.values())


def tables(rows: list[dict]) -> str:
    """The markdown tables: the main one, collisions by kind, completion by kind of move."""
    head = ("| run | platform | step | wind | GPS | moves done in a step | time per move p50 / p95 | tracking p50 / "
            "p95 / max | collisions / episode: contact onsets, UAV-steps with one (grid) | coverage flown (grid) | "
            "found flown (grid) | thrust / UAV-episode (hover) |\n|---|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['run']} | {r['platform']} | {r['step_s']:g} s | {r['wind_mps']:g} m/s | {r['gps_sigma_m']:g} m | "
            f"{r['moves_completed_pct']:.1f} % ({r['moves_late']} of {r['moves']} late) | "
            f"{r['move_time_p50_s']:.2f} / {r['move_time_p95_s']:.2f} s | "
            f"{r['tracking_p50_m']:.2f} / {r['tracking_p95_m']:.2f} / {r['tracking_max_m']:.1f} m | "
            f"{r['collisions_continuous_per_episode']:.1f}, {r['collision_uav_steps_per_episode']:.1f} "
            f"({r['grid_collisions_per_episode']:.1f}) | "
            f"{r['coverage_flown_pct']:.1f} ({r['coverage_grid_pct']:.1f}) % | "
            f"{r['found_flown_pct']:.1f} ({r['found_grid_pct']:.1f}) % | "
            f"{r['thrust_ns_per_uav']:,.0f} ({r['hover_thrust_ns_per_uav']:,.0f}) N s |")
    kinds = list(rows[0]["by_kind"])
    lines += ["", "Continuous collisions by kind (all episodes together; contact onsets):", "",
              "| run | " + " | ".join(kinds) + " | UAV-steps moved to another cube than the grid's | diagonals past "
              "a corner / crossing / squeezed between two obstacles | UAVs lost (more than a cube off at the end) | "
              "losses of control, turned over or on the ground: onsets (UAVs) |",
              "|---|" + "---|" * (len(kinds) + 4)]
    for r in rows:
        d = r["detours"]
        lines.append(f"| {r['run']} | " + " | ".join(str(r["by_kind"][k]) for k in kinds)
                     + f" | {r['desynced_uav_steps']} | {d.get('corner', 0)} / {d.get('crossing', 0)} / "
                     f"{d.get('squeeze', 0)} | {r['lost']} of {r['episodes'] * r['uavs']} | "
                     f"{r['losses_of_control']} ({r['uavs_losing_control']}) |")
    moves = [k for k in rows[0]["by_move"] if k != "hold"]
    lines += ["", "Moves completed within the step, by kind of move (n in brackets):", "",
              "| run | " + " | ".join(moves) + " |", "|---|" + "---|" * len(moves)]
    for r in rows:
        cells = [f"{r['by_move'][k]['completed_pct']:.1f} % ({r['by_move'][k]['n']})" if r["by_move"][k]["n"]
                 else "-" for k in moves]
        lines.append(f"| {r['run']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def costs(rows: list[dict]) -> str:
    """What wind and GPS error cost against calm air at the same step duration, one line each."""
    out = []
    for r in rows:
        calm = next((c for c in rows if c["step_s"] == r["step_s"] and c["platform"] == r["platform"]
                     and c["wind_mps"] == 0 and c["gps_sigma_m"] == 0), None)
        if calm is None or r is calm:
            continue
        out.append(
            f"- **{r['run']}** against calm air ({r['platform']}, {r['step_s']:g} s): moves done in a step "
            f"{r['moves_completed_pct'] - calm['moves_completed_pct']:+.1f} points, tracking p95 "
            f"{r['tracking_p95_m']:.2f} m against {calm['tracking_p95_m']:.2f}, collisions "
            f"{r['collisions_continuous_per_episode']:.1f} against {calm['collisions_continuous_per_episode']:.1f} an "
            f"episode, coverage {r['coverage_flown_pct'] - calm['coverage_flown_pct']:+.1f} points, found "
            f"{r['found_flown_pct'] - calm['found_flown_pct']:+.1f} points, thrust "
            f"{100 * (r['thrust_ns_per_uav'] / calm['thrust_ns_per_uav'] - 1):+.1f} %.")
    return "\n".join(out)


def collect(folder: Path) -> list[dict]:
    def order(r: dict) -> tuple:
        return (r["platform"]["platform"], r["step_s"], r["physics"]["gps_sigma_m"], r["physics"]["wind_mps"])

    runs = sorted(((p, json.loads(p.read_text())) for p in folder.glob("*/results.json")), key=lambda pr: order(pr[1]))
    out = []
    for p, r in runs:
        if (p.parent / "moves.csv").exists():
            r["lost_uavs"] = lost_uavs(p.parent / "moves.csv", r["cell_m"])
        out.append(row(p.parent.name, r))
    return out


def write(folder: Path, preface: str = "") -> Path:
    """``report.md`` (the preface, the tables, the costs) and ``summary.csv`` in ``folder``."""
    rows = collect(folder)
    with open(folder / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    text = (preface.rstrip() + "\n\n## Results\n\n" + tables(rows) + "\n\n## What wind and GPS error cost\n\n"
            + costs(rows) + "\n")
    (folder / "report.md").write_text(text)
    return folder / "report.md"


if __name__ == "__main__":
    target = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/results/physics")
    preface_file = target / "preface.md"
    print(write(target, preface_file.read_text() if preface_file.exists() else "# Physics validation"))
