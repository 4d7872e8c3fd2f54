"""The in-process trainer: reproducible, resumable exactly, aggregating on schedule; its CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from services.aggregator.federated import AggregatorConfig
from services.train.trainer import TrainConfig, Trainer
from services.uav.dqn import DQNConfig

SMALL_DQN = DQNConfig(hidden=(32, 32), batch_size=16, buffer_size=400, srmb_size=200, eps_decay_steps=200)


def config(episodes: int, aggregator: str = "fedsgd", k: int = 2, **kw) -> TrainConfig:
    return TrainConfig(scenario="tiny", episodes=episodes, seed=3, checkpoint_every=2, dqn=SMALL_DQN,
                       aggregator=AggregatorConfig(name=aggregator, k=k, fraction=0.5, seed=3), **kw)


def rows_of(path: Path) -> list[dict]:
    rows = [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]
    for r in rows:
        r.pop("agent_steps_per_s")
    return rows


def test_resume_continues_exactly_like_an_uninterrupted_run(tmp_path):
    whole = Trainer(config(4), tmp_path / "whole")
    whole.run()
    part = Trainer(config(2), tmp_path / "part")
    part.run()
    resumed = Trainer.resume(tmp_path / "part" / "resume.pt", episodes=4)
    assert resumed.episode == 2
    resumed.run()
    for k, v in whole.learner.params.items():
        torch.testing.assert_close(resumed.learner.params[k], v, rtol=0, atol=0)
    assert rows_of(tmp_path / "whole") == rows_of(tmp_path / "part")
    assert resumed.rounds == whole.rounds == 2


def test_same_seed_same_run_and_aggregation_every_k(tmp_path):
    for name in ("a", "b"):
        Trainer(config(3, aggregator="fedavg", k=3), tmp_path / name).run()
    a, b = rows_of(tmp_path / "a"), rows_of(tmp_path / "b")
    assert a == b
    assert [r.get("round") for r in a] == [None, None, 1]
    model = torch.load(tmp_path / "a" / "model.pt", weights_only=True)
    assert "global" in model and model["episode"] == 3


def test_after_fedavg_every_uav_flies_the_global_model(tmp_path):
    t = Trainer(config(1, aggregator="fedavg", k=1), tmp_path / "r")
    t.run()
    for v in t.learner.params.values():
        assert torch.equal(v[0], v[1]) and torch.equal(v[1], v[2])


def test_without_aggregation_the_uavs_stay_independent(tmp_path):
    t = Trainer(config(2, aggregator="none"), tmp_path / "r")
    t.run()
    w = t.learner.params["w0"]
    assert not torch.equal(w[0], w[1])
    assert "stacked" in torch.load(tmp_path / "r" / "model.pt", weights_only=True)


def dreus(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          timeout=300)


@pytest.mark.parametrize("flag, value, needle", [
    ("--phi", "1.5", "phi: 1.5 is out of range"), ("--sigma", "-0.1", "sigma: -0.1 is out of range"),
    ("--k", "0", "k: 0 is out of range"), ("--lr", "-1", "lr: -1.0 is out of range"),
    ("--fraction", "0", "fraction"), ("--uavs", "0", "uavs: 0 is out of range"),
])
def test_bad_hyperparameters_exit_2_naming_the_parameter(tmp_path, flag, value, needle):
    result = dreus("train", "--scenario", "tiny", "--episodes", "1", "--out", str(tmp_path / "r"),
                   flag, value)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0]
    assert not (tmp_path / "r").exists()


def test_train_then_evaluate_the_checkpoint_beside_the_baselines(tmp_path):
    out = tmp_path / "run"
    result = dreus("train", "--scenario", "tiny", "--episodes", "2", "--k", "1", "--buffer-size", "300",
                   "--srmb-size", "100", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert (out / "model.pt").exists() and (out / "config.json").exists()
    ev = dreus("evaluate", "--checkpoint", str(out / "model.pt"), "--scenario", "tiny", "--episodes", "1",
               "--out", str(tmp_path / "ev"))
    assert ev.returncode == 0, ev.stderr
    for name in ("dqn", "random", "greedy", "lawnmower"):
        assert name in ev.stdout
    doc = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert doc["policy"] == "dqn" and doc["episodes"] == 1
    again = dreus("train", "--scenario", "tiny", "--episodes", "3", "--out", str(out))
    assert again.returncode == 2 and "already holds a run" in again.stderr


def test_a_checkpoint_from_another_scenario_says_what_differs(tmp_path):
    out = tmp_path / "run"
    assert dreus("train", "--scenario", "tiny", "--episodes", "1", "--buffer-size", "100",
                 "--srmb-size", "50", "--out", str(out)).returncode == 0
    ev = dreus("evaluate", "--checkpoint", str(out / "model.pt"), "--scenario", "small", "--episodes", "1")
    assert ev.returncode == 2
    line = ev.stderr.strip()
    assert "does not fit scenario small" in line and "summary_cells: 3 then, 4 now" in line
    bogus = tmp_path / "bogus.pt"
    bogus.write_bytes(b"not a checkpoint")
    ev = dreus("evaluate", "--checkpoint", str(bogus), "--scenario", "tiny")
    assert ev.returncode == 2 and "not a DREUS checkpoint" in ev.stderr


def test_the_shipped_small_checkpoint_fits_its_preset_and_beats_random():
    from services.env.config import load_scenario
    from services.env.rollout import rollout
    from services.env.world import World
    from services.uav.policies import make_policy

    cfg = load_scenario("small")
    path = Path(__file__).resolve().parents[1] / "deploy" / "models" / "small-fedavg.pt"
    world = World(cfg)
    dqn = [rollout(world, make_policy("dqn", cfg, s, str(path)), s)["reward"] for s in (40, 41)]
    rnd = [rollout(world, make_policy("random", cfg, s), s)["reward"] for s in (40, 41)]
    assert min(dqn) > max(rnd)


def test_fedsgd_uavs_train_nothing_locally_and_the_server_steps_the_global_model(tmp_path):
    t = Trainer(config(3, aggregator="fedsgd", k=2), tmp_path / "r")
    start = {k: v.detach().clone() for k, v in t.learner.params.items()}
    t.run_episode()  # episode 1 of the round: experience only
    assert all(torch.equal(t.learner.params[k], start[k]) for k in start)
    assert t.learner.updates == 0
    t.run_episode()  # the round: one server step
    assert t.rounds == 1
    for k, v in t.learner.params.items():
        assert torch.equal(v[0], v[1]) and torch.equal(v[1], v[2])
        torch.testing.assert_close(v[0], t.global_model[k])
    assert any(not torch.equal(t.global_model[k], start[k][0]) for k in start)


def test_fedma_retrains_between_layers_in_the_trainer(tmp_path):
    cfg = config(2, aggregator="fedma", k=2)
    t = Trainer(cfg, tmp_path / "r")
    t.run_episode()
    updates = t.learner.updates
    t.run_episode()
    hidden = len(SMALL_DQN.hidden)
    # the episode's own steps, then fedma_retrain steps after each hidden layer was matched
    assert t.learner.updates - updates >= hidden * cfg.aggregator.fedma_retrain
    for v in t.learner.params.values():
        assert torch.equal(v[0], v[1])


def test_tensorboard_events_hold_the_same_scalars_as_metrics_jsonl(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, board = tmp_path / "run", tmp_path / "tb"
    result = dreus("train", "--scenario", "tiny", "--episodes", "2", "--buffer-size", "100", "--srmb-size", "50",
                   "--no-srmb", "--out", str(out), "--tensorboard", str(board))
    assert result.returncode == 0, result.stderr
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    events = EventAccumulator(str(board))
    events.Reload()
    scalars = events.Tags()["scalars"]
    for key in ("coverage_pct", "survivors_found_pct", "reward", "collisions"):
        assert key in scalars
        got = [(e.step, e.value) for e in events.Scalars(key)]
        assert got == [(r["episode"], pytest.approx(r[key], rel=1e-6)) for r in rows]
    assert json.loads((out / "config.json").read_text())["train"]["dqn"]["srmb"] is False
