"""Checkpoint files: a small model file for evaluation and deployment, a full one for resuming.

``model.pt``: the policy (the global model when the run aggregates, else every UAV's network),
the layer sizes and the world it was trained on. ``resume.pt``: all of a trainer's state (learner
with replay, optimiser, random generators, aggregator round and generator), so that a resumed run
continues exactly as the uninterrupted one would. Files are written atomically (temp + rename),
so a crash mid-write leaves the previous checkpoint intact. Loading checks what the file is and
says what differs when it does not fit the scenario.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from services.common.config import ConfigError
from services.common.files import atomic_path
from services.env.config import WorldConfig
from services.env.observe import ObsLayout
from services.uav import qnet

if TYPE_CHECKING:
    from services.train.trainer import Trainer

FORMAT_VERSION = 1
LAYOUT_FIELDS = ("layers", "reward_window", "summary_cells")


def _write(path: Path, obj: dict) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load(path: str | Path, kind: str | tuple[str, ...]) -> dict:
    """Read a checkpoint of the given kind ('model' or 'resume', or either), with a one-line error otherwise."""
    try:
        obj = torch.load(path, weights_only=True)
    except FileNotFoundError:
        raise ConfigError(f"checkpoint: {path} does not exist") from None
    except Exception as exc:  # torch raises several types for a damaged or foreign file
        raise ConfigError(f"checkpoint: {path} is not a DREUS checkpoint ({type(exc).__name__})") from None
    if not isinstance(obj, dict) or obj.get("format") != "dreus" or obj.get("version") != FORMAT_VERSION:
        raise ConfigError(f"checkpoint: {path} is not a DREUS checkpoint of version {FORMAT_VERSION}")
    kinds = (kind,) if isinstance(kind, str) else kind
    if obj.get("kind") not in kinds:
        raise ConfigError(f"checkpoint: {path} is a {obj.get('kind')} file, expected a {' or '.join(kinds)} file")
    return obj


def _header(kind: str, trainer: Trainer) -> dict[str, Any]:
    return {"format": "dreus", "version": FORMAT_VERSION, "kind": kind,
            "world": dataclasses.asdict(trainer.world_cfg), "sizes": trainer.learner.sizes,
            "episode": trainer.episode, "aggregator": trainer.cfg.aggregator.name,
            "altitude_band": list(trainer.cfg.dqn.altitude_band)}  # a constraint the policy flies under


def save_model(path: Path, trainer: Trainer) -> None:
    """The policy alone: the global model if there is one (a few hundred KB), else all networks."""
    obj = _header("model", trainer)
    if trainer.global_model is not None:
        obj["global"] = {k: v.detach().clone() for k, v in trainer.global_model.items()}
    else:
        obj["stacked"] = {k: v.detach().clone() for k, v in trainer.learner.params.items()}
    _write(path, obj)


def save_resume(path: Path, trainer: Trainer) -> None:
    obj = _header("resume", trainer)
    gen = getattr(trainer.aggregator, "generator", None)
    obj.update({"train": trainer.cfg.to_json(), "rounds": trainer.rounds,
                "global": trainer.global_model, "learner": trainer.learner.state(with_replay=True),
                "aggregator_generator": None if gen is None else gen.get_state()})
    _write(path, obj)


def restore(trainer: Trainer, state: dict) -> None:
    differs = world_differences(state["world"], trainer.world_cfg)
    if differs:
        raise ConfigError(f"checkpoint: the scenario changed since it was saved ({'; '.join(differs)})")
    trainer.learner.load_state(state["learner"])
    trainer.episode, trainer.rounds, trainer.global_model = state["episode"], state["rounds"], state["global"]
    gen = getattr(trainer.aggregator, "generator", None)
    if gen is not None and state["aggregator_generator"] is not None:
        gen.set_state(state["aggregator_generator"])


def world_differences(saved: dict, cfg: WorldConfig, fields: tuple[str, ...] | None = None) -> list[str]:
    now = dataclasses.asdict(cfg)
    names = fields or tuple(now)
    return [f"{k}: {_norm(saved.get(k))!r} then, {_norm(now[k])!r} now" for k in names
            if _norm(saved.get(k)) != _norm(now[k]) and k != "name"]


def _norm(v: Any) -> Any:
    return tuple(v) if isinstance(v, list) else v


def load_policy_params(path: str | Path, cfg: WorldConfig) -> dict[str, torch.Tensor]:
    """Stacked parameters for ``cfg.uavs`` UAVs from a checkpoint (``load_policy`` without the band)."""
    return load_policy(path, cfg)[0]


def load_policy(path: str | Path, cfg: WorldConfig) -> tuple[dict[str, torch.Tensor], tuple[int, ...]]:
    """Stacked parameters for ``cfg.uavs`` UAVs from a checkpoint, checked against ``cfg``, and the
    altitude band the policy was trained under (``()``: none; it must fly under the same one).

    A ``model.pt`` gives the global model (every UAV the same network) when the run aggregated;
    a ``resume.pt`` gives every UAV's own network as the swarm last flew it (between two
    federated rounds the local networks drift apart, and a swarm of identical greedy networks
    herds: at epsilon 0 it covers less than the same swarm's own networks do).
    """
    obj = load(path, ("model", "resume"))
    if obj["kind"] == "resume":
        obj = {**obj, "stacked": obj["learner"]["params"]}
        obj.pop("global", None)
    differs = world_differences(obj["world"], cfg, LAYOUT_FIELDS)
    layout = ObsLayout.of(cfg)
    if obj["sizes"][0] != layout.size:
        differs.append(f"observation size: {obj['sizes'][0]} then, {layout.size} now")
    if differs:
        raise ConfigError(f"checkpoint: {path} does not fit scenario {cfg.name} ({'; '.join(differs)})")
    # the header's band; a resume file written before headers carried it still has its run's config
    band = tuple(obj.get("altitude_band") or obj.get("train", {}).get("dqn", {}).get("altitude_band") or ())
    if "global" in obj:
        return {k: v.unsqueeze(0).expand(cfg.uavs, *v.shape).clone() for k, v in obj["global"].items()}, band
    stacked = obj["stacked"]
    n = next(iter(stacked.values())).shape[0]
    if n != cfg.uavs:
        raise ConfigError(f"checkpoint: {path} holds {n} separate UAV networks (trained without "
                          f"aggregation); scenario {cfg.name} has {cfg.uavs} UAVs")
    assert qnet.architecture(stacked) == obj["sizes"]
    return stacked, band
