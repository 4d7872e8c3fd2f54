"""The warm spare (services/spare.py): a process that has paid its imports becomes the service it is told."""

from __future__ import annotations

import os
import subprocess
import sys

from services.spare import Spare, SparePool

TIMEOUT_S = 120.0  # readiness, not speed: the 2 cores are often busy


def test_a_spare_runs_the_command_as_dreus_would_with_its_imports_paid_first(tmp_path) -> None:
    spare = Spare(("services.env.config",), tmp_path / "spare.log")
    assert spare.wait_ready(TIMEOUT_S), (tmp_path / "spare.log").read_text()
    got: list[str] = []
    proc = spare.become(["scenario", "--scenario", "tiny"], tmp_path / "service.log", got.append)
    assert proc.wait(TIMEOUT_S) == 0
    cold = subprocess.run([sys.executable, "-m", "services.cli", "scenario", "--scenario", "tiny"],
                          capture_output=True, text=True, check=True, timeout=TIMEOUT_S).stdout
    proc.stdout.close()
    assert "".join(got) == cold and "uavs: 3" in cold


def test_bad_arguments_through_a_spare_exit_2_with_the_line_in_the_service_s_log(tmp_path) -> None:
    spare = Spare(("services.env.config",))
    assert spare.wait_ready(TIMEOUT_S)
    proc = spare.become(["scenario", "--scenario", "no-such-preset"], tmp_path / "service.log", None)
    assert proc.wait(TIMEOUT_S) == 2
    log = (tmp_path / "service.log").read_text()
    assert "unknown preset 'no-such-preset'" in log and len(log.strip().splitlines()) == 1


def test_an_idle_spare_ends_cleanly_when_the_launcher_closes_it() -> None:
    spare = Spare(("services.env.config",))
    assert spare.wait_ready(TIMEOUT_S)
    spare.close(timeout_s=TIMEOUT_S)
    assert spare.proc.returncode == 0


def test_the_pool_hands_out_only_ready_spares_and_replaces_each_one_taken(tmp_path) -> None:
    pool = SparePool(tmp_path / "spares.log")
    broken = ("services.no_such_module",)
    pool.prime(broken)
    first = pool._spares[broken]
    first.proc.wait(TIMEOUT_S)  # died on the import: never ready
    assert pool.take(broken) is None and pool.used == 0  # the caller starts cold
    assert "No module named 'services.no_such_module'" in (tmp_path / "spares.log").read_text()
    good = ("services.env.config",)
    pool.prime(good)
    assert pool._spares[good].wait_ready(TIMEOUT_S)
    taken = pool.take(good)
    assert taken is not None and taken.ready() and pool.used == 1
    assert pool._spares[good] is not taken  # the next one is already starting
    taken.close(TIMEOUT_S)
    pool.close()
    assert pool._spares == {}


def test_a_spare_runs_each_module_s_warm_up_before_it_says_ready(tmp_path, monkeypatch) -> None:
    (tmp_path / "warm_probe.py").write_text(
        "import os\ndef warm_up():\n    open(os.environ['WARM_PROBE_FILE'], 'w').write('warmed')\n")
    marker = tmp_path / "warmed.txt"
    monkeypatch.setenv("PYTHONPATH", f"{tmp_path}:{os.environ.get('PYTHONPATH', '')}")
    monkeypatch.setenv("WARM_PROBE_FILE", str(marker))
    spare = Spare(("warm_probe",))
    assert spare.wait_ready(TIMEOUT_S)
    assert marker.read_text() == "warmed"  # written before "ready" was read
    spare.close(TIMEOUT_S)

