"""The ``dreus`` command. Each subcommand is a thin shell over a library function.

Bad arguments or configuration print one line naming the problem and exit with code 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from services.common.config import (
    ConfigError,
    add_field_option,
    config_from_args,
    non_negative_float,
    parse_override,
    positive_int,
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2 (argparse prints the usage too)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _scenario(args: argparse.Namespace):
    from services.env.config import load_scenario

    overrides = dict(parse_override(s) for s in args.set)
    return load_scenario(args.scenario, **overrides)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from rich.console import Console

    from services.train.evaluate import compare_table, evaluate, metrics_table, write_results

    if args.checkpoint and args.policy:
        raise ConfigError(f"policy: --policy {args.policy} and --checkpoint exclude each other (a checkpoint is "
                          "evaluated as the 'dqn' policy, beside every baseline unless --no-baselines)")
    cfg = _scenario(args)
    console = Console(width=None if sys.stdout.isatty() else 120)
    policy = "dqn" if args.checkpoint else args.policy or "greedy"
    if args.traffic and policy == "random":
        raise ConfigError("traffic: --traffic is for greedy, lawnmower and a checkpoint, not random")
    if args.clearance and not args.checkpoint:
        raise ConfigError("clearance: --clearance is for a checkpoint (it reads the swarm's Q values)")
    results = evaluate(cfg, policy, args.episodes, args.seed, console, args.checkpoint, args.traffic, args.clearance)
    name = policy
    if args.checkpoint:  # one folder per checkpoint: a second evaluation never overwrites the first
        ckpt = Path(args.checkpoint)
        name = f"{ckpt.parent.name}-{ckpt.stem}" if ckpt.parent.name else ckpt.stem
    name += ("-traffic" if args.traffic else "") + (f"-clearance{args.clearance:g}" if args.clearance else "")
    out = Path(args.out or f"runs/evaluate-{name}-{cfg.name}-s{args.seed}")
    summary = write_results(out, cfg, policy, args.seed, results)
    title = (f"{policy} on {cfg.name}: {args.episodes} episodes, seed {args.seed}, {cfg.uavs} UAVs"
             + (", traffic shield" if args.traffic else "")
             + (f", clearance {args.clearance:g}" if args.clearance else ""))
    if args.checkpoint and not args.no_baselines:  # the trained swarm beside the baselines, same seeds
        summaries = {policy: summary}
        for name in ("random", "greedy", "lawnmower"):  # with --traffic, greedy and lawnmower get it too
            shield = args.traffic and name != "random"
            summaries[name] = write_results(out / name, cfg, name, args.seed,
                                            evaluate(cfg, name, args.episodes, args.seed, console, traffic=shield))
        console.print(compare_table(summaries, title))
    else:
        console.print(metrics_table(summary, title))
    if args.picture:
        from services.env.render import record_episode
        from services.env.world import World
        from services.uav.policies import make_policy

        record_episode(World(cfg), make_policy(policy, cfg, args.seed, args.checkpoint, args.traffic, args.clearance),
                       args.seed,
                       out / "episode.gif", every=max(1, cfg.max_steps // 100))
        console.print(f"picture: {out / 'episode.png'}  animation: {out / 'episode.gif'}")
    console.print(f"metrics: {out / 'evaluation.json'}  {out / 'episodes.csv'}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from services.env.render import record_episode
    from services.env.world import World
    from services.uav.policies import make_policy

    if Path(args.out).suffix.lower() != ".gif":
        raise ConfigError(f"out: {args.out!r}: render writes a GIF animation (and a PNG of the last frame); "
                          "name it .gif")
    cfg = _scenario(args)
    metrics = record_episode(World(cfg), make_policy(args.policy, cfg, args.seed), args.seed,
                             Path(args.out), every=args.every)
    print(f"{args.out}: coverage {metrics['coverage_pct']:.1f}%, found {metrics['survivors_found_pct']:.1f}%,"
          f" collisions {metrics['collisions']}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from rich.console import Console

    from services.aggregator.federated import AggregatorConfig
    from services.train.trainer import TrainConfig, Trainer
    from services.uav.dqn import DQNConfig

    console = Console()
    if args.resume:
        trainer = Trainer.resume(Path(args.resume), episodes=args.episodes)
        console.print(f"resuming {args.resume} at episode {trainer.episode}")
    else:
        overrides = dict(parse_override(s) for s in args.set)
        for name in ("uavs", "rpr"):
            if getattr(args, name) is not None:
                overrides[name] = getattr(args, name)
        dqn = config_from_args(DQNConfig, args, hidden=tuple(args.hidden), shield=not args.no_shield,
                               srmb=not args.no_srmb, altitude_band=tuple(args.altitude_band or ()))
        cfg = config_from_args(TrainConfig, args, overrides=overrides, episodes=args.episodes or 100, dqn=dqn,
                               aggregator=config_from_args(AggregatorConfig, args))
        cfg.world_config()  # validate the scenario before anything is written
        out = Path(args.out or f"runs/train-{args.scenario}-{args.name}-s{args.seed}")
        if (out / "resume.pt").exists():
            raise ConfigError(f"out: {out} already holds a run (use --resume {out / 'resume.pt'})")
        trainer = Trainer(cfg, out)
    trainer.tensorboard = Path(args.tensorboard) if args.tensorboard else None
    rows = trainer.run(console)
    if rows:
        last = rows[-1]
        console.print(f"episode {last['episode']}: coverage {last['coverage_pct']:.1f}%, found "
                      f"{last['survivors_found_pct']:.1f}%, reward {last['reward']:.0f}; "
                      f"model {trainer.out / 'model.pt'}")
    return 0


def cmd_mobility_fit(args: argparse.Namespace) -> int:
    from services.env.mobility_fit import fit_csv_to_file

    params = fit_csv_to_file(args.csv, args.out)
    for kind, p in params.items():
        print(f"{kind}: beta={p.beta:.3f} dr0={p.dr0_m:.1f} m kappa={p.kappa_m:.1f} m "
              f"trapped={p.trapped_share:.2f}")
    print(f"wrote {args.out}")
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    from services.common import router

    users = [u.strip() for u in args.swarm_users.split(",") if u.strip()] if args.swarm_users else None
    return router.main(router.router_config(Path(args.config), args.listen, args.connect, args.credentials, users),
                       close_timeout_s=3.0)


def cmd_scenario(args: argparse.Namespace) -> int:
    import dataclasses

    from services.env.world import World

    cfg = _scenario(args)
    World(cfg)  # the checks that need the mobility model (survivors never outrun a UAV)
    for f in dataclasses.fields(cfg):
        print(f"{f.name}: {getattr(cfg, f.name)}")
    print("# derived from cell_m and step_s")
    for k, v in cfg.units().items():
        print(f"# {k}: {v:.6g}")
    return 0


# service processes: their modules (and their arguments) load only when that command runs
SERVICES = {"env": ("services.env.service", "run the world as a service on the bus (lockstep ticks)"),
            "uav": ("services.uav.service", "fly UAV agents (own DQN + SRMB each) as a service on the bus"),
            "aggregator": ("services.aggregator.service", "federated aggregation as a service on the bus"),
            "db": ("services.db.service", "the shared swarm database: serve (bus + REST), migrate, token"),
            "up": ("services.launch", "start the whole swarm as separate processes and follow the mission"),
            "chaos": ("services.chaos.run", "a mission under a fault profile beside a fault-free run: report"),
            "experiment": ("services.experiments.cli",
                           "reproduce one of the paper's figures or tables (CSV, PNG, report.md)"),
            "plot": ("services.train.plot", "learning curves of training runs side by side (PNG + CSV)"),
            "perception": ("services.perception.service",
                           "the perception chain on the bus: the queue manager and stage workers"),
            "perceive": ("services.perception.perceive",
                         "run the perception chain on an image or video: annotated copy + JSON"),
            "validate": ("services.physics.cli",
                         "validate the trained swarm outside the grid (physics: MuJoCo quadrotors)")}


def _train_parser(tr: argparse.ArgumentParser) -> None:
    """``dreus train``'s options, from ``TrainConfig``, ``AggregatorConfig`` and ``DQNConfig`` (defaults,
    ranges, docs)."""
    from services.aggregator.federated import AggregatorConfig
    from services.train.trainer import TrainConfig
    from services.uav.dqn import DQNConfig

    add_field_option(tr, TrainConfig, "scenario", help="preset name (tiny, small, paper) or YAML path")
    tr.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a scenario field, e.g. --set debris=100 (repeatable)")
    tr.add_argument("--uavs", type=int, help="swarm size (default: the scenario's)")
    tr.add_argument("--rpr", type=float, help="reward-to-penalty ratio (default: the scenario's)")
    tr.add_argument("--episodes", type=positive_int, help="episodes to train (default 100; with --resume: to this)")
    add_field_option(tr, TrainConfig, "seed", help="seeds the worlds, the learners and the aggregator")
    tr.add_argument("--out", help="run folder (default runs/train-SCENARIO-AGGREGATOR-sSEED)")
    tr.add_argument("--resume", metavar="RESUME_PT", help="continue a run exactly (optionally to --episodes)")
    add_field_option(tr, TrainConfig, "checkpoint_every")
    add_field_option(tr, AggregatorConfig, "name", "--aggregator", help="federated aggregation (none: independent "
                     "learners)")
    for name in ("k", "fraction", "weighted"):
        add_field_option(tr, AggregatorConfig, name)
    for name, text in (("phi", ""), ("phi_every", ""), ("sigma", ""), ("lr", "Adam's learning rate"),
                       ("gamma", "discount"), ("batch_size", "samples per gradient step"),
                       ("train_freq", "environment steps between gradient steps"), ("target_update", ""),
                       ("eps_decay_steps", ""), ("buffer_size", ""), ("srmb_size", ""),
                       ("n_step", "n-step returns: each target sums the next n rewards (1: one-step)")):
        add_field_option(tr, DQNConfig, name, help=text)
    tr.add_argument("--hidden", type=int, nargs="+", default=list(DQNConfig.hidden),
                    help=f"hidden layer widths (default {' '.join(map(str, DQNConfig.hidden))})")
    add_field_option(tr, DQNConfig, "double", help="Double DQN targets")
    add_field_option(tr, DQNConfig, "traffic", help="the traffic shield while acting: no move into a cube another "
                                                    "UAV has the right of way to (no two moves clash)")
    tr.add_argument("--no-shield", action="store_true",
                    help="let the learner pick moves its observation shows blocked (the paper's setting)")
    tr.add_argument("--no-srmb", action="store_true", help="plain DQN: no sorter, no SRMB (the paper's DRL, FDRL)")
    tr.add_argument("--altitude-band", type=int, nargs=2, metavar=("LO", "HI"),
                    help="outside the band a UAV heads straight for it; inside it stays between LO and HI "
                         "(the camera's survey band)")
    tr.add_argument("--tensorboard", metavar="DIR", help="also write the per-episode scalars as TensorBoard events")
    tr.set_defaults(func=cmd_train)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    import importlib

    from services.uav.policies import POLICIES

    p = _Parser(prog="dreus", description="DREUS: a deep-RL UAV swarm for disaster response")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    chosen = (argv if argv is not None else sys.argv[1:])[:1]
    for name, (module, text) in SERVICES.items():
        if chosen == [name]:
            importlib.import_module(module).add_cli(sub)
        else:
            sub.add_parser(name, help=text)

    def scenario_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--scenario", default="small", help="preset name (tiny, small, paper) or YAML path")
        sp.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a scenario field, e.g. --set uavs=50 (repeatable)")
        sp.add_argument("--seed", type=int, default=0, help="first episode's seed (episodes use seed, seed+1, ...)")

    ev = sub.add_parser("evaluate", help="evaluate a baseline policy: metrics table + JSON/CSV")
    scenario_args(ev)
    ev.add_argument("--policy", choices=sorted(POLICIES), help="a baseline (default greedy); not with --checkpoint")
    ev.add_argument("--episodes", type=positive_int, default=3, help="episodes per policy")
    ev.add_argument("--out", help="output folder (default runs/evaluate-POLICY-SCENARIO-sSEED, or "
                                  "runs/evaluate-RUN-CHECKPOINT-SCENARIO-sSEED)")
    ev.add_argument("--picture", action="store_true", help="also render the first episode (PNG + GIF)")
    ev.add_argument("--checkpoint", help="a trained swarm (model.pt): epsilon 0, beside the baselines")
    ev.add_argument("--no-baselines", action="store_true", help="with --checkpoint: skip the baselines")
    ev.add_argument("--traffic", action="store_true", help="with the traffic shield: no move into a cube within one "
                                                           "cell of another UAV (greedy, lawnmower, a checkpoint)")
    ev.add_argument("--clearance", type=non_negative_float, default=0.0, metavar="MARGIN",
                    help="with --checkpoint: keep out of cubes next to debris when a safe move's Q is within MARGIN "
                         "of the best (services/uav/clearance.py; needs --set layers=2 to see a move's neighbours; "
                         "0 = off)")
    ev.set_defaults(func=cmd_evaluate)

    rd = sub.add_parser("render", help="write an animation (GIF) of one episode")
    scenario_args(rd)
    rd.add_argument("--policy", choices=sorted(POLICIES), default="greedy", help="the baseline to fly")
    rd.add_argument("--out", default="episode.gif", help="the GIF to write (and a PNG of its last frame)")
    rd.add_argument("--every", type=positive_int, default=1, help="keep one frame in EVERY steps")
    rd.set_defaults(func=cmd_render)

    train_help = "train the swarm (per-UAV DQN + SRMB, federated) in one process"
    if chosen in (["train"], [], ["-h"], ["--help"]):  # its options come from DQNConfig (imports torch)
        _train_parser(sub.add_parser("train", help=train_help))
    else:
        sub.add_parser("train", help=train_help)

    mob = sub.add_parser("mobility", help="survivor mobility tools")
    mob_sub = mob.add_subparsers(dest="mobility_command", required=True, parser_class=_Parser)
    from services.env.mobility import EVENT_TYPES

    by_type: dict[str, list[str]] = {}
    for name, kind in EVENT_TYPES.items():
        by_type.setdefault(kind, []).append(name)
    fit = mob_sub.add_parser(
        "fit", help="fit per-disaster parameters from a Wang & Taylor (Dryad) CSV",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Fit the flight and pause laws of each disaster type from geotagged posts: one CSV row per\n"
                    "post, columns disaster.event, user.anon, latitude, longitude.anon, time (ISO date-time or\n"
                    "unix seconds). An event is matched to a type by name or keyword (case, spaces and\n"
                    "punctuation ignored, by substring):\n"
                    + "\n".join(f"  {kind}: {', '.join(names)}" for kind, names in by_type.items()))
    fit.add_argument("csv", help="the CSV (columns disaster.event, user.anon, latitude, longitude.anon, time)")
    fit.add_argument("--out", required=True, help="the YAML of fitted parameters to write")
    fit.set_defaults(func=cmd_mobility_fit)

    ro = sub.add_parser("router", help="run the bus's Zenoh router (prints its endpoints as JSON)")
    ro.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "deploy" / "zenoh" /
                                            "router.json5"), help="the router's Zenoh JSON5 configuration")
    ro.add_argument("--listen", nargs="+", metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447 (port 0: any)")
    ro.add_argument("--connect", nargs="+", metavar="ENDPOINT", help="other routers to chain to")
    ro.add_argument("--credentials", metavar="FILE", help="user:password lines; clients must log in "
                    "(DREUS_USER / DREUS_PASSWORD)")
    ro.add_argument("--swarm-users", metavar="USER,USER", help="with --credentials: only these users may write; "
                    "the others may only subscribe and query (Zenoh access control)")
    ro.set_defaults(func=cmd_router)

    sc = sub.add_parser("scenario", help="print a scenario's validated configuration")
    scenario_args(sc)
    sc.set_defaults(func=cmd_scenario)
    return p


def main(argv: list[str] | None = None) -> int:
    """``argv`` None: the process's own arguments; a bus service then ends the process itself
    (``os._exit``) once it has stopped: its sessions are closed and its outbox committed, and
    the interpreter's teardown (torch, Zenoh's runtime threads) takes seconds on a loaded machine,
    while a SIGTERM landing in it kills the process by the signal (exit -15: Python restores the
    default handlers as it finalises), which supervisors report as a crash."""
    service = (argv if argv is not None else sys.argv[1:])[:1] in (["env"], ["uav"], ["aggregator"], ["db"],
                                                                    ["perception"])
    if service:
        from services.common.process import shutdown_event

        shutdown_event()  # before a bus service's heavy imports: a SIGTERM while it starts is a clean stop
    args = build_parser(argv).parse_args(argv)
    try:
        code = args.func(args)
    except ConfigError as exc:
        print(f"dreus: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    if service and argv is None:
        import logging

        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code or 0)
    return code


if __name__ == "__main__":
    sys.exit(main())
