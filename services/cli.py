"""The ``dreus`` command. Each subcommand is a thin shell over a library function.

Bad arguments or configuration print one line naming the problem and exit with code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.common.config import ConfigError, parse_override


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (argparse prints the usage too)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _scenario(args: argparse.Namespace):
    from services.env.config import load_scenario

    overrides = dict(parse_override(s) for s in args.set)
    return load_scenario(args.scenario, **overrides)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from rich.console import Console

    from services.train.evaluate import evaluate, metrics_table, write_results

    cfg = _scenario(args)
    console = Console()
    results = evaluate(cfg, args.policy, args.episodes, args.seed, console)
    out = Path(args.out or f"runs/evaluate-{args.policy}-{cfg.name}-s{args.seed}")
    summary = write_results(out, cfg, args.policy, args.seed, results)
    console.print(metrics_table(summary, f"{args.policy} on {cfg.name}: {args.episodes} episodes, "
                                         f"seed {args.seed}, {cfg.uavs} UAVs"))
    if args.picture:
        from services.env.render import record_episode
        from services.env.world import World
        from services.uav.policies import make_policy

        record_episode(World(cfg), make_policy(args.policy, cfg, args.seed), args.seed,
                       out / "episode.gif", every=max(1, cfg.max_steps // 100))
        console.print(f"picture: {out / 'episode.png'}  animation: {out / 'episode.gif'}")
    console.print(f"metrics: {out / 'evaluation.json'}  {out / 'episodes.csv'}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from services.env.render import record_episode
    from services.env.world import World
    from services.uav.policies import make_policy

    cfg = _scenario(args)
    metrics = record_episode(World(cfg), make_policy(args.policy, cfg, args.seed), args.seed,
                             Path(args.out), every=args.every)
    print(f"{args.out}: coverage {metrics['coverage_pct']:.1f}%, found {metrics['survivors_found_pct']:.1f}%,"
          f" collisions {metrics['collisions']}")
    return 0


def cmd_mobility_fit(args: argparse.Namespace) -> int:
    from services.env.mobility import fit_csv_to_file

    params = fit_csv_to_file(args.csv, args.out)
    for kind, p in params.items():
        print(f"{kind}: beta={p.beta:.3f} dr0={p.dr0_m:.1f} m kappa={p.kappa_m:.1f} m "
              f"trapped={p.trapped_share:.2f}")
    print(f"wrote {args.out}")
    return 0


def cmd_scenario(args: argparse.Namespace) -> int:
    import dataclasses

    cfg = _scenario(args)
    for f in dataclasses.fields(cfg):
        print(f"{f.name}: {getattr(cfg, f.name)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from services.uav.policies import POLICIES

    p = _Parser(prog="dreus", description="DREUS: a deep-RL UAV swarm for disaster response")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def scenario_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--scenario", default="small", help="preset name (tiny, small, paper) or YAML path")
        sp.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a scenario field, e.g. --set uavs=50 (repeatable)")
        sp.add_argument("--seed", type=int, default=0)

    ev = sub.add_parser("evaluate", help="evaluate a baseline policy: metrics table + JSON/CSV")
    scenario_args(ev)
    ev.add_argument("--policy", choices=sorted(POLICIES), default="greedy")
    ev.add_argument("--episodes", type=_positive, default=3)
    ev.add_argument("--out", help="output folder (default runs/evaluate-POLICY-SCENARIO-sSEED)")
    ev.add_argument("--picture", action="store_true", help="also render the first episode (PNG + GIF)")
    ev.set_defaults(func=cmd_evaluate)

    rd = sub.add_parser("render", help="write an animation (GIF) of one episode")
    scenario_args(rd)
    rd.add_argument("--policy", choices=sorted(POLICIES), default="greedy")
    rd.add_argument("--out", default="episode.gif")
    rd.add_argument("--every", type=_positive, default=1, help="keep one frame in EVERY steps")
    rd.set_defaults(func=cmd_render)

    mob = sub.add_parser("mobility", help="survivor mobility tools")
    mob_sub = mob.add_subparsers(dest="mobility_command", required=True, parser_class=_Parser)
    fit = mob_sub.add_parser("fit", help="fit per-disaster parameters from a Wang & Taylor (Dryad) CSV")
    fit.add_argument("csv")
    fit.add_argument("--out", required=True)
    fit.set_defaults(func=cmd_mobility_fit)

    sc = sub.add_parser("scenario", help="print a scenario's validated configuration")
    scenario_args(sc)
    sc.set_defaults(func=cmd_scenario)
    return p


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be at least 1")
    return value


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"dreus: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
