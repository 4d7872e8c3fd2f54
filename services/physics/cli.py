"""``dreus validate physics``: the trained swarm flown as quadrotors in MuJoCo, beside the grid run.

Every option is made from a field of ``ValidateConfig`` or ``PhysicsConfig`` (``add_field_option``);
a bad value prints one line and exits 2 (``services.cli.main`` turns the ConfigError into it).
"""

from __future__ import annotations

import argparse
import sys

from services.common.config import add_field_option, config_from_args
from services.physics.config import PhysicsConfig, ValidateConfig


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="validate the trained swarm outside the grid (physics: MuJoCo quadrotors)")
    vs = p.add_subparsers(dest="validate_command", required=True, parser_class=type(p))
    ph = vs.add_parser("physics", help="fly the checkpoint's swarm as quadrotors in MuJoCo beside the grid run: "
                                       "move times, tracking error, continuous collisions, energy")
    for name in ("checkpoint", "scenario", "episodes", "seed", "steps", "step_s", "gif_uavs", "gif_frames", "quick",
                 "out"):
        add_field_option(ph, ValidateConfig, name)
    add_field_option(ph, PhysicsConfig, "wind_mps", "--wind")
    add_field_option(ph, PhysicsConfig, "gps_sigma_m", "--gps-sigma")
    for name in ("platform", "wind_dir_deg", "gust_scale", "debris_motion", "baro_sigma_m", "gps_tau_s",
                 "gps_rate_hz", "physics_dt", "control_hz", "tilt_max_deg", "max_speed_mps", "pass_speed",
                 "arrive_m"):
        add_field_option(ph, PhysicsConfig, name)
    ph.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from services.physics.run import validate_physics

    v = config_from_args(ValidateConfig, args)
    phys = config_from_args(PhysicsConfig, args)
    console = Console(width=None if sys.stdout.isatty() else 120)
    r = validate_physics(v, phys, console)
    f, m = r["flown"], r["mean"]
    t = Table(title=f"{r['scenario']}: {r['uavs']} quadrotors, {r['episodes']} x {r['steps']} steps of "
                    f"{r['step_s']:g} s, wind {phys.wind_mps:g} m/s, GPS sigma {phys.gps_sigma_m:g} m")
    t.add_column("measure")
    t.add_column("flown", justify="right")
    t.add_column("grid", justify="right")
    t.add_row("moves completed in a step", f"{f['moves_completed_pct']:.1f} % of {f['moves']}", "100 %")
    t.add_row("time per move p50 / p95", f"{f['move_time_p50_s']:.2f} / {f['move_time_p95_s']:.2f} s",
              f"{r['step_s']:g} s")
    t.add_row("tracking error p50 / p95 / max",
              f"{f['tracking_p50_m']:.2f} / {f['tracking_p95_m']:.2f} / {f['tracking_max_m']:.2f} m", "0")
    t.add_row("collisions an episode", f"{f['collisions_continuous'] / r['episodes']:.1f} (continuous)",
              f"{m['grid_collisions']:.1f}")
    t.add_row("UAV-steps with a collision", f"{f['collision_uav_steps'] / r['episodes']:.1f}", "")
    t.add_row("coverage", f"{m['flown_coverage_pct']:.1f} %", f"{m['grid_coverage_pct']:.1f} %")
    t.add_row("survivors found", f"{m['flown_survivors_found_pct']:.1f} %", f"{m['grid_survivors_found_pct']:.1f} %")
    t.add_row("thrust integral per UAV", f"{f['thrust_ns_per_uav_episode']:,.0f} N s",
              f"(hover {r['hover_thrust_ns_per_uav_episode']:,.0f})")
    t.add_row("simulated / wall time", f"{f['real_time_ratio']:.1f}x real time", "")
    console.print(t)
    console.print(f"results: {r['out']}/results.json  episodes.csv  moves.csv  tracking.png  flight.gif")
    return 0
