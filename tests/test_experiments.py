"""The experiments: every --quick variant end to end, the run store, the measurements and the report."""

from __future__ import annotations

import csv
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from services.experiments import measure
from services.experiments.cli import EXPERIMENTS, run_experiment
from services.experiments.report import VERDICTS, Claim, Report, Table, to_markdown, write
from services.experiments.runs import ensure_run, read_rows, read_traces, run_key, train_config
from services.train.trainer import Trainer


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("runs")


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_every_quick_experiment_writes_a_well_formed_report(name, store, tmp_path):
    paths = run_experiment(name, tmp_path / name, store, quick=True)
    doc = json.loads(paths["json"].read_text())
    assert doc["experiment"] == name and doc["claims"], "a report puts at least one claim beside ours"
    assert all(c["verdict"] in VERDICTS for c in doc["claims"])
    md = paths["md"].read_text()
    assert "**Scale:**" in md and "scenario tiny" in md  # every report states the scale it ran at
    for claim in doc["claims"]:
        assert claim["paper"] in md
    for table in doc["tables"]:
        with open(tmp_path / name / f"{table['name']}.csv") as f:
            rows = list(csv.reader(f))
        assert rows[0] == table["header"] and len(rows) == len(table["rows"]) + 1 and len(rows) > 1
        assert all(len(r) == len(rows[0]) for r in rows)
    assert doc["figures"]
    for key, curves in doc["episodes"].items():  # every training run's curve is kept beside the report
        with open(tmp_path / name / "episodes" / f"{key}.csv") as f:
            rows = list(csv.DictReader(f))
        assert [float(r["reward"]) for r in rows] == pytest.approx(curves["reward"])
    if name not in ("calibrate",):
        assert doc["episodes"], "an experiment that trains keeps its runs' curves"
    for fig in doc["figures"]:
        with Image.open(tmp_path / name / fig) as im:
            assert im.size[0] > 300 and im.size[1] > 200
        assert f"]({fig})" in md


def test_experiments_share_runs_and_reuse_them(store, tmp_path):
    run_experiment("detection", tmp_path / "a", store, quick=True)
    before = {p: p.stat().st_mtime_ns for p in store.rglob("model.pt")}
    run_experiment("coverage", tmp_path / "b", store, quick=True)  # the same swarm-size runs
    after = {p: p.stat().st_mtime_ns for p in store.rglob("model.pt")}
    assert before and all(after[p] == t for p, t in before.items())


def test_a_run_store_resumes_an_interrupted_run_exactly(tmp_path):
    cfg = train_config("tiny", 6, 3, threads=1, trace_episodes=(1, 5))
    whole = read_rows(ensure_run(cfg, tmp_path / "whole"))
    folder = tmp_path / "cut" / run_key(cfg)
    Trainer(dataclasses.replace(cfg, episodes=4, checkpoint_every=2), folder).run()
    with open(folder / "metrics.jsonl", "a") as f:  # a row written after the last checkpoint, then a crash
        f.write(json.dumps({"episode": 4, "reward": -1.0}) + "\n")
    resumed = read_rows(ensure_run(cfg, tmp_path / "cut"))
    assert [r["episode"] for r in resumed] == list(range(6))
    for a, b in zip(whole, resumed, strict=True):
        for key in ("reward", "coverage_pct", "survivors_found", "collisions"):
            assert a[key] == b[key], (a["episode"], key)
    assert sorted(read_traces(folder)) == [1, 5]


def test_run_keys_change_with_what_is_learned_but_not_with_threads():
    base = train_config("tiny", 6, 0)
    assert run_key(base) == run_key(train_config("tiny", 6, 0, threads=4))
    for other in (
        train_config("tiny", 6, 1),
        train_config("tiny", 7, 0),
        train_config("tiny", 6, 0, method="drl"),
        train_config("tiny", 6, 0, dqn={"phi": 0.5}),
        train_config("tiny", 6, 0, world={"rpr": 5}),
    ):
        assert run_key(other) != run_key(base)


def test_traces_agree_with_the_episode_metrics(tmp_path):
    folder = ensure_run(train_config("tiny", 3, 0, trace_episodes=(0, 2)), tmp_path)
    rows, traces = read_rows(folder), read_traces(folder)
    for ep in (0, 2):
        assert traces[ep]["found"][-1] == rows[ep]["survivors_found"]
        assert traces[ep]["coverage_pct"][-1] == pytest.approx(rows[ep]["coverage_pct"], abs=1e-3)
        assert len(traces[ep]["found"]) == 40  # tiny: 40 steps
        assert all(b >= a for a, b in zip(traces[ep]["found"], traces[ep]["found"][1:], strict=False))


def test_measurements():
    assert measure.first_reaching(np.array([0.1, 0.5, 0.95, 0.99]), 0.9) == 2
    assert measure.first_reaching(np.array([0.1]), 0.9) is None
    v = np.array([1.0, np.nan, 3.0, 5.0, 7.0])
    naive = [np.nanmean(v[max(0, i - 1) : i + 1]) for i in range(len(v))]
    np.testing.assert_allclose(measure.smooth(v, 2), naive)
    s = measure.spread([1.0, 3.0, np.nan])
    assert (s["mean"], s["std"], s["min"], s["max"], s["n"]) == (2.0, 1.0, 1.0, 3.0, 2)
    mean, lo, hi = measure.seed_band([np.array([1.0, 2.0, 3.0]), np.array([3.0, 4.0])])
    np.testing.assert_allclose(mean, [2.0, 3.0])
    np.testing.assert_allclose(lo, [1.0, 2.0])
    rows = [{"episode": i, "x": float(i)} for i in range(10)]
    assert measure.tail_mean(rows, "x", 4) == pytest.approx(7.5)


def test_steps_to_90_is_the_first_step_with_90_percent_found():
    from services.env.config import load_scenario
    from services.env.world import World
    from services.uav.policies import make_policy

    cfg = load_scenario("tiny")
    ep = measure.trace_episode(World(cfg), make_policy("greedy", cfg, 0), 0)
    found = np.array(ep["found_per_step"]) / cfg.survivors
    assert found[-1] * cfg.survivors == ep["survivors_found"]
    if ep["steps_to_90"] is None:
        assert found.max() < 0.9
    else:
        k = ep["steps_to_90"]
        assert found[k - 1] >= 0.9 and (k == 1 or found[k - 2] < 0.9)
    assert ep["coverage_per_step"][-1] == pytest.approx(ep["coverage_pct"])
    assert sum(ep["collisions_per_step"]) == ep["collisions"]


def test_a_report_from_fixed_numbers():
    report = Report(
        "demo",
        "A demo",
        "Fig. 0",
        {"scenario": "tiny", "UAVs": "3"},
        "dreus experiment demo",
        claims=[Claim("bigger is better", "it is: 3 > 2", "agrees")],
        tables=[Table("numbers", "Numbers", ["a", "b"], [[1, 2.5], ["x", float("nan")]])],
    )
    md = to_markdown(report)
    assert "| bigger is better | it is: 3 > 2 | **agrees** |" in md
    assert "| 1 | 2.5 |" in md and "| x | - |" in md
    assert "**Scale:** scenario tiny; UAVs 3." in md
    with pytest.raises(ValueError):
        Claim("a", "b", "maybe")


def test_write_produces_the_csv_and_json(tmp_path):
    report = Report(
        "demo",
        "A demo",
        "Fig. 0",
        {"scenario": "tiny"},
        "cmd",
        tables=[Table("t", "T", ["k", "v"], [["a", 1], ["b", 2]])],
    )
    paths = write(report, tmp_path)
    assert paths["t"].read_text().splitlines() == ["k,v", "a,1", "b,2"]
    assert json.loads(paths["json"].read_text())["tables"][0]["rows"] == [["a", 1], ["b", 2]]


def test_bad_arguments_exit_2_with_one_line(tmp_path):
    for args in (
        ["experiment", "nope"],
        ["experiment", "detection", "--quick", "--episodes", "3", "4", "5"],
        ["experiment", "rpr", "--seeds", "0"],
        ["experiment", "looks", "--quick", "--seeds", "2", "1", "1"],  # three counts for two sizes
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "services.cli", *args, "--runs", str(tmp_path)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 2, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_a_resume_file_gives_every_uav_its_own_network_and_a_model_file_the_global_one(tmp_path):
    import torch

    from services.env.config import load_scenario
    from services.uav.model_file import load_policy_params

    cfg = train_config("tiny", 3, 0, k=2)  # a round after episode 2, then one local episode
    folder = ensure_run(cfg, tmp_path)
    world = load_scenario("tiny")
    own = load_policy_params(folder / "resume.pt", world)
    shared = load_policy_params(folder / "model.pt", world)
    assert all(torch.equal(v[0], v[1]) for v in shared.values())
    assert not all(torch.equal(v[0], v[1]) for v in own.values())


def test_two_processes_needing_one_run_train_it_once(tmp_path):
    code = ("import sys; from pathlib import Path; from services.experiments.runs import ensure_run, train_config; "
            "print(ensure_run(train_config('tiny', 3, 7, threads=1), Path(sys.argv[1])))")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=300)[0].strip().splitlines()[-1] for p in procs]  # after the progress bar
    assert all(p.returncode == 0 for p in procs) and outs[0] == outs[1]
    lines = (Path(outs[0]) / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["episode"] for line in lines] == [0, 1, 2]  # trained once, not twice


def test_calibration_targets_fail_on_a_saturated_world_and_hold_on_a_separated_one():
    from services.experiments.calibrate import steps_to, targets

    def world(cov: dict[int, tuple[float, float, float]]) -> dict:
        return {n: {p: {"coverage_pct": {"mean": c}} for p, c in zip(("random", "greedy", "lawnmower"), v,
                                                                      strict=True)} for n, v in cov.items()}

    separated = targets(world({50: (29, 70, 71), 100: (49, 94, 97), 150: (64, 99, 99)}))
    assert [c.verdict for c in separated] == ["agrees"] * 5
    saturated = targets(world({50: (80, 100, 93), 100: (88, 100, 99), 150: (92.6, 100, 99.5)}))
    assert [c.verdict for c in saturated] == ["differs"] * 5
    assert steps_to([10.0, 49.9, 50.0, 90.0], 50) == 3 and steps_to([10.0, 20.0], 90) is None


def test_a_verdict_agrees_only_beyond_the_seed_spread():
    from services.experiments.measure import chain_verdict, margin_verdict

    assert margin_verdict([10, 11, 12], [5, 6, 7]) == "agrees"
    assert margin_verdict([10, 14, 6], [9, 8, 10]) == "partly"  # ahead on the mean, inside the spread
    assert margin_verdict([5, 6], [10, 11]) == "differs"
    assert margin_verdict([float("inf")] * 2, [30, 40]) == "agrees"  # never reaching a level is "more steps"
    assert margin_verdict([float("inf"), 50], [30, 40]) == "partly"
    assert margin_verdict([float("inf")] * 2, [float("inf")] * 2) == "not comparable"  # neither got there
    assert chain_verdict([[10, 11], [5, 6], [1, 2]]) == "agrees"
    assert chain_verdict([[10, 11], [5, 6], [5.5, 6.5]]) == "partly"
    assert chain_verdict([[1, 2], [5, 6], [9, 10]]) == "differs"


def test_seeds_per_swarm_size_train_that_many_runs_at_each_size(tmp_path):
    from services.experiments.base import Scale

    scale = Scale("tiny", (2, 3), (4,)).override(seeds=(2, 1))
    assert (scale.seeds_for(2), scale.seeds_for(3)) == (2, 1)
    assert scale.override(seeds=(4,)).seeds_for(3) == 4  # one count holds for every size
    assert scale.override(uavs=(5,)).seeds_for(5) == 2  # new sizes: the first size's count
    paths = run_experiment("looks", tmp_path / "out", tmp_path / "runs", quick=True, seeds=(2, 1))
    doc = json.loads(paths["json"].read_text())
    trained = sorted((r["uavs"], r["seed"]) for r in doc["runs"].values())
    assert trained == [(2, 0), (2, 0), (2, 1), (2, 1), (3, 0)]  # two arms at the first size, the child after
    assert doc["scale"]["seeds"] == "2, 1"
