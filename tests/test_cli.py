"""The `dreus` command: real subprocesses, real files; bad input exits 2 with one line."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest


def dreus(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


@pytest.mark.parametrize("args, needle", [
    (["evaluate", "--episodes", "0"], "--episodes: 0 must be at least 1"),
    (["evaluate", "--policy", "clever"], "invalid choice: 'clever'"),
    (["evaluate", "--scenario", "tiny", "--set", "layers=9"], "layers: 9 is out of range [1, 4]"),
    (["evaluate", "--scenario", "tiny", "--set", "layers"], "layers: an override must look like field=value"),
    (["evaluate", "--scenario", "nowhere"], "scenario: unknown preset 'nowhere'"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
    (["evaluate", "--policy", "greedy", "--checkpoint", "deploy/models/small-fedavg.pt"],
     "--policy greedy and --checkpoint exclude each other"),
    (["render", "--scenario", "tiny", "--out", "x.mp4"], "render writes a GIF"),
])
def test_bad_arguments_print_one_line_and_exit_2(args, needle):
    result = dreus(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert needle in lines[0]


def test_bad_scenario_file_names_the_field(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("size_x: 12\nsize_y: 12\nsize_z: 4\nuavs: 3\nrpr: -1\n")
    result = dreus("evaluate", "--scenario", str(bad))
    assert result.returncode == 2 and result.stderr.strip().startswith("dreus: error: rpr: -1")


def test_evaluate_writes_metrics_table_json_csv_and_pictures(tmp_path):
    out = tmp_path / "ev"
    result = dreus("evaluate", "--policy", "lawnmower", "--scenario", "tiny", "--episodes", "2",
                   "--seed", "5", "--out", str(out), "--picture")
    assert result.returncode == 0, result.stderr
    assert "coverage_pct" in result.stdout
    doc = json.loads((out / "evaluation.json").read_text())
    assert doc["episodes"] == 2 and [e["seed"] for e in doc["per_episode"]] == [5, 6]
    assert 0 < doc["summary"]["coverage_pct"]["mean"] <= 100
    with open(out / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and float(rows[0]["coverage_pct"]) == pytest.approx(
        doc["per_episode"][0]["coverage_pct"])
    assert (out / "episode.png").stat().st_size > 1000 and (out / "episode.gif").stat().st_size > 1000


def test_evaluation_is_reproducible(tmp_path):
    for name in ("a", "b"):
        assert dreus("evaluate", "--policy", "random", "--scenario", "tiny", "--episodes", "1",
                     "--out", str(tmp_path / name)).returncode == 0
    a, b = (json.loads((tmp_path / n / "evaluation.json").read_text())["per_episode"] for n in "ab")
    for e in a + b:
        e.pop("agent_steps_per_s")
    assert a == b


def test_render_writes_an_animation(tmp_path):
    out = tmp_path / "ep.gif"
    result = dreus("render", "--scenario", "tiny", "--policy", "greedy", "--out", str(out), "--every", "4")
    assert result.returncode == 0, result.stderr
    assert out.exists() and out.with_suffix(".png").exists()


def test_mobility_fit_rejects_a_malformed_csv_naming_row_and_column(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("disaster.event,user.anon,latitude,longitude.anon,time\n"
                   "Napa,1,38.3,-122.3,2014-08-24 10:00:00\nNapa,1,north,-122.3,2014-08-24 11:00:00\n")
    result = dreus("mobility", "fit", str(bad), "--out", str(tmp_path / "p.yaml"))
    assert result.returncode == 2
    assert "row" in result.stderr and "latitude" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_two_checkpoints_evaluate_into_two_folders(tmp_path):
    shipped = Path(__file__).resolve().parents[1] / "deploy" / "models" / "small-fedavg.pt"
    for run in ("run-a", "run-b"):
        (tmp_path / run).mkdir()
        (tmp_path / run / "model.pt").write_bytes(shipped.read_bytes())
        result = dreus("evaluate", "--checkpoint", f"{run}/model.pt", "--scenario", "small", "--episodes", "1",
                       "--no-baselines", cwd=tmp_path)
        assert result.returncode == 0, result.stderr
    folders = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert folders == ["evaluate-run-a-model-small-s0", "evaluate-run-b-model-small-s0"]


def _options_without_help(parser, path):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _options_without_help(sub, [*path, name])
        elif not isinstance(action, argparse._HelpAction) and not action.help:
            yield " ".join(path) + " " + ("/".join(action.option_strings) or action.dest)


def test_every_option_of_every_command_has_help_text():
    import argparse

    from services.cli import SERVICES, build_parser

    missing = []
    for command in [*SERVICES, "evaluate", "render", "train", "mobility", "router", "scenario"]:
        parser = build_parser([command])  # each service's options are only built when it is chosen
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        missing += _options_without_help(sub.choices[command], [command])
    assert missing == []


# ---------------------------------------------------------------- options come from the configs' fields
#: options named after a config field that are not made from it, and why
NOT_FROM_A_FIELD = {
    ("train", "episodes"): "no value means 100, or, with --resume, as far as the resumed run was going",
    ("train", "hidden"): "a list on the command line, a tuple in DQNConfig (its default is read from there)",
    ("uav", "eps_start"): "no value means 1, or 0.05 when the swarm starts from a trained checkpoint",
    ("uav", "altitude_band"): "no value means the checkpoint's band (if it was trained with one)",
    ("up", "uavs"): "no value means the scenario's swarm",
    ("chaos", "uavs"): "no value means the scenario's swarm",
    ("train", "altitude_band"): "two numbers or none (no band), DQNConfig's default",
}


def _parsers(parser, path=()):
    import argparse

    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


def test_no_option_re_declares_a_default_or_range_its_config_holds():
    import dataclasses

    from services import cli

    checked = 0
    for command in [*cli.SERVICES, "train"]:  # a service's options exist only when it is the command
        for path, parser in _parsers(cli.build_parser([command])):
            if path[:1] != (command,):
                continue
            fields = {f.name: f for cls in getattr(parser, "config_classes", ()) for f in dataclasses.fields(cls)}
            for action in parser._actions:
                if not action.option_strings or action.dest == "help":
                    continue
                made_from = getattr(action, "config_field", None)
                if made_from is None:  # fine where it names no field, or is required (a value, no default)
                    key = (*path[-1:], action.dest)
                    mine = action.dest not in fields or action.required or key in NOT_FROM_A_FIELD
                    assert mine, (
                        f"dreus {' '.join(path)} {action.option_strings[0]} re-declares {action.dest}, a field of "
                        "its config: make it with add_field_option")
                    continue
                cls, name = made_from
                f = next(f for f in dataclasses.fields(cls) if f.name == name)
                default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
                assert action.default == default, f"{' '.join(path)} {action.option_strings[0]}"
                if f.metadata.get("lo") is not None:
                    assert "[" in action.help and "]" in action.help, action.help  # the range is shown
                if f.metadata.get("choices"):
                    assert tuple(action.choices) == tuple(f.metadata["choices"])
                checked += 1
    assert checked >= 80  # env, uav, aggregator, db serve / feed / migrate, perception, train
