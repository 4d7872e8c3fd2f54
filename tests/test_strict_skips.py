"""A test that would skip for want of a tool fails instead where the run says the machine has it
(``conftest.skip_unless_required`` and ``DREUS_REQUIRE``, set by ``.ci/run``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent

PROBE = '''
from conftest import skip_unless_required

def test_needs_a_tool():
    skip_unless_required("sometool", "sometool is not installed here")
'''


def run(tmp_path: Path, require: str) -> subprocess.CompletedProcess:
    (tmp_path / "test_probe.py").write_text(PROBE)
    env = {**os.environ, "DREUS_REQUIRE": require, "PYTHONPATH": str(TESTS)}
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", "-p", "no:randomly",
                           str(tmp_path / "test_probe.py")], capture_output=True, text=True, env=env, cwd=tmp_path,
                          timeout=300)


def test_it_skips_with_the_reason_where_nothing_says_the_tool_is_there(tmp_path):
    out = run(tmp_path, "postgresql chromium")
    assert out.returncode == 0 and "1 skipped" in out.stdout and "sometool is not installed here" in out.stdout


def test_it_fails_where_the_run_says_the_machine_has_the_tool(tmp_path):
    out = run(tmp_path, "postgresql sometool")
    assert out.returncode == 1 and "1 failed" in out.stdout
    assert "DREUS_REQUIRE says this machine has sometool" in out.stdout
