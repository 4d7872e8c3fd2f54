"""Fault profiles: a named schedule of faults (``deploy/faults/NAME.yaml``), validated before anything runs.

A profile is a list of faults, each with a kind, a start and a duration in seconds from the start of
the mission (``duration_s`` 0: an instant fault, such as a kill). ``--time-scale`` multiplies every
start and duration, so the shipped profiles (written for a small mission of a few minutes) also run
as the short schedules of the test suite.

Kinds:

- ``link``: the link shaper's rule (drop probability, delay +- jitter, stall, cut) on the keys
  matching ``pattern``, applied by every service whose role is in ``roles`` to what it publishes;
- ``proxy``: the TCP proxy between the ground station (database + aggregator) and the router:
  ``delay_ms`` +- ``jitter_ms``, ``blackhole`` (bytes swallowed) or ``cut`` (connections closed and
  refused);
- ``partition``: the ground station cut off from the swarm (a ``proxy`` cut);
- ``kill``: SIGKILL of ``share`` of the services whose names match ``targets`` (at least one,
  chosen by the seed); the launcher restarts them;
- ``router_restart``: SIGKILL of the router, which the launcher restarts on the same port;
- ``loss``: random packet loss with network namespaces + iptables (needs root; skipped, with the
  reason, where that is not available).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.common.config import ConfigError, check, from_mapping, preset_path, read_yaml, setting
from services.common.shaper import LinkRule

KINDS = ("link", "proxy", "partition", "kill", "router_restart", "loss")
REPO_ROOT = Path(__file__).resolve().parents[2]
PROFILE_DIR = REPO_ROOT / "deploy" / "faults"


@dataclass(frozen=True)
class Fault:
    kind: str = setting("link", choices=KINDS)
    start_s: float = setting(0.0, 0.0, 1e6)
    duration_s: float = setting(0.0, 0.0, 1e6, doc="0: an instant fault (kill, router restart)")
    label: str = ""
    # link
    roles: tuple = ("*",)
    pattern: str = "dreus/**"
    drop: float = setting(0.0, 0.0, 1.0)
    delay_ms: float = setting(0.0, 0.0, 600_000.0)
    jitter_ms: float = setting(0.0, 0.0, 600_000.0)
    stall: bool = False
    cut: bool = False
    # proxy
    blackhole: bool = False
    # kill
    targets: tuple = ()
    share: float = setting(1.0, 0.0, 1.0, doc="kill: the share of the matching services (at least one)")
    # loss
    loss: float = setting(0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        check(self)
        if self.kind == "link":
            try:
                LinkRule(self.pattern, self.drop, self.delay_ms, self.jitter_ms, self.stall, self.cut)
            except ValueError as err:
                raise ConfigError(f"link fault: {err}") from None
            if not self.roles or not all(isinstance(r, str) and r for r in self.roles):
                raise ConfigError(f"roles: a link fault needs roles (or '*'), got {self.roles!r}")
        if self.kind == "kill" and not self.targets:
            raise ConfigError("targets: a kill fault names the services to kill (e.g. 'uav *')")
        if self.kind in ("link", "proxy", "partition", "loss") and self.duration_s <= 0:
            raise ConfigError(f"duration_s: a {self.kind} fault lasts a while (> 0)")

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def describe(self) -> str:
        if self.label:
            return self.label
        what = {"link": f"{self.pattern}: drop {self.drop:.0%}, {self.delay_ms:g} +- {self.jitter_ms:g} ms"
                        f"{', stall' if self.stall else ''}{', cut' if self.cut else ''} ({', '.join(self.roles)})",
                "proxy": f"ground station link: {self.delay_ms:g} +- {self.jitter_ms:g} ms"
                         f"{', blackhole' if self.blackhole else ''}{', cut' if self.cut else ''}",
                "partition": "ground station (db + aggregator) cut off",
                "kill": f"SIGKILL {self.share:.0%} of {', '.join(self.targets)}",
                "router_restart": "router SIGKILLed and restarted",
                "loss": f"{self.loss:.0%} packet loss (netns + iptables)"}
        return what[self.kind]


@dataclass(frozen=True)
class Profile:
    name: str
    faults: tuple = field(default_factory=tuple)
    description: str = ""

    def scaled(self, k: float) -> Profile:
        """Every start and duration times ``k`` (> 0)."""
        if not k > 0:
            raise ConfigError(f"time-scale: must be > 0, got {k!r}")
        return dataclasses.replace(self, faults=tuple(
            dataclasses.replace(f, start_s=f.start_s * k, duration_s=f.duration_s * k) for f in self.faults))

    @property
    def end_s(self) -> float:
        return max((f.end_s for f in self.faults), default=0.0)


NO_FAULTS = Profile("none", (), "the fault-free run")


def profile_path(name_or_path: str) -> Path:
    return preset_path(name_or_path, PROFILE_DIR, "profile")


def load_profile(name_or_path: str) -> Profile:
    """A profile by name (``lossy-radio``) or path; ConfigError naming the file and the fault when bad."""
    path = profile_path(name_or_path)
    data = read_yaml(path)
    faults = data.get("faults")
    if not isinstance(faults, list) or not faults:
        raise ConfigError(f"{path}: 'faults' must be a non-empty list")
    unknown = set(data) - {"name", "description", "faults"}
    if unknown:
        raise ConfigError(f"{path}: unknown keys {', '.join(sorted(unknown))}")
    parsed = []
    for i, raw in enumerate(faults):
        if not isinstance(raw, dict):
            raise ConfigError(f"{path}: fault {i + 1} is not a mapping")
        raw = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
        parsed.append(from_mapping(Fault, _fault_data(raw), source=f"{path} fault {i + 1}"))
    return Profile(str(data.get("name", path.stem)), tuple(parsed), str(data.get("description", "")))


def _fault_data(raw: dict[str, Any]) -> dict[str, Any]:
    if isinstance(raw.get("roles"), str):
        raw["roles"] = (raw["roles"],)
    if isinstance(raw.get("targets"), str):
        raw["targets"] = (raw["targets"],)
    return raw
