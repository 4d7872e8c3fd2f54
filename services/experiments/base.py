"""What every experiment gets: its scale, where runs live, and the helpers to train and evaluate.

An experiment is a function ``(Context) -> Report``. Its ``Scale`` says how big it runs (the
default full scale, or the ``--quick`` smoke-test scale, or the user's overrides) and is written
at the top of every report, so a number is never read without the size it was measured at.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console

from services.common.config import ConfigError
from services.env.config import load_scenario
from services.env.world import World
from services.experiments import eval_cache
from services.experiments.measure import trace_episode
from services.experiments.runs import ensure_run, finished, read_rows, run_key, train_config
from services.train.trainer import TrainConfig
from services.uav.policies import make_policy

EVAL_SEED = 10_000  # evaluation episodes use seeds EVAL_SEED + i, never met in training


@dataclass(frozen=True)
class Scale:
    """How big an experiment runs. ``episodes`` has one entry per swarm size (or one for all), and so
    may ``seeds_by_size`` (read by ``seeds_for``; the experiments that train one size read ``seeds``)."""

    scenario: str
    uavs: tuple[int, ...]
    episodes: tuple[int, ...]
    seeds: int = 1
    seeds_by_size: tuple[int, ...] = ()  # training seeds per swarm size, where they differ
    eval_episodes: int = 5
    tail: int = 50  # episodes averaged for "where a run ended up"
    values: tuple = ()  # the values an experiment sweeps (RPR, phi, K, ...)

    def __post_init__(self) -> None:
        if not self.uavs or min(self.uavs) < 1:
            raise ConfigError(f"uavs: expected at least one swarm size >= 1, got {self.uavs}")
        if len(self.episodes) not in (1, len(self.uavs)) or min(self.episodes) < 1:
            raise ConfigError(
                f"episodes: give one count >= 1, or one per swarm size ({len(self.uavs)}), got {self.episodes}"
            )
        if self.seeds < 1 or self.eval_episodes < 1 or min(self.seeds_by_size, default=1) < 1:
            raise ConfigError("seeds, eval-episodes: must be at least 1")
        if self.seeds_by_size and len(self.seeds_by_size) != len(self.uavs):
            raise ConfigError(f"seeds: give one count, or one per swarm size ({len(self.uavs)}), "
                              f"got {self.seeds_by_size}")

    def seeds_for(self, uavs: int) -> int:
        return self.seeds_by_size[self.uavs.index(uavs)] if self.seeds_by_size else self.seeds

    def episodes_for(self, uavs: int) -> int:
        return self.episodes[0] if len(self.episodes) == 1 else self.episodes[self.uavs.index(uavs)]

    def describe(self) -> dict:
        sizes = ", ".join(str(u) for u in self.uavs)
        eps = ", ".join(str(e) for e in self.episodes)
        out = {
            "scenario": self.scenario,
            "UAVs": sizes,
            "training episodes": eps,
            "seeds": ", ".join(str(s) for s in self.seeds_by_size) or self.seeds,
            "evaluation episodes": f"{self.eval_episodes} (epsilon 0, seeds {EVAL_SEED}+)",
        }
        if self.values:
            out["values"] = ", ".join(str(v) for v in self.values)
        return out

    def override(
        self,
        uavs: tuple[int, ...] | None = None,
        episodes: tuple[int, ...] | None = None,
        seeds: tuple[int, ...] | None = None,
        eval_episodes: int | None = None,
    ) -> Scale:
        """The scale with what is given replaced; ``seeds`` is one count, or one per swarm size."""
        changes = {
            k: v
            for k, v in (("uavs", uavs), ("episodes", episodes), ("eval_episodes", eval_episodes))
            if v
        }
        if seeds:
            changes["seeds"], changes["seeds_by_size"] = seeds[0], (tuple(seeds) if len(seeds) > 1 else ())
        if "uavs" in changes and "episodes" not in changes and len(self.episodes) > 1:
            changes["episodes"] = (max(self.episodes),)
        if "uavs" in changes and "seeds_by_size" not in changes and self.seeds_by_size:
            changes["seeds_by_size"] = ()
        scale = dataclasses.replace(self, **changes)
        return dataclasses.replace(scale, tail=max(1, min(scale.tail, min(scale.episodes) // 4 or 1)))


@dataclass
class Context:
    """An experiment's scale, folders and console; ``train`` and ``evaluate`` do the work."""

    name: str
    scale: Scale
    out: Path  # the report's folder
    runs: Path  # the shared store of training runs
    command: str
    threads: int = 1
    quick: bool = False
    console: Console = field(default_factory=Console)
    archive: Path | None = None  # finished runs restored from and saved to (services.experiments.archive)
    used: dict = field(default_factory=dict)  # run key -> episode rows of every training run asked for
    described: dict = field(default_factory=dict)  # run key -> what it trained (method, seed, world)

    def config(
        self,
        uavs: int,
        seed: int,
        method: str = "srmb-fdrl",
        world: dict | None = None,
        dqn: dict | None = None,
        aggregator: str | None = None,
        k: int = 6,
        trace: bool = False,
    ) -> TrainConfig:
        episodes = self.scale.episodes_for(uavs) if uavs in self.scale.uavs else max(self.scale.episodes)
        traced = tuple(sorted({0, episodes // 2 - 1, episodes - 1} - {-1})) if trace else ()
        return train_config(
            self.scale.scenario,
            episodes,
            seed,
            method,
            k=k,
            threads=self.threads,
            world={"uavs": uavs, **(world or {})},
            dqn=dqn,
            aggregator=aggregator,
            trace_episodes=traced,
        )

    def train(self, cfg: TrainConfig) -> tuple[Path, list[dict]]:
        """The run of ``cfg`` (trained now unless the store has it) and its episode rows."""
        reused = finished(cfg, self.runs, self.archive)
        self.console.log(
            f"[bold]{self.name}[/]: {'reusing the finished' if reused else 'training the'} run of "
            f"{cfg.world_config().uavs} UAVs, {cfg.aggregator.name} k {cfg.aggregator.k}, seed {cfg.seed}, "
            f"{cfg.episodes} episodes ({run_key(cfg)})"
        )
        folder = ensure_run(cfg, self.runs, self.console, self.archive)
        rows = read_rows(folder)[: cfg.episodes]
        self.used[folder.name] = rows
        d, a = cfg.dqn, cfg.aggregator
        self.described[folder.name] = {
            "uavs": cfg.world_config().uavs, "seed": cfg.seed, "episodes": cfg.episodes, "aggregator": a.name,
            "k": a.k, "srmb": d.srmb, "phi": d.phi, "sigma": d.sigma if d.srmb else 0.0, "shield": d.shield,
            "world": ";".join(f"{k}={v}" for k, v in sorted(cfg.overrides.items()) if k != "uavs")}
        return folder, rows

    def evaluate(self, uavs: int, policy: str, checkpoint: Path | None = None, world: dict | None = None,
                 traffic: bool = False, clearance: float = 0.0) -> list[dict]:
        """``eval_episodes`` step-by-step episodes of a policy (a baseline, or ``dqn`` + checkpoint),
        with the traffic shield when ``traffic`` and the clearance shield's ``clearance`` margin; reused
        from the store when nothing they depend on changed (``eval_cache``)."""
        if checkpoint is not None and not Path(checkpoint).exists():
            raise ConfigError(f"{checkpoint}: not in the run store (a run restored from the archive keeps its "
                              "global model, not resume.pt): delete the run's folder there to train it again")
        cfg = load_scenario(self.scale.scenario, uavs=uavs, **(world or {}))
        n = self.scale.eval_episodes

        def run() -> list[dict]:
            env = World(cfg, seed=EVAL_SEED)
            agent = make_policy(policy, cfg, EVAL_SEED, str(checkpoint) if checkpoint else None, traffic, clearance)
            return [trace_episode(env, agent, EVAL_SEED + i) for i in range(n)]

        name = eval_cache.key(cfg, policy, checkpoint, traffic, EVAL_SEED, n, clearance)
        out, reused = eval_cache.cached(self.runs, name, run)
        shields = (" + traffic shield" if traffic else "") + (f" + clearance {clearance:g}" if clearance else "")
        self.console.log(f"{self.name}: {'reused the evaluation of' if reused else 'evaluated'} {policy}"
                         f"{shields} on {uavs} UAVs, {len(out)} episodes")
        return out
