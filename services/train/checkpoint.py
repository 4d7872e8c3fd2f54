"""The trainer's files: ``model.pt`` for evaluation and deployment, ``resume.pt`` for resuming.

Both are the model file format of ``services/uav/model_file.py``. ``resume.pt`` adds the trainer's
whole state (``Trainer.state()``: learner with replay, optimiser, random generators, aggregator
round and strategy), so that a resumed run continues exactly as the uninterrupted one would.
This module only reads and writes: what is in the state is the trainer's business.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.common.config import ConfigError
from services.uav import model_file

if TYPE_CHECKING:
    from services.train.trainer import Trainer


def _header(kind: str, trainer: Trainer) -> dict[str, Any]:
    return model_file.header(kind, trainer.world_cfg, trainer.learner.sizes, episode=trainer.episode,
                             aggregator=trainer.cfg.aggregator.name,
                             altitude_band=list(trainer.cfg.dqn.altitude_band))  # a constraint it flies under


def save_model(path: Path, trainer: Trainer) -> None:
    model_file.save_model(path, _header("model", trainer), trainer.global_model, trainer.learner.params)


def save_resume(path: Path, trainer: Trainer) -> None:
    model_file.write(path, {**_header("resume", trainer), "train": trainer.cfg.to_json(), **trainer.state()})


def load_resume(path: str | Path) -> dict:
    return model_file.load(path, "resume")


def check_world(trainer: Trainer, state: dict) -> None:
    """A resume file fits only the world it was saved on, every field of it."""
    differs = model_file.world_differences(state["world"], trainer.world_cfg)
    if differs:
        raise ConfigError(f"checkpoint: the scenario changed since it was saved ({'; '.join(differs)})")
