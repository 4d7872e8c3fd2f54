"""``dreus experiment algorithms`` (the paper's Fig. 8): DQN against PPO, A2C, SAC and DDPG.

Every algorithm gets the same budget of agent-steps on the same world, per disaster type, and is
flown at epsilon 0 / deterministically on the same held-out seeds; greedy and lawnmower are the
reference lines. Ours is the paper's method (SRMB-FDRL: a DQN per UAV with the SRMB, FedAvg every
K episodes, the shield) from the in-process trainer. The others come from Stable-Baselines3 (and
sb3-contrib's MaskablePPO, which gets the same action mask our shield uses) over
:class:`~services.train.sb3_env.WorldVecEnv`, one network shared by every UAV (parameter sharing,
the usual way to run a single-agent library on a swarm). SAC and DDPG need continuous actions: they
output 11 scores whose argmax is the move. Networks are 64x64 MLPs everywhere; every other
hyperparameter is the library's default except where :data:`SB3` says otherwise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.env.config import DISASTERS, load_scenario
from services.env.world import World
from services.experiments import figures
from services.experiments.base import EVAL_SEED, Context
from services.experiments.measure import margin_verdict, spread, trace_episode
from services.experiments.report import Claim, Report, Table, pm

METRICS = (("reward", "total reward"), ("coverage_pct", "coverage %"), ("survivors_found_pct", "survivors found %"),
           ("collisions", "collisions"))
NET = {"net_arch": [64, 64]}
#: name -> (class path, continuous actions, masked, keyword arguments beyond SB3's defaults)
SB3 = {
    "PPO": ("stable_baselines3.PPO", False, False, {"n_steps": 128, "batch_size": 128}),
    "MaskablePPO": ("sb3_contrib.MaskablePPO", False, True, {"n_steps": 128, "batch_size": 128}),
    "A2C": ("stable_baselines3.A2C", False, False, {}),
    "DQN (SB3)": ("stable_baselines3.DQN", False, False, {"learning_starts": 1000, "buffer_size": 50_000,
                                                          "target_update_interval": 500,
                                                          "exploration_fraction": 0.3}),
    "SAC": ("stable_baselines3.SAC", True, False, {"learning_starts": 1000, "buffer_size": 50_000,
                                                   "batch_size": 64, "train_freq": 4}),
    "DDPG": ("stable_baselines3.DDPG", True, False, {"learning_starts": 1000, "buffer_size": 50_000,
                                                     "batch_size": 64, "train_freq": 4}),
}
OURS = "DQN (ours, SRMB-FDRL)"
REFERENCES = ("greedy", "lawnmower")


def _load_class(path: str):
    module, name = path.rsplit(".", 1)
    return getattr(__import__(module, fromlist=[name]), name)


def train_sb3(name: str, cfg, steps: int, seed: int, folder: Path, threads: int = 1):
    """Train (or reuse) one SB3 model on ``cfg`` for ``steps`` agent-steps; its saved zip is the run."""
    import torch
    from stable_baselines3.common.utils import set_random_seed

    from services.train.sb3_env import WorldVecEnv

    path, continuous, _, kwargs = SB3[name]
    cls = _load_class(path)
    zip_path = folder / f"model-{steps}.zip"
    if zip_path.exists():
        return cls.load(zip_path, device="cpu")
    torch.set_num_threads(threads)
    set_random_seed(seed)
    env = WorldVecEnv(cfg, seed=seed, continuous=continuous)
    model = cls("MlpPolicy", env, policy_kwargs=dict(NET), seed=seed, device="cpu", verbose=0, **kwargs)
    model.learn(steps)
    folder.mkdir(parents=True, exist_ok=True)
    model.save(zip_path.with_suffix(".tmp.zip"))
    zip_path.with_suffix(".tmp.zip").replace(zip_path)
    return model


def _evaluate_sb3(ctx: Context, name: str, model, cfg) -> list[dict]:
    from services.train.sb3_env import SB3Policy

    _, continuous, masked, _ = SB3[name]
    policy, world = SB3Policy(model, cfg, continuous, masked), World(cfg, seed=EVAL_SEED)
    return [trace_episode(world, policy, EVAL_SEED + i) for i in range(ctx.scale.eval_episodes)]


def algorithms(ctx: Context) -> Report:
    n = ctx.scale.uavs[0]
    disasters = tuple(ctx.scale.values) or DISASTERS
    episodes = ctx.scale.episodes_for(n)
    base = load_scenario(ctx.scale.scenario, uavs=n)
    steps = episodes * base.max_steps * n  # the same agent-steps for every algorithm
    results: dict[str, dict[str, list[dict]]] = {}
    for d in disasters:
        cfg = load_scenario(ctx.scale.scenario, uavs=n, disaster=d)
        folder, _ = ctx.train(ctx.config(n, 0, world={"disaster": d}))
        per = {OURS: ctx.evaluate(n, "dqn", folder / "resume.pt", world={"disaster": d})}
        for name in SB3:
            ctx.console.log(f"algorithms: {name} on {d}, {steps:,} agent-steps")
            run = ctx.runs / "sb3" / f"{cfg.name}-u{n}-{d}-{name.replace(' ', '').replace('(', '').replace(')', '')}-s0"
            per[name] = _evaluate_sb3(ctx, name, train_sb3(name, cfg, steps, 0, run, ctx.threads), cfg)
        for ref in REFERENCES:
            per[ref] = ctx.evaluate(n, ref, world={"disaster": d})
        results[d] = per
    names = [OURS, *SB3, *REFERENCES]
    report = Report("algorithms", "DQN against PPO, A2C, SAC and DDPG, per disaster type", "Fig. 8",
                    {**ctx.scale.describe(), "agent-steps per algorithm": f"{steps:,}"}, ctx.command)
    stats = {(d, a, k): spread([e[k] for e in results[d][a]]) for d in disasters for a in names for k, _ in METRICS}
    report.tables.append(Table(
        "algorithms", f"Epsilon 0 / deterministic, {ctx.scale.eval_episodes} held-out episodes per cell",
        ["disaster", "algorithm", *(label for _, label in METRICS)],
        [[d, a, *(pm(stats[d, a, k], 0 if k in ("reward", "collisions") else 1) for k, _ in METRICS)]
         for d in disasters for a in names]))
    fig, axes = figures.figure(len(METRICS), width=4.6)
    learned = [OURS, *SB3]
    width = 0.8 / len(names)
    for ax, (k, label) in zip(axes, METRICS, strict=True):
        x = np.arange(len(disasters))
        for j, a in enumerate(names):
            means = [stats[d, a, k]["mean"] for d in disasters]
            errs = [stats[d, a, k]["std"] for d in disasters]
            hatch = "//" if a in REFERENCES else None
            ax.bar(x + (j - len(names) / 2 + 0.5) * width, means, width, yerr=errs, label=a, color=f"C{j}",
                   hatch=hatch, capsize=2)
        ax.set_xticks(x, [d.replace("_", " ") for d in disasters], rotation=20, fontsize=8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=7)
    report.figures.append(figures.save(fig, ctx.out / "algorithms.png"))
    for k, label in METRICS:
        lower = k == "collisions"
        wins = 0
        for d in disasters:
            ours = [e[k] for e in results[d][OURS]]
            verdicts = [margin_verdict(*(([e[k] for e in results[d][a]], ours) if lower else
                                         (ours, [e[k] for e in results[d][a]]))) for a in SB3]
            wins += all(v == "agrees" for v in verdicts)
        report.claims.append(Claim(
            f"DQN is the best of the five algorithms on {label} ({'fewest' if lower else 'most'}), every disaster",
            f"ahead of every SB3 algorithm by more than the episode spread on {wins}/{len(disasters)} disasters",
            "agrees" if wins == len(disasters) else "partly" if wins else "differs"))
    report.data["results"] = {d: {a: {k: stats[d, a, k] for k, _ in METRICS} for a in names} for d in disasters}
    report.data["agent_steps"] = steps
    report.notes.append(
        "SB3 algorithms share one network over every UAV (parameter sharing through `WorldVecEnv`, one env per "
        "UAV); ours keeps a network per UAV and averages them every 6 episodes (FedAvg). SAC and DDPG act "
        "through 11 scores whose argmax is the move. MaskablePPO gets the same action mask as our shield; the "
        f"others fly unmasked. Learned policies: {', '.join(learned)}; references (hatched): greedy, lawnmower.")
    return report
