"""Validated configuration dataclasses, loaded from YAML files.

Every config in DREUS is a frozen dataclass whose fields carry their allowed range in the field
metadata. Validation happens in one place, ``check``, so that a bad value anywhere (a scenario
file, a CLI override, a service's environment) produces the same one-line message that names the
field and what it accepts. The CLI turns a :class:`ConfigError` into exit code 2.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is missing, unknown or out of range. The message names the field."""


def setting(default: Any, lo: float | None = None, hi: float | None = None, *,
            choices: tuple[Any, ...] | None = None, doc: str = "") -> Any:
    """A config field: its default, the closed range ``[lo, hi]`` or the ``choices`` a value must lie in,
    and the ``doc`` its command-line option shows (``add_field_option``)."""
    return dataclasses.field(default=default, metadata={"lo": lo, "hi": hi, "choices": choices, "doc": doc})


def _type_ok(value: Any, typ: type) -> bool:
    if typ is bool:
        return isinstance(value, bool)
    if typ is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if typ is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, typ)


def check(obj: Any) -> None:
    """Validate every field of a dataclass instance against its type and metadata range."""
    hints = {f.name: f.type for f in dataclasses.fields(obj)}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        typ = {"int": int, "float": float, "str": str, "bool": bool}.get(str(hints[f.name]))
        if typ is not None and not _type_ok(value, typ):
            raise ConfigError(f"{f.name}: expected {typ.__name__}, got {value!r}")
        if typ is float and not math.isfinite(float(value)):
            raise ConfigError(f"{f.name}: must be a finite number, got {value!r}")
        choices = f.metadata.get("choices")
        if choices is not None and value not in choices:
            raise ConfigError(f"{f.name}: {value!r} is not one of {', '.join(map(str, choices))}")
        lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
        if lo is not None and value < lo or hi is not None and value > hi:
            raise ConfigError(f"{f.name}: {value!r} is out of range [{lo}, {hi}]")


def from_mapping(cls: type[T], data: Mapping[str, Any], *, source: str = "config") -> T:
    """Build ``cls`` from a mapping, refusing unknown keys (a typo must not be silently ignored)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown field in {source} (known: {', '.join(sorted(names))})")
    kwargs = dict(data)
    for f in dataclasses.fields(cls):  # YAML has no tuples: accept lists for tuple fields
        if f.name in kwargs and isinstance(kwargs[f.name], list):
            kwargs[f.name] = tuple(kwargs[f.name])
    try:
        return cls(**kwargs)
    except TypeError as exc:  # pragma: no cover - dataclass signature errors
        raise ConfigError(f"{source}: {exc}") from None


def read_yaml(path: Path) -> dict[str, Any]:
    """Read a YAML mapping, with a one-line error for a missing or malformed file."""
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}:{where} is not valid YAML") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of field: value")
    return data


def parse_override(text: str) -> tuple[str, Any]:
    """Parse a ``field=value`` CLI override; the value is read as YAML (so 3, 0.5, true, [1, 2])."""
    if "=" not in text:
        raise ConfigError(f"{text}: an override must look like field=value")
    key, raw = text.split("=", 1)
    try:
        return key.strip(), yaml.safe_load(raw)
    except yaml.YAMLError:
        raise ConfigError(f"{key}: cannot parse value {raw!r}") from None


def positive_int(text: str) -> int:
    """An argparse ``type`` for counts: an integer of at least 1, else a one-line usage error."""
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be at least 1")
    return value


def non_negative_float(text: str) -> float:
    """An argparse ``type`` for margins and weights: a finite number of at least 0, else a usage error."""
    import argparse
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"{value} must be a finite number of at least 0")
    return value


def preset_path(name_or_path: str, folder: Path, what: str) -> Path:
    """A preset by name (``folder/NAME.yaml``) or a path to a YAML file; ConfigError naming ``what`` and the known
    presets when the name is unknown. Scenarios and fault profiles are both found this way."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        return path
    candidate = folder / f"{name_or_path}.yaml"
    if not candidate.exists():
        known = sorted(p.stem for p in folder.glob("*.yaml"))
        raise ConfigError(f"{what}: unknown preset {name_or_path!r} (known: {', '.join(known)})")
    return candidate


def _bound(value: float) -> str:
    """A range bound as people write it: 4294967295 rather than 4.29497e+09."""
    return f"{int(value):,}" if float(value).is_integer() else f"{value:g}"


def add_field_option(parser: Any, cls: type, name: str, flag: str | None = None, help: str = "",
                     **kwargs: Any) -> None:
    """``parser.add_argument`` for field ``name`` of dataclass ``cls``: the flag (``--name`` with
    dashes), type, default, range and help all come from the field, so the command line never
    re-declares a default the config already holds; ``help`` goes before the field's doc."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
    if isinstance(default, bool) and default:
        raise ValueError(f"{cls.__name__}.{name}: a flag cannot switch a default of True off; add a --no- flag")
    meta = f.metadata or {}
    doc = meta.get("doc") or ""
    text = f"{help} ({doc})" if help and doc else help or doc
    if meta.get("lo") is not None:
        text += f" [{_bound(meta['lo'])}, {_bound(meta['hi'])}]"
    if not (default is None or default is False or default == ""):  # no value, an off switch or no path: say nothing
        text = f"{text} (default {default})".strip()
    opts: dict[str, Any] = {"default": default, "help": text, "dest": name}
    if isinstance(default, bool):
        opts["action"] = "store_true"
    elif meta.get("choices"):
        opts.update(choices=meta["choices"])
    else:
        opts.update(type=type(default))
    opts.update(kwargs)
    action = parser.add_argument(flag or "--" + name.replace("_", "-"), **opts)
    action.config_field = (cls, name)  # what tests/test_cli.py checks every option against
    parser.config_classes = {*getattr(parser, "config_classes", ()), cls}


def config_from_args(cls: type, args: Any, **values: Any) -> Any:
    """An instance of ``cls`` from parsed options named as its fields (those ``add_field_option``
    made; fields without an option keep their defaults), plus ``values``; the config checks them."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}
    return cls(**{**given, **values})
