"""What the benchmarks share: the machine's description, the log, the results' files, the peers' venvs.

A benchmark measures DREUS beside a peer (another project's code, in its own throwaway venv, so its
pins never meet ours) in the same run, because absolute speeds on these machines vary 2-3x from day
to day: the figure that matters is the ratio. Each bench writes a JSON and a PNG side by side.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console

log = Console(stderr=True, log_path=False)


def shared_dir() -> Path:
    return Path(os.environ.get("DREUS_SHARED") or Path(__file__).resolve().parents[2] / "shared")


def vm_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return 0


def run_peer(venv: Path, pins: list[str], probe: str, script: Path, args: list[str], timeout: float,
             env: dict | None = None) -> dict:
    """Run a peer's benchmark script in a throwaway venv, created and installed on first use.

    ``probe`` is the import that proves the venv is ready. Never raises: the peer is optional, so a
    failed install or run is recorded under ``error`` and the bench carries on.
    """
    python = venv / "bin" / "python"
    env = {**os.environ, **(env or {})}
    ready = lambda: python.exists() and subprocess.run(  # noqa: E731
        [str(python), "-c", f"import {probe}"], capture_output=True, timeout=300, env=env).returncode == 0
    result: dict = {"packages": pins, "venv": str(venv)}
    try:
        if ready():
            result["install"] = "reused"
        else:
            log.log(f"installing {' '.join(pins)} into {venv} (first run only; can take minutes)")
            t0 = time.perf_counter()
            if not python.exists():
                subprocess.run(["python3", "-m", "venv", str(venv)], check=True, capture_output=True, text=True,
                               timeout=300)
            pip = subprocess.run([str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", *pins],
                                 capture_output=True, text=True, timeout=1800)
            if pip.returncode != 0 or not ready():
                return {**result, "error": f"pip install failed: {(pip.stderr or pip.stdout)[-3000:]}"}
            result["install"] = f"installed in {time.perf_counter() - t0:.0f} s"
        cmd = [str(python), str(script), *args]
        log.log(f"running the peer: {' '.join(cmd[1:])}")
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
        lines = [ln for ln in run.stdout.splitlines() if ln.strip().startswith("{")]
        if run.returncode != 0 or not lines:
            return {**result, "error": f"peer script failed (rc {run.returncode}): {run.stderr[-3000:]}"}
        return {**result, "script": str(script), "result": json.loads(lines[-1])}
    except Exception as exc:  # the peer is optional: record why and carry on
        return {**result, "error": f"{type(exc).__name__}: {exc}"}


def machine() -> dict:
    cpuinfo = Path("/proc/cpuinfo")
    model = next((ln.split(":", 1)[1].strip() for ln in cpuinfo.read_text().splitlines()
                  if ln.startswith("model name")), platform.processor()) if cpuinfo.exists() else ""
    return {"cpu_count": os.cpu_count(), "cpu_model": model, "platform": platform.platform(),
            "python": platform.python_version(), "numpy": np.__version__}


def finish(report: dict, out: Path, png_name: str, plot_fn, table_fn, t_start: float) -> int:
    """Write a bench's JSON and PNG side by side and print its summary table (shared by the benches)."""
    report["bench_seconds"] = time.perf_counter() - t_start
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    png = out.with_name(png_name)
    plot_fn(report, png)
    Console(width=None if sys.stdout.isatty() else 120).print(table_fn(report))
    log.log(f"wrote {out} and {png} in {report['bench_seconds']:.0f} s")
    return 0
