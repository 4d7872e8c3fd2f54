"""A warm spare: a process that has paid a service's imports and waits to become that service.

Restarting a UAV process cold costs its imports (torch, Zenoh, numpy: seconds on a loaded 2-core
machine) before it can declare itself on the bus again. ``dreus up`` therefore keeps one spare per
kind of service it restarts often: a ``python -m services.spare MODULE...`` that imports those
modules (and runs each one's ``warm_up()``, if it has one: the first use's lazy set-up), says
``ready`` on stdout and blocks on stdin. When a service dies, the launcher writes the
dead service's command line there; the spare points its stderr at the service's log and runs the
command exactly as ``python -m services.cli ARGS`` would (same parser, same signal handling, same
exit), and the launcher starts the next spare while the restarted service already flies.

The trade-off: one idle process per kind (a UAV process with torch imported holds a few hundred MB)
for a restart that skips the imports. An idle spare opens no session and holds no file; EOF on its
stdin (the launcher closing) ends it with exit code 0.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

READY = "ready"


class Spare:
    """The launcher's end of a spare: start it, see it ready, hand it a command line."""

    def __init__(self, modules: tuple[str, ...], log: Path | None = None) -> None:
        err = open(log, "ab") if log else subprocess.DEVNULL  # noqa: SIM115 - lives with the process
        self.modules = modules
        self.proc = subprocess.Popen([sys.executable, "-m", "services.spare", *modules], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=err, text=True)
        self._ready = threading.Event()
        self.sink: Callable[[str], None] | None = None  # the service's stdout lines, once it is one
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            if self._ready.is_set():
                if self.sink is not None:
                    self.sink(line)
            elif line.strip() == READY:
                self._ready.set()

    def ready(self) -> bool:
        return self._ready.is_set() and self.proc.poll() is None

    def wait_ready(self, timeout_s: float) -> bool:
        self._ready.wait(timeout_s)
        return self.ready()

    def become(self, cli_args: list[str], log: Path | None, on_line: Callable[[str], None] | None
               ) -> subprocess.Popen:
        """Run ``dreus CLI_ARGS`` in the spare; returns its process, which is now that service's."""
        self.sink = on_line
        self.proc.stdin.write(json.dumps({"args": cli_args, "log": str(log) if log else "",
                                          "stdout": on_line is not None}) + "\n")
        self.proc.stdin.close()
        return self.proc

    def close(self, timeout_s: float = 5.0) -> None:
        """End an idle spare (EOF on its stdin), or kill one that does not go."""
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
                self.proc.wait(timeout_s)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


class SparePool:
    """One warm spare per kind of service (the modules it preloads), replaced as soon as it is taken."""

    def __init__(self, log: Path | None = None) -> None:
        self.log = log
        self._spares: dict[tuple[str, ...], Spare] = {}
        self.used = 0  # restarts a spare served

    def prime(self, modules: tuple[str, ...]) -> None:
        if modules and modules not in self._spares:
            self._spares[modules] = Spare(modules, self.log)

    def take(self, modules: tuple[str, ...]) -> Spare | None:
        """The ready spare for ``modules`` (None: none is ready yet, start cold); a new one is started."""
        spare = self._spares.pop(modules, None)
        self.prime(modules)
        if spare is not None and not spare.ready():
            spare.close()
            return None
        self.used += spare is not None
        return spare

    def wait_ready(self, timeout_s: float) -> bool:
        """Every spare started is ready (False after ``timeout_s``: those not ready are started cold)."""
        end = time.monotonic() + timeout_s
        return all(s.wait_ready(max(0.0, end - time.monotonic())) for s in self._spares.values())

    def close(self) -> None:
        for spare in self._spares.values():
            spare.close()
        self._spares.clear()


def main() -> int:
    for name in sys.argv[1:]:
        module = importlib.import_module(name)
        if hasattr(module, "warm_up"):  # the set-up a first use pays (e.g. torch's), paid here
            module.warm_up()
    print(READY, flush=True)
    line = sys.stdin.readline()
    if not line.strip():
        return 0  # the launcher closed us unused
    job = json.loads(line)
    null = os.open(os.devnull, os.O_RDWR)
    os.dup2(null, 0)
    if job["log"]:
        os.dup2(os.open(job["log"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644), 2)
    if not job["stdout"]:
        os.dup2(null, 1)
    from services import cli

    sys.argv = ["dreus", *job["args"]]
    return cli.main()  # as `python -m services.cli ARGS` does, os._exit of a bus service included


if __name__ == "__main__":
    sys.exit(main())
