"""The locks are current with pyproject.toml and with what is installed.

pyproject.toml declares what `pip install .` needs (core, and the extras perception, onnx, postgres, rl, dev);
requirements.lock and requirements-nodeps.lock pin the exact versions `make install` and deploy/Dockerfile
install. Checked here: every declared requirement is pinned at a version it allows; every pin is what the
venv has; every runtime pin (above the lock's `# dev` line) is needed by a declared runtime requirement,
directly or through the installed packages' own requirements, and everything they need is pinned (no stale
pin, no unpinned dependency; of a --no-deps package only the pinned requirements count). `deptry` (make lint)
checks the other side: imports against declarations.
"""

from __future__ import annotations

import tomllib
from importlib.metadata import PackageNotFoundError, distribution
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
RUNTIME_EXTRAS = ("perception", "onnx", "postgres")  # what the image installs beside the core
NO_DEPS = "requirements-nodeps.lock"  # installed with --no-deps: their own requirements are not followed


def pins(name: str, runtime_only: bool = False) -> dict[str, str]:
    text = (ROOT / name).read_text()
    if runtime_only:
        text = text.split("\n# dev\n")[0]
    out = {}
    for line in text.splitlines():
        if "==" in line and not line.startswith("#"):
            pkg, _, version = line.partition("==")
            out[canonicalize_name(pkg.split("[")[0])] = version.strip()
    return out


def project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def declared(extras: tuple[str, ...] | None = None) -> list[Requirement]:
    spec = project()
    groups = spec["optional-dependencies"]
    names = tuple(groups) if extras is None else extras
    return [Requirement(r) for r in spec["dependencies"]] + [Requirement(r) for g in names for r in groups[g]]


def test_every_declared_requirement_is_pinned_at_a_version_it_allows():
    locked = {**pins("requirements.lock"), **pins(NO_DEPS)}
    for req in declared():
        name = canonicalize_name(req.name)
        assert name in locked, f"{req} is declared in pyproject.toml but pinned in no lock"
        assert req.specifier.contains(locked[name], prereleases=True), f"{req} does not allow the pin {locked[name]}"


def test_every_pin_is_what_the_venv_has():
    for lock in ("requirements.lock", NO_DEPS):
        for name, version in pins(lock).items():
            try:
                have = distribution(name).version
            except PackageNotFoundError:
                raise AssertionError(f"{name}=={version} ({lock}) is not installed: make install") from None
            assert have.split("+")[0] == version, f"{name}: {lock} pins {version}, the venv has {have}"


def _needs(name: str, extras: set[str], env: dict) -> list[tuple[str, set[str]]]:
    out = []
    for text in distribution(name).requires or ():
        req = Requirement(text)
        if req.marker is None or any(req.marker.evaluate({**env, "extra": e}) for e in extras or {""}):
            out.append((canonicalize_name(req.name), set(req.extras)))
    return out


def test_runtime_pins_are_the_closure_of_the_runtime_declarations():
    env = default_environment()
    runtime = pins("requirements.lock", runtime_only=True)
    nodeps = set(pins(NO_DEPS))
    need: set[str] = set()
    todo = [(canonicalize_name(r.name), set(r.extras)) for r in declared(RUNTIME_EXTRAS)]
    while todo:
        name, extras = todo.pop()
        if name in need:
            continue
        need.add(name)
        # a --no-deps package's requirements are followed where pinned (its real needs); the rest are what
        # --no-deps is for (opencv-python, TensorFlow)
        todo.extend(n for n in _needs(name, extras, env) if name not in nodeps or n[0] in runtime)
    stale = set(runtime) - need
    assert not stale, f"pinned above `# dev` but needed by no runtime declaration: {sorted(stale)}"
    unpinned = need - set(runtime) - nodeps
    assert not unpinned, f"needed at run time but not pinned above `# dev` in requirements.lock: {sorted(unpinned)}"
