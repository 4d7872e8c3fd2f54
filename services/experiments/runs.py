"""Training runs of the experiments: the three learning methods, and a store of finished runs.

Every experiment is a set of ``dreus train`` runs plus evaluations of their models. A run lives in
``ROOT/KEY/`` where the key is readable (scenario, swarm size, method, seed, episodes) and ends in
a hash of the full configuration, so two experiments that need the same run (``detection`` and
``coverage`` both train the swarm-size runs) share it, an interrupted experiment picks up where it
stopped (from the run's ``resume.pt``), and a changed hyperparameter can never reuse a stale run.
The thread count is not part of the key: it changes speed, not what is learned.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import torch
from rich.console import Console

from services.aggregator.federated import AggregatorConfig
from services.experiments.archive import restore, save
from services.train.trainer import TrainConfig, Trainer
from services.uav.dqn import DQNConfig


@dataclass(frozen=True)
class Method:
    """A learning method of the paper's Fig. 11: the aggregation and the share of SRMB in a batch."""

    label: str
    aggregator: str
    sigma: float
    srmb: bool = True


#: The paper's comparators: DRL is plain independent DQN (one regular replay, no sorter, no SRMB),
#: FDRL the same with FedAvg, SRMB-FDRL the paper's method (sorter, SRMB, sampler, FedAvg).
METHODS: dict[str, Method] = {
    "drl": Method("DRL (independent DQN)", "none", 0.0, srmb=False),
    "fdrl": Method("FDRL (FedAvg, no SRMB)", "fedavg", 0.0, srmb=False),
    "srmb-fdrl": Method("SRMB-FDRL", "fedavg", 0.66),
}


def train_config(
    scenario: str,
    episodes: int,
    seed: int,
    method: str = "srmb-fdrl",
    k: int = 6,
    threads: int = 2,
    world: dict | None = None,
    dqn: dict | None = None,
    aggregator: str | None = None,
    trace_episodes: tuple = (),
) -> TrainConfig:
    """The experiments' training configuration: the README's paper recipe unless overridden.

    ``world`` overrides scenario fields (``uavs``, ``rpr``), ``dqn`` learner fields (``phi``,
    ``sigma``, ``shield``); ``aggregator`` replaces the method's aggregation (Table II).
    """
    m = METHODS[method]
    learner = {"phi": 0.75, "sigma": m.sigma, "srmb": m.srmb, **(dqn or {})}
    agg = AggregatorConfig(name=aggregator or m.aggregator, k=k, seed=seed)
    return TrainConfig(
        scenario=scenario,
        overrides=dict(world or {}),
        episodes=episodes,
        seed=seed,
        checkpoint_every=max(1, min(50, episodes // 4)),
        threads=threads,
        dqn=DQNConfig(**learner),
        aggregator=agg,
        trace_episodes=tuple(trace_episodes),
    )


def run_key(cfg: TrainConfig) -> str:
    """A readable folder name that changes whenever anything that affects learning changes."""
    doc = cfg.to_json()
    for volatile in ("threads", "checkpoint_every"):
        doc.pop(volatile)
    # a learner field added after runs were stored is left out at its default: those runs keep their keys
    for added, default in (("traffic", False), ("n_step", 1)):
        if doc["dqn"].get(added) == default:
            doc["dqn"].pop(added)
    digest = hashlib.sha1(json.dumps(doc, sort_keys=True, default=list).encode()).hexdigest()[:8]
    world = cfg.world_config()
    return f"{world.name}-u{world.uavs}-{cfg.aggregator.name}-k{cfg.aggregator.k}-s{cfg.seed}-e{cfg.episodes}-{digest}"


def read_rows(run: Path) -> list[dict]:
    """A run's episode rows, one per episode (a row repeated by a resume counts once, the last)."""
    path = run / "metrics.jsonl"
    if not path.exists():
        return []
    by_episode = {}
    for line in path.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            by_episode[row["episode"]] = row
    return [by_episode[e] for e in sorted(by_episode)]


def read_traces(run: Path) -> dict[int, dict]:
    path = run / "traces.jsonl"
    if not path.exists():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            trace = json.loads(line)
            out[trace["episode"]] = trace
    return out


def _drop_after(path: Path, episode: int) -> None:
    """Keep only the lines of a JSONL file of episodes below ``episode`` (rows a resume will redo)."""
    if path.exists():
        keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["episode"] < episode]
        path.write_text("".join(ln + "\n" for ln in keep))


def _finished(folder: Path, cfg: TrainConfig) -> bool:
    return len(read_rows(folder)) >= cfg.episodes and (folder / "model.pt").exists()


def finished(cfg: TrainConfig, root: Path, archive: Path | None = None) -> bool:
    """Whether the store under ``root`` (or the ``archive``) already holds a finished run of ``cfg``
    (nothing to train)."""
    key = run_key(cfg)
    return _finished(Path(root) / key, cfg) or bool(archive and (Path(archive) / key / "model.pt").exists())


def ensure_run(cfg: TrainConfig, root: Path, console: Console | None = None, archive: Path | None = None) -> Path:
    """The folder of a finished run of ``cfg`` under ``root``: reused, restored from ``archive``
    (``services.experiments.archive``), resumed or trained from scratch; a run trained here is
    archived there too.

    A lock on the folder (``flock``, released by the kernel if the process dies) lets several
    experiments share one store: a second process that needs the same run waits for it.
    """
    folder = Path(root) / run_key(cfg)
    if _finished(folder, cfg):
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not _finished(folder, cfg) and not (archive and restore(folder.name, root, archive)
                                               and _finished(folder, cfg)):
            _train(cfg, folder, console)
            if archive:
                save(folder, archive)
    return folder


def _train(cfg: TrainConfig, folder: Path, console: Console | None) -> None:
    resume = folder / "resume.pt"
    trainer = Trainer.resume(resume, episodes=cfg.episodes) if resume.exists() else Trainer(cfg, folder)
    torch.set_num_threads(cfg.threads)  # a resumed run keeps its key, not its old thread count
    for name in ("metrics.jsonl", "traces.jsonl"):
        _drop_after(folder / name, trainer.episode)
    trainer.run(console)
