"""Every code block of the README, read from the README itself and run on the tiny preset.

The blocks are extracted from ``README.md`` at test time, so the README and this test cannot drift:
a block added to the README fails ``test_every_block_is_run`` until a test here runs it. Each
command runs as written after the few rewrites in :data:`REWRITES` (the tiny preset, a couple of
episodes, free ports instead of 7447 / 8080), in a scratch folder that holds only ``deploy/models``.
Long-running services (``dreus router``, ``db serve``, ``uav``, ``aggregator``, ``perception``) are
started in the block's order and waited on until ready (the router's endpoint line, ``/readyz``, a
liveliness token); every other line must exit 0.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import wait_for

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BIN = Path(sys.executable).parent
MISSION = "readme"


@dataclass(frozen=True)
class Block:
    line: int  # of the opening fence, 1-based
    lang: str
    text: str

    @property
    def commands(self) -> list[str]:
        """Shell lines with backslash continuations joined (comments stay: bash ignores them)."""
        return [c for c in self.text.replace("\\\n", " ").splitlines() if c.strip()]


def readme_blocks() -> list[Block]:
    out, lines = [], README.read_text().splitlines()
    i = 0
    while i < len(lines):
        if lines[i].startswith("```"):
            start, lang = i, lines[i][3:].strip()
            i += 1
            body = []
            while not lines[i].startswith("```"):
                body.append(lines[i])
                i += 1
            out.append(Block(start + 1, lang, "\n".join(body) + "\n"))
        i += 1
    return out


def block(first: str) -> Block:
    """The README block whose first line starts with ``first``."""
    found = [b for b in readme_blocks() if b.text.startswith(first)]
    assert len(found) == 1, f"README: {len(found)} blocks start with {first!r}"
    return found[0]


#: (pattern, replacement) applied to every command: the tiny preset, short runs, the test's own ports
REWRITES = [
    (r'load_scenario\("paper"(, uavs=150)?\)', 'load_scenario("tiny")'),
    (r"--scenario (paper|small)\b", "--scenario tiny"),
    (r"--uavs \d+", "--uavs 3"),
    (r"--set uavs=\d+", "--set uavs=3"),
    (r"--per-process \d+", "--per-process 2"),
    (r"--ids 0-4", "--ids 0-1"),
    (r"--ids 5-9", "--ids 2"),
]


def rewrite(command: str, ports: dict[str, int], as_written: bool = False) -> str:
    """The command on the tiny preset with a couple of episodes (``as_written``: only the ports)."""
    for pattern, repl in [] if as_written else REWRITES:
        command = re.sub(pattern, repl, command)
    if not as_written:
        resumed = "--resume" in command
        command = re.sub(r"--episodes \d+", "--episodes 3" if resumed else "--episodes 2", command)
    for old, new in ports.items():
        command = command.replace(old, str(new))
    return command


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Shell:
    """Runs README lines in one scratch folder with one environment (``export`` lines update it)."""

    def __init__(self, cwd: Path, as_written: bool = False) -> None:
        self.cwd, self.as_written = cwd, as_written
        self.env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}", "DREUS_MISSION": MISSION,
                    "PYTHONUNBUFFERED": "1"}
        self.ports = {"7447": free_port(), "8080": free_port()}
        self.daemons: list[tuple[str, subprocess.Popen]] = []
        (cwd / "deploy").mkdir(exist_ok=True)
        (cwd / "deploy" / "models").symlink_to(ROOT / "deploy" / "models")
        (cwd / "deploy" / "mobility").mkdir()

    @property
    def router(self) -> str:
        return f"tcp/127.0.0.1:{self.ports['7447']}"

    def run(self, command: str, timeout: float = 600) -> subprocess.CompletedProcess:
        command = rewrite(command, self.ports, self.as_written)
        if command.startswith("export "):
            done = subprocess.run(["bash", "-c", f"{command} && env -0"], cwd=self.cwd, env=self.env,
                                  capture_output=True, text=True, timeout=60)
            assert done.returncode == 0, (command, done.stderr)
            self.env = dict(kv.split("=", 1) for kv in done.stdout.split("\0") if "=" in kv)
            return done
        if is_daemon(command):
            self.start(command)
            return subprocess.CompletedProcess(command, 0)
        done = subprocess.run(["bash", "-c", command], cwd=self.cwd, env=self.env, capture_output=True,
                              text=True, timeout=timeout)
        assert done.returncode == 0, f"README line failed ({done.returncode}): {command}\n{done.stderr[-3000:]}"
        return done

    def start(self, command: str) -> None:
        before = self.alive()
        log = (self.cwd / f"daemon{len(self.daemons)}.log").open("w")
        proc = subprocess.Popen(["bash", "-c", f"exec {command}"], cwd=self.cwd, env=self.env,
                                stdout=subprocess.PIPE, stderr=log, text=True)
        self.daemons.append((command, proc))
        if " router " in f" {command} ":
            line = proc.stdout.readline()
            assert json.loads(line)["endpoints"], (command, line)
        elif " db serve " in f" {command} ":
            port = re.search(r"--port (\d+)", command).group(1)
            assert wait_for(lambda: proc.poll() is None and http_ok(f"http://127.0.0.1:{port}/readyz"), 120), \
                (command, proc.poll(), self.log(len(self.daemons) - 1))
        else:  # a bus service: ready once its liveliness token is on the router
            assert wait_for(lambda: proc.poll() is None and self.alive() > before, 120), \
                (command, proc.poll(), self.log(len(self.daemons) - 1))

    def log(self, i: int) -> str:
        return (self.cwd / f"daemon{i}.log").read_text()[-3000:]

    def alive(self) -> int:
        """Liveliness tokens of the mission on the router (0 before the router is up)."""
        if not self.daemons:
            return 0
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([self.router]))
        with zenoh.open(conf) as session:
            return sum(1 for r in session.liveliness().get(f"dreus/{MISSION}/alive/**", timeout=2.0) if r.ok)

    def stop(self) -> dict[str, int]:
        """SIGTERM every daemon, newest first; their exit codes."""
        codes = {}
        for command, proc in reversed(self.daemons):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                codes[command] = proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                codes[command] = proc.wait()
        self.daemons.clear()
        return codes


DAEMONS = ("router", "db serve", "uav", "aggregator", "perception manager", "perception worker")


def is_daemon(command: str) -> bool:
    words = shlex.split(command, comments=True)
    return len(words) > 1 and words[0] == "dreus" and any(" ".join(words[1:]).startswith(d) for d in DAEMONS)


def http_ok(url: str, headers: dict | None = None) -> bool:
    import urllib.request

    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=5) as r:
            return 200 <= r.status < 300
    except OSError:
        return False


@pytest.fixture
def shell(tmp_path):
    sh = Shell(tmp_path)
    yield sh
    sh.stop()


# --------------------------------------------------------------------------------------------- the blocks
#: the first line of every README block, and the test that runs it
RUN_BY = {
    "make run": "test_quick_start",
    "import numpy as np": "test_python_blocks",
    "world = World(": "test_python_blocks",
    "dreus up --scenario": "test_dreus_up_block",
    "dreus router --listen": "test_services_by_hand",
    "export ADMIN=": "test_database_blocks",
    'curl -H "Authorization': "test_database_blocks",
    "dreus perception manager": "test_perception_block",
    "dreus perceive photo.jpg": "test_perceive_block",
    "dreus chaos --profile": "test_chaos_block",
    "dreus train --scenario": "test_training_block",
    "dreus evaluate --policy": "test_command_line_block",
    "dreus evaluate --checkpoint deploy/models/paper-recipe.pt": "test_shipped_paper_model_block",
    "dreus evaluate --checkpoint deploy/models/paper-looks.pt": "test_shipped_looks_model_block",
    "dreus experiment NAME": "test_experiment_synopsis",
    "dreus experiment calibrate": "test_experiment_blocks",
}


def test_every_block_is_run():
    tests = {name for name in globals() if name.startswith("test_")}
    for b in readme_blocks():
        owner = [t for first, t in RUN_BY.items() if b.text.startswith(first)]
        assert owner, f"README line {b.line}: a code block no test runs ({b.text.splitlines()[0]!r})"
        assert owner[0] in tests, owner


def test_python_blocks(tmp_path):
    """Each Python block as a script of its own (so ``if __name__ == "__main__"`` is what it says)."""
    for first in ("import numpy as np", "world = World("):
        b = block(first)
        setup = "" if first.startswith("import") else (
            "from services.env.config import load_scenario\nfrom services.env.world import World\n")
        script = tmp_path / f"block{b.line}.py"
        script.write_text(setup + rewrite(b.text, {}))
        done = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, (b.line, done.stderr[-3000:])
        assert "leaked shared_memory" not in done.stderr, done.stderr


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_quick_start(tmp_path):
    """``make run`` as written (the small preset: the shipped small checkpoint is made for it)."""
    b = block("make run")
    assert b.commands == ["make run", "make test"]  # make test is the suite this test belongs to
    done = subprocess.run(["make", "-C", str(ROOT), "run", f"OUT={tmp_path / 'quickstart'}", f"PY={sys.executable}"],
                          capture_output=True, text=True, timeout=850)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    for name in ("evaluation.json", "episodes.csv", "episode.png", "episode.gif"):
        assert (tmp_path / "quickstart" / name).stat().st_size > 0, name
    assert "greedy" in done.stdout and "survivors" in done.stdout


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_dreus_up_block(shell):
    for command in block("dreus up --scenario").commands:
        done = shell.run(command)
        assert "survivors" in done.stdout + done.stderr


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_services_by_hand(shell):
    commands = block("dreus router --listen").commands
    assert [c.split()[1] for c in commands] == ["router", "aggregator", "uav", "uav", "env"]
    for command in commands:
        done = shell.run(command)
    episodes = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    assert [e["episode"] for e in episodes] == [0, 1]
    assert all(e["uavs_alive"] == 3 for e in episodes), episodes
    for command, proc in shell.daemons:  # the README: "UAV processes exit when the mission ends"
        if command.startswith("dreus uav"):
            assert proc.wait(timeout=120) == 0, (command, proc.returncode)
    codes = shell.stop()
    assert all(code == 0 for code in codes.values()), codes


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_database_blocks(tmp_path):
    """As written, on the small preset: the tiny one's 160 s of mission raise no alert to acknowledge."""
    shell = Shell(tmp_path, as_written=True)
    try:
        shell.run(block("dreus router --listen").commands[0])
        for command in block("export ADMIN=").commands:
            shell.run(command)
        for command in block('curl -H "Authorization').commands:
            shell.run(re.sub(r"^curl ", "curl -fsS ", command))  # -f: a 4xx or 5xx answer fails the line
        assert (shell.cwd / "coverage.png").read_bytes()[:4] == b"\x89PNG"
        assert shell.env["ALERT"].isdigit()
    finally:
        codes = shell.stop()
    assert all(code == 0 for code in codes.values()), codes


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_perception_block(shell):
    shell.run(block("dreus router --listen").commands[0])
    for command in block("dreus perception manager").commands:
        shell.run(command)
    codes = shell.stop()
    assert all(code == 0 for code in codes.values()), codes


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_perceive_block(shell):
    import importlib.util

    import cv2

    assets = Path(importlib.util.find_spec("ultralytics").submodule_search_locations[0]) / "assets"
    shutil.copy(assets / "bus.jpg", shell.cwd / "photo.jpg")
    frame = cv2.imread(str(assets / "bus.jpg"))
    video = cv2.VideoWriter(str(shell.cwd / "flight.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 5,
                            (frame.shape[1], frame.shape[0]))
    for _ in range(4):
        video.write(frame)
    video.release()
    for command in block("dreus perceive photo.jpg").commands:
        shell.run(command)
    found = json.loads((shell.cwd / "runs" / "perceive" / "photo.json").read_text())
    assert (shell.cwd / "runs" / "perceive" / "photo.annotated.jpg").stat().st_size > 0
    assert len(found["persons"]) == 4  # the README: "On Ultralytics' bus.jpg it finds 4 persons and 2 faces"
    assert sum(p.get("face") is not None for p in found["persons"]) == 2


@pytest.mark.chaos
@pytest.mark.timeout(1200)
def test_chaos_block(tmp_path):
    """As written: the profiles' schedules need the episodes the README gives them to show recovery."""
    shell = Shell(tmp_path, as_written=True)
    for command in block("dreus chaos --profile").commands:
        shell.run(command)
    assert (shell.cwd / "runs" / "chaos" / "report.md").exists()


@pytest.mark.timeout(600)
def test_training_block(shell):
    for command in block("dreus train --scenario").commands:
        shell.run(command)
    rows = (shell.cwd / "runs" / "paper-fedavg" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["episode"] for r in rows] == [0, 1, 2]  # trained 2, resumed to 3


@pytest.mark.timeout(600)
def test_command_line_block(shell):
    from test_mobility import write_synthetic_csv

    write_synthetic_csv(shell.cwd / "wang_taylor.csv")
    for command in block("dreus evaluate --policy").commands:
        shell.run(command)
    assert (shell.cwd / "ep.gif").read_bytes()[:3] == b"GIF"
    assert (shell.cwd / "deploy" / "mobility" / "fitted.yaml").stat().st_size > 0


def fly_shipped_block(tmp_path: Path, first: str):
    """Run the README block that starts with ``first`` as written; a function of (policy, metric) giving the
    mean over its episodes."""
    shell = Shell(tmp_path, as_written=True)
    (command,) = block(first).commands
    shell.run(command + " --out runs/shipped")

    def mean(policy: str, key: str) -> float:
        folder = shell.cwd / "runs" / "shipped" / ("" if policy == "dqn" else policy)
        return json.loads((folder / "evaluation.json").read_text())["summary"][key]["mean"]

    return mean


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_shipped_paper_model_block(tmp_path):
    """As written (the paper preset: the checkpoint is made for it), and what the README says of it:
    ahead of greedy and lawnmower on coverage and of lawnmower on survivors, on the same seeds."""
    mean = fly_shipped_block(tmp_path, "dreus evaluate --checkpoint deploy/models/paper-recipe.pt")
    for baseline in ("greedy", "lawnmower"):
        assert mean("dqn", "coverage_pct") > mean(baseline, "coverage_pct"), baseline
    assert mean("dqn", "survivors_found_pct") > mean("lawnmower", "survivors_found_pct")


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_shipped_looks_model_block(tmp_path):
    """As written: the look-map swarm with the traffic shield ahead of greedy (given the shield and the
    same map) and lawnmower on coverage, and of lawnmower on survivors, on the same seeds."""
    mean = fly_shipped_block(tmp_path, "dreus evaluate --checkpoint deploy/models/paper-looks.pt")
    for baseline in ("greedy", "lawnmower"):
        assert mean("dqn", "coverage_pct") > mean(baseline, "coverage_pct"), baseline
    assert mean("dqn", "survivors_found_pct") > mean("lawnmower", "survivors_found_pct")


def test_experiment_synopsis():
    """The synopsis names options ``dreus experiment --help`` has, and the prose names every experiment."""
    from services.experiments.cli import EXPERIMENTS

    synopsis = block("dreus experiment NAME").text
    helptext = subprocess.run([str(BIN / "dreus"), "experiment", "--help"], capture_output=True, text=True).stdout
    for option in re.findall(r"--[a-z-]+", synopsis):
        assert option in helptext, option
    listed = block("dreus experiment calibrate").text
    assert {m for m in re.findall(r"dreus experiment (\w+)", listed)} == set(EXPERIMENTS)


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_experiment_blocks(shell):
    """Each experiment line, at its ``--quick`` scale (the report's own scale takes hours)."""
    for command in block("dreus experiment calibrate").commands:
        command = re.sub(r"--(uavs|episodes|seeds)( \d+)+", "", command)
        command = command.replace("--out docs/results/", "--quick --out runs/reports/")
        shell.run(command)
        name = command.split()[2]
        assert (shell.cwd / "runs" / "reports" / name / "report.md").exists(), name
