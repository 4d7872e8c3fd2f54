"""The model file: the trained networks in a file, next to the networks themselves.

Two kinds share one format (a ``torch.save`` dict with ``format: "dreus"`` and a version):
``model`` holds the policy alone (the global model when the run aggregates, else every UAV's
network), the layer sizes, the world it was trained on and the altitude band it flies under; a
``resume`` file (written by ``services/train/checkpoint.py``) adds everything a trainer needs to
continue. Files are written atomically (temp + rename), so a crash mid-write leaves the previous
one intact. Loading checks what the file is and says what differs when it does not fit the
scenario, so a UAV process refuses a model for another world with one line, not a shape error.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from services.common.config import ConfigError
from services.common.files import atomic_path
from services.env.config import WorldConfig
from services.env.observe import ObsLayout
from services.uav import qnet

FORMAT_VERSION = 1
LAYOUT_FIELDS = ("layers", "reward_window", "summary_cells", "look_window")  # the fields that shape an observation


def header(kind: str, world: WorldConfig, sizes: list[int], **fields: Any) -> dict[str, Any]:
    """The part every file of ``kind`` ('model' or 'resume') starts with; ``fields`` are added."""
    return {"format": "dreus", "version": FORMAT_VERSION, "kind": kind,
            "world": dataclasses.asdict(world), "sizes": list(sizes), **fields}


def write(path: Path, obj: dict) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def save_model(path: Path, head: dict[str, Any], global_model: qnet.Params | None,
               stacked: qnet.Params) -> None:
    """The policy alone: the global model if there is one (a few hundred KB), else all networks."""
    obj = dict(head)
    if global_model is not None:
        obj["global"] = {k: v.detach().clone() for k, v in global_model.items()}
    else:
        obj["stacked"] = {k: v.detach().clone() for k, v in stacked.items()}
    write(path, obj)


def load(path: str | Path, kind: str | tuple[str, ...]) -> dict:
    """Read a file of the given kind ('model' or 'resume', or either), with a one-line error otherwise."""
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


def world_differences(saved: dict, cfg: WorldConfig, fields: tuple[str, ...] | None = None) -> list[str]:
    """'field: old then, new now' for each of ``fields`` (default all but the name) that changed. A
    field the saved world lacks (a file older than the field) had the field's default."""
    now = dataclasses.asdict(cfg)
    names = fields or tuple(now)
    defaults = {f.name: f.default for f in dataclasses.fields(WorldConfig)}
    then = {k: saved.get(k, defaults.get(k)) for k in names}
    return [f"{k}: {_norm(then[k])!r} then, {_norm(now[k])!r} now" for k in names
            if _norm(then[k]) != _norm(now[k]) and k != "name"]


def _norm(v: Any) -> Any:
    return tuple(v) if isinstance(v, list) else v


def load_policy_params(path: str | Path, cfg: WorldConfig) -> qnet.Params:
    """Stacked parameters for ``cfg.uavs`` UAVs from a file (``load_policy`` without the band)."""
    return load_policy(path, cfg)[0]


def load_policy(path: str | Path, cfg: WorldConfig) -> tuple[qnet.Params, tuple[int, ...]]:
    """Stacked parameters for ``cfg.uavs`` UAVs from a file, checked against ``cfg``, and the
    altitude band the policy was trained under (``()``: none; it must fly under the same one).

    A ``model`` file gives the global model (every UAV the same network) when the run aggregated;
    a ``resume`` file gives every UAV's own network as the swarm last flew it (between two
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
    if qnet.architecture(stacked) != obj["sizes"]:
        raise ConfigError(f"checkpoint: {path}'s networks are {qnet.architecture(stacked)}, its header says "
                          f"{obj['sizes']}")
    return stacked, band
