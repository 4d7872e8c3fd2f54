"""The floors of the code base: a lower layer never imports a higher one (issue 20, item 4).

``services/common`` is the floor every service stands on: it must load without any service's
package. A UAV process flies a model file and must not pay for (or break with) the trainer and
the experiments. Checked in a fresh interpreter, where ``sys.modules`` shows what an import pulled in.
"""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import services.common

ROOT = Path(__file__).resolve().parents[1]


def _loaded_after(imports: list[str]) -> list[str]:
    probe = ("import json, sys\n" + "".join(f"import {m}\n" for m in imports)
             + "print(json.dumps(sorted(m for m in sys.modules if m.startswith('services.'))))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=300,
                         cwd=ROOT)
    return json.loads(out.stdout)


def test_common_imports_nothing_above_it() -> None:
    modules = [f"services.common.{m.name}" for m in pkgutil.iter_modules(services.common.__path__)]
    assert len(modules) > 10
    above = [m for m in _loaded_after(modules) if not m.startswith("services.common")]
    assert above == [], f"services.common pulls in {above}"


def test_a_uav_process_loads_neither_the_trainer_nor_the_experiments() -> None:
    loaded = _loaded_after(["services.uav.service"])
    assert "services.uav.model_file" in loaded  # the probe saw the UAV's own imports
    assert [m for m in loaded if m.startswith(("services.train", "services.experiments"))] == []
