"""``dreus up`` stopped by SIGTERM (what kill, systemd and docker stop send) stops every process it started."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

PY = [sys.executable, "-m", "services.cli"]


def _children() -> dict[int, int]:
    """pid -> parent pid of every process now."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                out[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    return out


def _descendants(root: int) -> set[int]:
    parents = _children()
    found, frontier = set(), {root}
    while frontier:
        frontier = {pid for pid, ppid in parents.items() if ppid in frontier} - found
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_sigterm_mid_mission_stops_every_process_and_exits_143(tmp_path):
    launcher = subprocess.Popen([*PY, "up", "--scenario", "tiny", "--episodes", "1000", "--per-process", "2",
                                 "--perception", "sim", "--out", str(tmp_path / "up")],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in launcher.stdout:  # readiness: the first episode's line (every service is up by then)
            if "episode 1/1000" in line:
                break
        else:
            raise AssertionError(f"dreus up ended before its first episode (exit {launcher.wait()})")
        started = _descendants(launcher.pid)
        assert len(started) >= 4  # router, database, aggregator, UAV processes, env (and spares)
        launcher.send_signal(signal.SIGTERM)
        assert launcher.wait(timeout=120) == 143
        left = [pid for pid in started if _alive(pid)]
        deadline = time.monotonic() + 30
        while left and time.monotonic() < deadline:  # a process may still be exiting after its parent
            time.sleep(0.05)
            left = [pid for pid in left if _alive(pid)]
        assert not left, f"still running after dreus up stopped: {left}"
    finally:
        if launcher.poll() is None:
            launcher.kill()
