"""Generate the committed protobuf Python code in ``services/common/pb/`` from ``proto/``.

The generated code is committed so that services run without protoc; this module is the one way to
write it, and ``--check`` (run by the tests) fails when a ``.proto`` changed without regenerating.

protoc writes cross-file imports as absolute ``from dreus.v1 import world_pb2``, which only works when
the output folder is itself on ``sys.path``. We mount the code under ``services.common.pb`` instead,
so every generated import of a module of ours is rewritten to a relative one (``from . import
world_pb2``), and the module name protoc bakes into the classes (their ``__module__``, which pickle
uses) is replaced by ``__name__``. A generated import that is not rewritten fails loudly.

Usage::

    python -m services.common.protogen            # regenerate services/common/pb/
    python -m services.common.protogen --check    # exit 1 naming stale files, write nothing
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from importlib import resources
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PROTO_DIR = REPO / "proto"
PB_DIR = Path(__file__).resolve().parent / "pb"
REGENERATE = "python -m services.common.protogen"

_INIT_DOC = f'"""Generated protobuf code: do not edit. `{REGENERATE}` writes it from proto/."""\n'
_FROM_IMPORT = re.compile(r"^from ((?:\w+\.)*\w+) import (\w+_pb2)\b", re.MULTILINE)
_PLAIN_IMPORT = re.compile(r"^import ((?:\w+\.)*\w+_pb2)\b", re.MULTILINE)
_MODULE_NAME = re.compile(r"(BuildTopDescriptorsAndMessages\(DESCRIPTOR, )'[\w.]+'")


class ProtogenError(RuntimeError):
    """protoc failed, or produced code this module does not know how to make import-correct."""


def _relative(from_package: list[str], to_package: list[str]) -> str:
    """The relative module spec (``.``, ``..x``) that reaches ``to_package`` from ``from_package``."""
    common = 0
    while common < min(len(from_package), len(to_package)) and from_package[common] == to_package[common]:
        common += 1
    return "." * (len(from_package) - common + 1) + ".".join(to_package[common:])


def _fix_imports(text: str, package: list[str], ours: set[str]) -> str:
    """Rewrite protoc's absolute imports of our own modules to relative ones (see the module doc)."""

    def repl(m: re.Match[str]) -> str:
        target = m.group(1).split(".")
        if target[0] not in ours:
            return m.group(0)
        return f"from {_relative(package, target)} import {m.group(2)}"

    text = _FROM_IMPORT.sub(repl, text)
    for m in _PLAIN_IMPORT.finditer(text):
        if m.group(1).split(".")[0] in ours:
            raise ProtogenError(f"cannot rewrite generated import {m.group(0)!r}")
    return _MODULE_NAME.sub(r"\1__name__", text)


def generate(out_dir: Path, proto_dir: Path = PROTO_DIR) -> list[Path]:
    """Compile every ``.proto`` under ``proto_dir`` into ``out_dir`` (a package tree with ``__init__.py``).

    Returns the written files, relative to ``out_dir``. ``out_dir`` should be empty: files of removed
    protos are not deleted here (``write`` does that for the committed folder).
    """
    out_dir, proto_dir = Path(out_dir), Path(proto_dir)
    protos = sorted(p.relative_to(proto_dir).as_posix() for p in proto_dir.rglob("*.proto"))
    if not protos:
        raise ProtogenError(f"no .proto files under {proto_dir}")
    out_dir.mkdir(parents=True, exist_ok=True)
    well_known = resources.files("grpc_tools") / "_proto"
    cmd = [sys.executable, "-m", "grpc_tools.protoc", f"-I{proto_dir}", f"-I{well_known}",
           f"--python_out={out_dir}", f"--pyi_out={out_dir}", *protos]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=proto_dir)
    if done.returncode != 0:
        raise ProtogenError(f"protoc failed:\n{done.stderr.strip()}")

    ours = {Path(p).parts[0] for p in protos if len(Path(p).parts) > 1}
    written: list[Path] = []
    for path in sorted([*out_dir.rglob("*_pb2.py"), *out_dir.rglob("*_pb2.pyi")]):
        rel = path.relative_to(out_dir)
        path.write_text(_fix_imports(path.read_text(), list(rel.parent.parts), ours))
        written.append(rel)
    packages = {Path()} | {parent for rel in written for parent in rel.parents}
    for package in sorted(packages):
        init = out_dir / package / "__init__.py"
        init.write_text(_INIT_DOC)
        written.append(init.relative_to(out_dir))
    return sorted(written)


def _tree(root: Path) -> dict[Path, bytes]:
    """The generated-looking files under ``root`` (sources and stubs, no caches)."""
    if not root.is_dir():
        return {}
    return {p.relative_to(root): p.read_bytes() for p in root.rglob("*")
            if p.is_file() and p.suffix in (".py", ".pyi") and "__pycache__" not in p.parts}


def check(pb_dir: Path = PB_DIR, proto_dir: Path = PROTO_DIR) -> list[str]:
    """Regenerate into a temp folder and list how ``pb_dir`` differs: ``stale``/``missing``/``extra``."""
    with tempfile.TemporaryDirectory(prefix="dreus-protogen-") as tmp:
        generate(Path(tmp), proto_dir)
        fresh = _tree(Path(tmp))
    committed = _tree(Path(pb_dir))
    problems = []
    for rel in sorted(fresh.keys() | committed.keys()):
        if rel not in committed:
            problems.append(f"missing: {rel.as_posix()}")
        elif rel not in fresh:
            problems.append(f"extra: {rel.as_posix()}")
        elif fresh[rel] != committed[rel]:
            problems.append(f"stale: {rel.as_posix()}")
    return problems


def write(pb_dir: Path = PB_DIR, proto_dir: Path = PROTO_DIR) -> list[str]:
    """Make ``pb_dir`` equal to a fresh generation (write changed files, delete extra ones)."""
    pb_dir = Path(pb_dir)
    with tempfile.TemporaryDirectory(prefix="dreus-protogen-") as tmp:
        generate(Path(tmp), proto_dir)
        fresh = _tree(Path(tmp))
    committed = _tree(pb_dir)
    changes = []
    for rel, data in sorted(fresh.items()):
        if committed.get(rel) != data:
            (pb_dir / rel).parent.mkdir(parents=True, exist_ok=True)
            (pb_dir / rel).write_bytes(data)
            changes.append(f"wrote: {rel.as_posix()}")
    for rel in sorted(committed.keys() - fresh.keys()):
        (pb_dir / rel).unlink()
        changes.append(f"removed: {rel.as_posix()}")
    for cache in pb_dir.rglob("__pycache__"):
        if not (cache.parent / "__init__.py").exists():
            shutil.rmtree(cache)
    for folder in sorted((p for p in pb_dir.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
        if not any(folder.iterdir()):
            folder.rmdir()
    return changes


def main(argv: list[str] | None = None) -> int:
    """CLI entry: regenerate, or with ``--check`` report drift and exit 1 (for tests and CI)."""
    parser = argparse.ArgumentParser(prog=REGENERATE, description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if the code is stale")
    parser.add_argument("--proto-dir", type=Path, default=PROTO_DIR, help="schemas to compile")
    parser.add_argument("--out", type=Path, default=PB_DIR, help="generated code folder")
    args = parser.parse_args(argv)
    try:
        if args.check:
            problems = check(args.out, args.proto_dir)
            for line in problems:
                print(line, file=sys.stderr)
            if problems:
                print(f"generated protobuf code is out of date: run `{REGENERATE}`", file=sys.stderr)
                return 1
            return 0
        for line in write(args.out, args.proto_dir):
            print(line)
    except ProtogenError as err:
        print(f"protogen: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
