"""The locks are generated, not edited: `make locks` (deploy/locks/compile.py) writes them from pyproject.toml and
deploy/locks/*.in with pip-compile, each with a stamp (the digest of those inputs and of the lock's own text);
`make lint` runs `compile.py --check`, offline, which fails with one line saying to run `make locks` when an input
changed without a recompile or a lock was edited by hand. Shown here on a temporary copy, never the real files."""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LOCKS = ("requirements.lock", "requirements-nodeps.lock", "requirements-mutation.lock")


def _compile_module():
    spec = importlib.util.spec_from_file_location("locks_compile", ROOT / "deploy" / "locks" / "compile.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def copy(tmp_path: Path) -> Path:
    """The generator's inputs and outputs, copied: compile.py checks the tree it lies in."""
    for name in ("pyproject.toml", *LOCKS):
        shutil.copy(ROOT / name, tmp_path / name)
    shutil.copytree(ROOT / "deploy" / "locks", tmp_path / "deploy" / "locks",
                    ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def check(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(root / "deploy" / "locks" / "compile.py"), "--check"],
                          capture_output=True, text=True, timeout=60)


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{old!r} not in {path.name}"
    path.write_text(text.replace(old, new, 1))


def test_the_committed_locks_are_what_their_inputs_generate():
    assert _compile_module().check(ROOT) == [], "run `make locks`"


def test_a_copy_passes_the_check_unchanged(copy):
    result = check(copy)
    assert result.returncode == 0, result.stderr


def _fails(result: subprocess.CompletedProcess, *why: str) -> None:
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].endswith("run `make locks`"), result.stderr
    for w in why:
        assert w in lines[0], result.stderr


def test_a_pin_edited_by_hand_fails(copy):
    edit(copy / "requirements.lock", "\nnumpy==2.4.6\n", "\nnumpy==2.4.7\n")
    _fails(check(copy), "requirements.lock (edited by hand)")


def test_a_pin_added_by_hand_below_dev_fails(copy):
    edit(copy / "requirements.lock", "\n# dev\n", "\n# dev\nleftpad==1.0\n")
    _fails(check(copy), "requirements.lock (edited by hand)")


def test_a_hand_edit_of_the_nodeps_or_mutation_lock_fails(copy):
    edit(copy / "requirements-nodeps.lock", "\nfer==25.10.3\n", "\nfer==25.10.4\n")
    edit(copy / "requirements-mutation.lock", "\nmutmut==", "\n# a note\nmutmut==")
    _fails(check(copy), "requirements-nodeps.lock (edited by hand)", "requirements-mutation.lock (edited by hand)")


def test_a_dependency_declared_without_make_locks_fails(copy):
    edit(copy / "pyproject.toml", '    "numpy>=2.2",\n', '    "numpy>=2.2",\n    "tqdm>=4",\n')
    _fails(check(copy), *(f"{name} (pyproject.toml or deploy/locks/ changed since)" for name in LOCKS))


def test_an_extra_or_an_input_file_changed_without_make_locks_fails(copy):
    edit(copy / "pyproject.toml", '"psycopg[binary]>=3.3"', '"psycopg[binary]>=3.4"')
    _fails(check(copy), "requirements.lock (pyproject.toml or deploy/locks/ changed since)")
    shutil.copy(ROOT / "pyproject.toml", copy / "pyproject.toml")
    assert check(copy).returncode == 0
    edit(copy / "deploy" / "locks" / "dev.in", "\nschemathesis\n", "\nschemathesis\nhypothesis\n")
    _fails(check(copy), "requirements.lock (pyproject.toml or deploy/locks/ changed since)")


def test_a_pyproject_change_outside_the_dependencies_needs_no_recompile(copy):
    edit(copy / "pyproject.toml", "line-length = 120", "line-length = 119")
    assert check(copy).returncode == 0


def test_a_lock_without_its_stamp_fails(copy):
    path = copy / "requirements-mutation.lock"
    path.write_text("".join(ln for ln in path.read_text().splitlines(keepends=True) if "make locks" not in ln))
    _fails(check(copy), "requirements-mutation.lock (no stamp)")


def test_the_nodeps_lock_is_the_perception_extra_as_declared():
    """The one lock made without a resolver: reproduced here offline, byte for byte."""
    module = _compile_module()
    assert (ROOT / "requirements-nodeps.lock").read_text() == module.nodeps_text(ROOT, module.inputs_digest(ROOT))


def test_the_lock_layout_the_image_and_make_install_read():
    """One `# dev` line (deploy/Dockerfile installs what is above it), plain `name==version` pin lines (its
    `grep -E '^torch=='`), annotations only as indented comments."""
    text = (ROOT / "requirements.lock").read_text()
    assert text.count("\n# dev\n") == 1
    for line in text.splitlines():
        assert line.startswith(("#", "    #")) or " " not in line and line.count("==") == 1, line
