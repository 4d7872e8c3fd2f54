"""The federated aggregator as a bus service (``dreus aggregator``): rounds of local models in, globals out.

Each UAV publishes ``LocalModel{round, uav_id, experience, tensors}`` on ``dreus/{m}/fl/local/{id}``
for the round it contributes to (1, 2, ...). A round is aggregated, as in Flower's server loop, once
``quorum`` UAVs have sent one (the latest per UAV wins), or ``deadline_s`` after its first model, with
whatever has arrived: a swarm in a collapsed network must not wait forever for a lost UAV. The result
goes out as ``GlobalModel`` on ``dreus/{m}/fl/global`` and is republished every ``republish_s``, so a
UAV that (re)joins adopts it without asking. A model for an already aggregated round is stale and
ignored. The round counter and the last global persist (written atomically *before* publishing, so
a global any UAV has seen survives a crash): a restarted aggregator resumes where it was.

Bus callbacks run on Zenoh's threads and only file models under a lock; aggregating (FedMA can take a
while), the liveliness query of ``quorum 0`` and publishing happen in the ``run`` loop's thread.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from services.aggregator.federated import AggregatorConfig, Model, fedavg, make_aggregator, n_layers, stack
from services.common import codec
from services.common.bus import Bus, BusConfig
from services.common.config import ConfigError, add_field_option, check, config_from_args, setting
from services.common.files import atomic_path
from services.common.logs import event, get_logger
from services.common.process import shutdown_event

STATE_FORMAT, STATE_VERSION = "dreus-aggregator", 1
POLL_S = 0.05  # deadlines and republishing are seconds apart: 50 ms is ample and costs nothing


@dataclass(frozen=True)
class AggregatorServiceConfig:
    aggregator: AggregatorConfig = field(default_factory=AggregatorConfig)
    quorum: int = setting(0, 0, 100_000, doc="local models per round; 0 = the UAVs alive at its start")
    deadline_s: float = setting(30.0, 0.0, 86_400.0, doc="aggregate what arrived this long after the first")
    republish_s: float = setting(5.0, 0.0, 86_400.0, doc="republish the latest global this often")
    state_path: str = setting("", doc="round counter + latest global (torch file); '' keeps it in memory")

    def __post_init__(self) -> None:
        check(self)
        if self.aggregator.name == "none":
            raise ConfigError("aggregator: 'none' needs no aggregator service")
        for name in ("deadline_s", "republish_s"):  # 0 would mean aggregating or publishing in a busy loop
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name}: {getattr(self, name)!r} must be > 0")


@dataclass
class _Round:
    first: float                                   # monotonic time of its first local model
    need: int | None                               # None: quorum 0, not yet resolved from liveliness
    models: dict[int, tuple[float, Model]] = field(default_factory=dict)  # uav id -> (experience, model)
    at: dict[int, Model] = field(default_factory=dict)  # FedSGD: uav id -> the network its gradient is at

    def full(self) -> bool:
        return self.need is not None and len(self.models) >= self.need


AT = "at:"  # prefix of the tensors of the network a FedSGD gradient was taken at


def _layout(model: Model) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    return {k: (tuple(v.shape), v.dtype) for k, v in model.items()}


def load_state(path: str) -> dict[str, Any]:
    """The persisted state, or a fresh one when there is no file; a foreign file is a ConfigError."""
    if not path or not os.path.exists(path):
        return {"round": 0, "model": None, "strategy": {}}
    try:
        obj = torch.load(path, weights_only=True)
    except Exception as exc:  # torch raises several types for a damaged file
        raise ConfigError(f"state_path: {path} is not readable ({type(exc).__name__})") from None
    if not isinstance(obj, dict) or obj.get("format") != STATE_FORMAT or obj.get("version") != STATE_VERSION:
        raise ConfigError(f"state_path: {path} is not an aggregator state of version {STATE_VERSION}")
    return obj


def save_state(path: str, obj: dict[str, Any]) -> None:
    """Temp file + ``os.replace``: a crash mid-write leaves the previous state intact."""
    with atomic_path(path) as tmp:
        torch.save({"format": STATE_FORMAT, "version": STATE_VERSION, **obj}, tmp)


class AggregatorService:
    """Collects local models per round, aggregates in ``run``'s thread, publishes and persists globals."""

    def __init__(self, cfg: AggregatorServiceConfig, log: logging.Logger | None = None, mission: str = "") -> None:
        """``mission``: the state file resumes only that mission's rounds; another mission's state (a
        folder reused for a new mission, whose swarm may not even have the same networks) is set aside."""
        self.cfg, self.mission = cfg, mission
        self.log = log or get_logger("aggregator.0")
        self.strategy = make_aggregator(cfg.aggregator)
        state = load_state(cfg.state_path)
        if mission and state.get("mission", mission) != mission:
            event(self.log, "state of another mission not resumed", level=logging.WARNING, path=cfg.state_path,
                  state_mission=state["mission"], mission=mission, state_round=int(state["round"]))
            state = load_state("")
        self.last_round: int = int(state["round"])  # the newest round closed (models for it are stale)
        self.global_round, self.global_model = self.last_round, state["model"]  # the newest published
        # a state written before strategies had state() kept FedSGD's generator at the top
        self.strategy.load_state(state.get("strategy") or {"generator": state.get("generator")})
        self._lock = threading.Lock()
        self._rounds: dict[int, _Round] = {}
        self._counts = {"rounds": 0, "received": 0, "stale": 0, "rejected": 0, "failed": 0}
        self._ref = None if self.global_model is None else _layout(self.global_model)
        self._published = float("-inf")
        self.bus: Bus | None = None

    # ------------------------------------------------------------------ bus side (Zenoh threads)
    def attach(self, bus: Bus) -> None:
        """Subscribe to the local models and republish a restored global at once."""
        self.bus = bus
        bus.subscribe(bus.keys.fl_local("*"), codec.LocalModel, self.on_local)
        if self.global_model is not None:
            self._publish()

    def on_local(self, key: str, msg: Any) -> None:
        """File one local model (a Zenoh callback: no blocking work here)."""
        tensors = codec.msgs_to_tensors(msg.tensors)
        # FedSGD: the gradient, plus (as "at:w0", ...) the network it was taken at, for a first round
        # that has no global model yet
        at = {k[len(AT):]: tensors.pop(k) for k in [k for k in tensors if k.startswith(AT)]}
        with self._lock:
            self._counts["received"] += 1
            if msg.round <= self.last_round:
                self._counts["stale"] += 1
                return
            rnd = self._rounds.get(msg.round)
            ref = self._ref  # the last global's layout, else the round's first model's
            if ref is None and rnd is not None:
                ref = _layout(next(iter(rnd.models.values()))[1])
            try:
                n_layers(tensors)
                if ref is not None and _layout(tensors) != ref:
                    raise ValueError(f"layout {_layout(tensors)} differs from {ref}")
            except ValueError as exc:
                self._counts["rejected"] += 1
                event(self.log, "rejected a local model", level=logging.WARNING, uav=msg.uav_id,
                      round=msg.round, reason=str(exc)[:200])
                return
            if rnd is None:
                rnd = self._rounds[msg.round] = _Round(time.monotonic(), self.cfg.quorum or None)
            rnd.models[msg.uav_id] = (msg.experience, tensors)
            if at and self.global_model is None and _layout(at) == _layout(tensors):
                rnd.at[msg.uav_id] = at

    # ------------------------------------------------------------------ main loop
    def run(self, stop: threading.Event) -> None:
        """Poll deadlines, quorums and the republish timer until ``stop`` is set."""
        while not stop.is_set():
            self.step()
            stop.wait(POLL_S)

    def step(self) -> None:
        """One poll: resolve liveliness quorums, aggregate every ready round, republish when due."""
        with self._lock:
            unresolved = [r for r, rnd in self._rounds.items() if rnd.need is None]
        if unresolved and self.bus is not None:
            alive = max(1, len(self.bus.alive("uav")))  # a blocking query: never in a callback
            with self._lock:
                for r in unresolved:
                    if r in self._rounds:
                        self._rounds[r].need = alive
        now = time.monotonic()
        todo = None
        with self._lock:
            ready = {r: "quorum" if rnd.full() else "deadline" for r, rnd in self._rounds.items()
                     if rnd.full() or now - rnd.first >= self.cfg.deadline_s}
            if ready:
                r = max(ready)  # the newest ready round; older pending ones are superseded by it
                todo = (r, self._rounds[r], ready[r])
                for old in [k for k in self._rounds if k < r]:
                    self._counts["stale"] += len(self._rounds.pop(old).models)
                del self._rounds[r]
                self.last_round = r  # from now on models for r are stale, even while it aggregates
        if todo is not None:
            try:
                self._aggregate(*todo)
            except Exception as exc:  # noqa: BLE001 - one bad round must not end the service
                with self._lock:
                    self._counts["failed"] += 1
                event(self.log, "round failed", level=logging.ERROR, round=todo[0], error=repr(exc)[:200])
        if self.global_model is not None and now - self._published >= self.cfg.republish_s:
            self._publish()

    def _aggregate(self, r: int, rnd: _Round, trigger: str) -> None:
        """Aggregate, persist, then publish: a global any UAV has seen is already on disk."""
        start = time.monotonic()
        ids = sorted(rnd.models)
        stacked = stack([rnd.models[i][1] for i in ids])
        weights = None
        if self.cfg.aggregator.weighted:
            w = torch.tensor([rnd.models[i][0] for i in ids], dtype=torch.float64)
            weights = w if float(w.sum()) > 0 else None  # no experience at all: count every UAV alike
        previous = self.global_model
        if previous is None and self.strategy.inputs == "gradients" and rnd.at:
            previous = fedavg(stack(list(rnd.at.values())))  # the UAVs' common first network
        model = self.strategy.aggregate(stacked, previous, weights)
        if self.cfg.state_path:  # persisted before anyone can see it
            save_state(self.cfg.state_path, {"round": r, "aggregator": self.strategy.name, "model": model,
                                             "mission": self.mission, "strategy": self.strategy.state()})
        with self._lock:
            self.global_round, self.global_model, self._ref = r, model, _layout(model)
            self._counts["rounds"] += 1
        self._publish()
        chosen = getattr(self.strategy, "last_chosen", None)
        event(self.log, "round aggregated", round=r, n=len(ids), uavs=ids, trigger=trigger,
              seconds=round(start - rnd.first, 3), compute_s=round(time.monotonic() - start, 3),
              **({} if chosen is None else {"chosen": [ids[i] for i in chosen.tolist()]}))

    def _publish(self) -> None:
        if self.bus is None or self.global_model is None:
            return
        self.bus.publish(self.bus.keys.fl_global, codec.GlobalModel(
            round=self.global_round, aggregator=self.strategy.name,
            tensors=codec.tensors_to_msgs(self.global_model)))
        self._published = time.monotonic()

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {**self._counts, "last_round": self.last_round}


def main(bus_cfg: BusConfig, cfg: AggregatorServiceConfig, stop: threading.Event | None = None) -> int:
    """Serve until ``stop`` (default: SIGTERM / SIGINT); prints one JSON line once subscribed."""
    stop = stop or shutdown_event()
    svc = AggregatorService(cfg, mission=bus_cfg.mission)  # a bad state file fails before waiting for the router
    with Bus(bus_cfg, "aggregator", 0) as bus:
        svc.attach(bus)
        print(json.dumps({"aggregator": svc.strategy.name, "round": svc.last_round}), flush=True)
        svc.run(stop)
        event(svc.log, "stopped", **svc.stats())
    return 0


# ---------------------------------------------------------------------- CLI
def _cmd(args: argparse.Namespace) -> int:
    agg = config_from_args(AggregatorConfig, args)
    return main(BusConfig.from_args(args), config_from_args(AggregatorServiceConfig, args, aggregator=agg))


def add_cli(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``dreus aggregator`` on ``subparsers``: its options are the configs' fields (one
    default, range and doc each); values are checked by the configs (exit 2)."""
    ap = subparsers.add_parser("aggregator", help="run the federated aggregator service on the bus")
    BusConfig.add_arguments(ap)
    add_field_option(ap, AggregatorConfig, "name", "--aggregator", help="the aggregation rule")
    for name in ("fraction", "weighted"):
        add_field_option(ap, AggregatorConfig, name)
    add_field_option(ap, AggregatorServiceConfig, "quorum")
    add_field_option(ap, AggregatorServiceConfig, "deadline_s", "--deadline", metavar="SECONDS")
    add_field_option(ap, AggregatorServiceConfig, "republish_s", "--republish", metavar="SECONDS")
    add_field_option(ap, AggregatorServiceConfig, "state_path", "--state", metavar="PATH")
    add_field_option(ap, AggregatorConfig, "seed")
    ap.set_defaults(func=_cmd)
    return ap


if __name__ == "__main__":  # python -m services.aggregator.service ARGS = dreus aggregator ARGS
    from services.cli import main as cli_main

    sys.exit(cli_main(["aggregator", *sys.argv[1:]]))
