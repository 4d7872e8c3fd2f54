"""The in-process trainer: one world, a batch of DQN learners and the aggregator, no bus.

``train(TrainConfig)`` runs the paper's Algorithm 1: per episode, every UAV acts epsilon-greedily,
stores its transitions (regular buffer or SRMB) and trains every ``train_freq`` steps, then takes
its end-of-episode training pass; every K episodes the local Q-networks are aggregated (FedAvg,
FedSGD, FedMA, or not at all) and the global model is sent back to every UAV.

A run directory holds ``config.json`` (everything needed to rerun it), ``metrics.jsonl`` (one line
per episode), ``model.pt`` (the latest policy, small) and ``resume.pt`` (the full state: learner,
replay, random generators, aggregator; an interrupted run continues from it exactly).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from services.aggregator.federated import AggregatorConfig, broadcast, make_aggregator
from services.common.config import ConfigError, check, setting
from services.common.memory import keep_freed_memory
from services.env.config import WorldConfig, load_scenario
from services.env.rollout import StepTrace
from services.env.world import World, episode_seed
from services.train import checkpoint as ckpt
from services.uav.dqn import BatchedDQN, DQNConfig


@dataclass(frozen=True)
class TrainConfig:
    """A training run: the world, the learner, the aggregation and the bookkeeping."""

    scenario: str = "small"
    overrides: dict = field(default_factory=dict)  # WorldConfig fields, e.g. {"uavs": 50, "rpr": 2}
    episodes: int = setting(100, 1, 10_000_000)
    seed: int = setting(0, 0, 2**32 - 1)
    checkpoint_every: int = setting(10, 1, 10_000_000, doc="M: episodes between checkpoints")
    threads: int = setting(2, 1, 256)
    dqn: DQNConfig = field(default_factory=DQNConfig)
    aggregator: AggregatorConfig = field(default_factory=lambda: AggregatorConfig(name="fedavg", k=6))
    trace_episodes: tuple = ()  # episodes (0-based) whose step-by-step progress goes to traces.jsonl

    def __post_init__(self) -> None:
        check(self)

    def world_config(self) -> WorldConfig:
        return load_scenario(self.scenario, **self.overrides)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> TrainConfig:
        d = dict(d)
        dqn = dict(d.pop("dqn"))
        dqn["hidden"] = tuple(dqn["hidden"])
        aggregator = AggregatorConfig(**d.pop("aggregator"))
        d["trace_episodes"] = tuple(d.get("trace_episodes", ()))
        return cls(**d, dqn=DQNConfig(**dqn), aggregator=aggregator)


class Trainer:
    """Holds the world, the learners and the aggregator of one run; ``run`` trains to the end."""

    def __init__(self, cfg: TrainConfig, out: Path) -> None:
        self.cfg, self.out = cfg, Path(out)
        torch.set_num_threads(cfg.threads)
        keep_freed_memory()
        self.world_cfg = cfg.world_config()
        self.world = World(self.world_cfg)
        self.learner = BatchedDQN(self.world.n_agents, self.world.layout, self.world_cfg.size_z, cfg.dqn,
                                  seed=cfg.seed, grid=(self.world_cfg.size_x, self.world_cfg.size_y))
        self.aggregator = make_aggregator(cfg.aggregator)
        self.global_model: dict[str, torch.Tensor] | None = None
        if self.aggregator is not None and self.aggregator.inputs == "gradients":
            # FedSGD: every UAV flies the global model and trains nothing locally; rounds step it
            self.learner.local_training = False
            self.global_model = {k: v[0].detach().clone() for k, v in self.learner.params.items()}
        self.episode = 0
        self.rounds = 0
        self.tensorboard: Path | None = None  # also write each episode's scalars there (torch.utils.tensorboard)

    # ------------------------------------------------------------------ one episode
    def run_episode(self) -> dict[str, Any]:
        world, learner = self.world, self.learner
        obs, _ = world.reset(episode_seed(self.cfg.seed, self.episode))
        obs_t = torch.from_numpy(obs)
        t0, stats, done = time.perf_counter(), {}, False
        trace = StepTrace() if self.episode in self.cfg.trace_episodes else None
        while not done:
            action = learner.act(obs_t)
            next_obs, reward, terminated, truncated, info = world.step(action.numpy())
            next_t = torch.from_numpy(next_obs)
            encounter = (info["collisions"] > 0) | (info["strikes"] > 0)
            encounter[info["detections"]["uav"][info["detections"]["paid"]]] = True
            stats = learner.observe(obs_t, action, torch.from_numpy(reward).float(), next_t,
                                    torch.from_numpy(terminated), torch.from_numpy(encounter)) or stats
            obs_t, done = next_t, bool(truncated.all() or terminated.all())
            if trace is not None:
                trace.add(world)
        stats = learner.end_episode(self.episode) or stats
        seconds = time.perf_counter() - t0
        metrics = world.metrics()
        row = {"episode": self.episode, **{k: metrics[k] for k in (
            "coverage_pct", "survivors_found_pct", "survivors_found", "collisions", "reward",
            "buildings_assessed", "detection_failures", "detection_distance_mean",
            "unique_cells_per_uav_mean")},
            "epsilon": learner.epsilon, "phi": learner.sorter.phi, "updates": learner.updates,
            "srmb_fill": float(learner.replay.srmb_size.float().mean()), **stats,
            "agent_steps_per_s": world.n_agents * metrics["steps"] / seconds}
        if trace is not None:
            row["trace"] = trace.to_json(self.episode)
        self.episode += 1
        if self.aggregator is not None and self.episode % self.cfg.aggregator.k == 0:
            self.aggregate()
            row["round"] = self.rounds
        return row

    def aggregate(self) -> None:
        """Send the local Q-networks to the aggregator and adopt the global model it returns."""
        learner, agg = self.learner, self.cfg.aggregator
        weights = learner.experience if agg.weighted else None
        if self.aggregator.inputs == "gradients":
            sent = learner.gradients(agg.fedsgd_batches)
        else:
            sent = {k: v.detach().clone() for k, v in learner.params.items()}
        if self.aggregator.name == "fedma" and agg.fedma_retrain > 0:
            self.global_model = self.aggregator.aggregate(sent, self.global_model, weights, retrain=self._retrain)
        else:
            self.global_model = self.aggregator.aggregate(sent, self.global_model, weights)
        learner.load_params(broadcast(self.global_model, learner.n_agents))
        if self.aggregator.inputs == "gradients":
            learner.sync_target()  # the server's step is the only update: bootstrap from it
        self.rounds += 1

    def _retrain(self, swarm: dict[str, torch.Tensor], frozen: int) -> dict[str, torch.Tensor]:
        """FedMA's local retraining: every UAV trains the layers from ``frozen`` up on its own replay."""
        self.learner.load_params(swarm)
        for _ in range(self.cfg.aggregator.fedma_retrain):
            self.learner.train_step(frozen=frozen)
        return {k: v.detach().clone() for k, v in self.learner.params.items()}

    # ------------------------------------------------------------------ the run
    def run(self, console: Console | None = None) -> list[dict]:
        self.out.mkdir(parents=True, exist_ok=True)
        doc = {"train": self.cfg.to_json(), "world": dataclasses.asdict(self.world_cfg)}
        (self.out / "config.json").write_text(json.dumps(doc, indent=1))
        rows = []
        columns = (TextColumn("[bold]train {task.fields[name]}"), BarColumn(),
                   TextColumn("ep {task.completed}/{task.total}"), TextColumn("{task.fields[last]}"),
                   TimeElapsedColumn(), TimeRemainingColumn())
        board = None
        if self.tensorboard is not None:
            from torch.utils.tensorboard import SummaryWriter

            board = SummaryWriter(str(self.tensorboard))
        with Progress(*columns, console=console) as progress, open(self.out / "metrics.jsonl", "a") as log:
            task = progress.add_task("", total=self.cfg.episodes, completed=self.episode, last="",
                                     name=self.world_cfg.name)
            while self.episode < self.cfg.episodes:
                row = self.run_episode()
                if "trace" in row:
                    with open(self.out / "traces.jsonl", "a") as traces:
                        traces.write(json.dumps(row.pop("trace")) + "\n")
                rows.append(row)
                log.write(json.dumps(row) + "\n")
                log.flush()
                if board is not None:  # the same scalars as metrics.jsonl, by episode
                    for key, value in row.items():
                        if isinstance(value, (int, float)) and not isinstance(value, bool) and key != "episode":
                            board.add_scalar(key, value, row["episode"])
                    board.flush()
                progress.update(task, completed=self.episode, last=(
                    f"coverage {row['coverage_pct']:.1f}%  found {row['survivors_found_pct']:.1f}%  "
                    f"reward {row['reward']:.0f}  eps {row['epsilon']:.2f}  "
                    f"{row['agent_steps_per_s']:,.0f} agent-steps/s"))
                if self.episode % self.cfg.checkpoint_every == 0 or self.episode == self.cfg.episodes:
                    self.save()
        if board is not None:
            board.close()
        return rows

    def save(self) -> None:
        ckpt.save_model(self.out / "model.pt", self)
        ckpt.save_resume(self.out / "resume.pt", self)

    def state(self) -> dict[str, Any]:
        """Everything a resumed run needs to continue exactly: where it is, the global model, the
        learner (networks, optimiser, replay, generators) and the aggregation strategy."""
        return {"episode": self.episode, "rounds": self.rounds, "global": self.global_model,
                "learner": self.learner.state(with_replay=True),
                "aggregator_state": {} if self.aggregator is None else self.aggregator.state()}

    def load_state(self, state: dict[str, Any]) -> None:
        self.learner.load_state(state["learner"])
        self.episode, self.rounds, self.global_model = state["episode"], state["rounds"], state["global"]
        if self.aggregator is not None:
            # a file written before strategies had state() kept FedSGD's generator at the top
            self.aggregator.load_state(state.get("aggregator_state")
                                       or {"generator": state.get("aggregator_generator")})

    @classmethod
    def resume(cls, path: Path, out: Path | None = None, episodes: int | None = None) -> Trainer:
        """Continue the run whose ``resume.pt`` is at ``path`` (optionally to more episodes)."""
        state = ckpt.load_resume(path)
        cfg = TrainConfig.from_json(state["train"])
        if episodes is not None:
            if episodes < state["episode"]:
                raise ConfigError(f"episodes: {episodes} is below the {state['episode']} already trained")
            cfg = dataclasses.replace(cfg, episodes=episodes)
        trainer = cls(cfg, Path(out) if out else Path(path).parent)
        ckpt.check_world(trainer, state)
        trainer.load_state(state)
        return trainer
