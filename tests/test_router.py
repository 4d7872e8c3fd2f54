"""The router process stops on SIGTERM whichever of its threads the kernel hands the signal to."""

import ctypes
import json
import os
import platform
import signal
import subprocess
import sys

import pytest

TGKILL = {"x86_64": 234, "aarch64": 131}.get(platform.machine())  # the syscall number of tgkill(2)


@pytest.mark.skipif(TGKILL is None or not sys.platform.startswith("linux"), reason="needs Linux tgkill(2)")
def test_a_sigterm_delivered_to_a_zenoh_runtime_thread_still_stops_the_router():
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", "tcp/127.0.0.1:0"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        json.loads(proc.stdout.readline())  # up: Zenoh's runtime threads exist
        runtime = sorted(int(t) for t in os.listdir(f"/proc/{proc.pid}/task") if int(t) != proc.pid)
        assert runtime, "the router runs no thread besides its main one"
        libc = ctypes.CDLL(None, use_errno=True)
        assert libc.syscall(TGKILL, proc.pid, runtime[-1], signal.SIGTERM) == 0, ctypes.get_errno()
        assert proc.wait(timeout=30) == 0  # an untimed wait in the main thread never woke: hung for good
    finally:
        proc.kill()
        proc.wait()
