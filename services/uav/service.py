"""The UAV service: hosts 1..n UAV agents in one process, each flying with its own DQN + SRMB.

For every tick the env sends each UAV its observation; once this process holds the observations
of all its UAVs for a tick, it completes their previous transitions (the reward comes with the
UAV's state of that tick), lets the batched learner train, then publishes one action per UAV. An
observation marked ``last`` ends an episode: the learner's end-of-episode pass runs, and every K
episodes each UAV submits its local model (``fl/local/{id}``, round = episodes / K). A global model
with a newer round is adopted between two ticks; stale rounds are ignored; while no aggregator
answers, the UAVs keep flying and learning with their local models.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import logging
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from services.aggregator.federated import AggregatorConfig, broadcast
from services.common import codec
from services.common.bus import Bus, BusConfig
from services.common.config import ConfigError, add_field_option, check, config_from_args, setting
from services.common.files import atomic_path
from services.common.logs import event
from services.common.process import shutdown_event
from services.env.config import load_scenario
from services.env.observe import ObsLayout
from services.uav.dqn import BatchedDQN, DQNConfig
from services.uav.lease import BlockLease, blocks_of
from services.uav.model_file import load_policy


def parse_ids(text: str) -> tuple[int, ...]:
    """'0-9' or '0,2,5-7' -> sorted distinct UAV ids; a ConfigError naming the bad part otherwise."""
    ids: set[int] = set()
    for part in str(text).split(","):
        lo, _, hi = part.strip().partition("-")
        if not lo.isdigit() or (hi and not hi.isdigit()) or (hi and int(hi) < int(lo)):
            raise ConfigError(f"ids: {part.strip()!r} is not an id or a range like 0-9")
        ids.update(range(int(lo), int(hi or lo) + 1))
    return tuple(sorted(ids))


AUTO_BLOCK = 5  # --ids auto without --block: the small preset's 10 UAVs in two processes
FEDSGD_BATCHES = AggregatorConfig().fedsgd_batches  # minibatches in one FedSGD gradient


@dataclass(frozen=True)
class UavServiceConfig:
    ids: tuple = (0,)  # () with a block size: claim a free block over the bus (services/uav/lease.py)
    block: int = setting(0, 0, 1_000_000, doc="with --ids auto: UAVs a process flies (0: 5)")
    ready_file: str = setting("", doc="write the ids flown (or 'spare') here once ready")
    scenario: str = "small"
    overrides: dict = field(default_factory=dict)
    dqn: DQNConfig = field(default_factory=DQNConfig)
    k: int = setting(6, 0, 1_000_000, doc="submit local models every K episodes (0: never)")
    checkpoint: str = ""
    seed: int = setting(0, 0, 2**32 - 1)
    learn: bool = True
    submit: str = setting("models", choices=("models", "gradients"),
                          doc="what goes to the aggregator: the local networks, or (FedSGD) gradients at the global")

    def __post_init__(self) -> None:
        check(self)
        if not self.ids and not self.block:
            raise ConfigError("ids: at least one UAV id (or auto with a block size)")
        if self.ids and self.block:
            raise ConfigError("block: only with --ids auto (a fixed --ids range is its own block)")


class UavService:
    def __init__(self, cfg: UavServiceConfig) -> None:
        """Everything that can fail on bad configuration happens here, before the bus is opened."""
        self.cfg = cfg
        world_cfg = load_scenario(cfg.scenario, **cfg.overrides)
        if max(cfg.ids) >= world_cfg.uavs:
            raise ConfigError(f"ids: {max(cfg.ids)} is not a UAV of scenario {world_cfg.name} "
                              f"(0..{world_cfg.uavs - 1})")
        self.ids = list(cfg.ids)
        self.row = {u: r for r, u in enumerate(self.ids)}
        full, band = load_policy(cfg.checkpoint, world_cfg) if cfg.checkpoint else (None, ())
        dqn = cfg.dqn if cfg.dqn.altitude_band or not band else dataclasses.replace(cfg.dqn, altitude_band=band)
        self.learner = BatchedDQN(len(self.ids), ObsLayout.of(world_cfg), world_cfg.size_z, dqn,
                                  seed=cfg.seed + self.ids[0], init_seed=cfg.seed)
        self.learner.local_training = cfg.submit == "models"
        if full is not None:  # a checkpoint's band goes with its policy unless the flag names one
            self.learner.load_params({k: v[self.ids] for k, v in full.items()})
            self.learner.sync_target()
        self._cond = threading.Condition()
        self._obs: dict[int, dict[int, codec.Observation]] = {}  # tick -> row -> message
        self._state: dict[int, dict[int, codec.UavState]] = {}
        self._global: tuple[codec.GlobalModel, dict] | None = None  # the newest round, decoded
        self.round = 0
        self.episodes = 0
        self.over = False

    # ------------------------------------------------------------------ callbacks (Zenoh threads)
    def _on_obs(self, key: str, msg: codec.Observation) -> None:
        with self._cond:
            if msg.uav_id in self.row:
                self._obs.setdefault(msg.tick, {})[self.row[msg.uav_id]] = msg
                self._cond.notify_all()

    def _on_state(self, key: str, msg: codec.UavState) -> None:
        with self._cond:
            if msg.uav_id in self.row:
                self._state.setdefault(msg.tick, {})[self.row[msg.uav_id]] = msg

    def _on_tick(self, key: str, msg: codec.Tick) -> None:
        if msg.mission_over:
            with self._cond:
                self.over = True
                self._cond.notify_all()

    def _on_global(self, key: str, msg: codec.GlobalModel) -> None:
        """Keep the newest round's model; one whose layers do not fit this swarm's networks (another
        scenario's, an aggregator state left from another mission) is dropped and counted by the bus."""
        if msg.round <= self.round:
            return
        model = codec.msgs_to_tensors(msg.tensors)
        ours = {k: tuple(v.shape[1:]) for k, v in self.learner.params.items()}
        theirs = {k: tuple(v.shape) for k, v in model.items()}
        if theirs != ours:
            raise codec.ValidationError(f"global model of round {msg.round}: layers {theirs} do not fit this "
                                    f"swarm's {ours}")
        with self._cond:
            if msg.round > self.round:
                self._global = (msg, model)

    # ------------------------------------------------------------------ main loop
    def run(self, bus: Bus, stop: threading.Event, ready: Path | None = None) -> None:
        """Fly until the mission is over or ``stop``; ``ready`` is written once every UAV's token is declared."""
        self.bus = bus
        keys = bus.keys
        for u in self.ids:
            self.bus.subscribe(keys.uav(u, "obs"), codec.Observation, self._on_obs)
            self.bus.subscribe(keys.uav(u, "state"), codec.UavState, self._on_state)
        self.bus.subscribe(keys.tick, codec.Tick, self._on_tick)
        self.bus.subscribe(keys.fl_global, codec.GlobalModel, self._on_global)
        for u in self.ids:
            self.bus.declare_alive("uav", u)
        _write_ready(ready, f"{self.ids[0]}-{self.ids[-1]}" if self.ids == list(range(self.ids[0], self.ids[-1] + 1))
                     else ",".join(map(str, self.ids)))
        previous: tuple[int, torch.Tensor, torch.Tensor] | None = None
        while not stop.is_set():
            tick, msgs = self._next_tick(stop)
            if tick is None:
                if self.over:
                    break
                continue
            obs = torch.from_numpy(np.stack([codec.msg_to_obs(msgs[r]) for r in range(len(self.ids))]))
            if previous is not None and self.cfg.learn:
                self._learn(previous, obs)
            self._adopt_global()
            if msgs[0].last:
                self._end_episode(msgs[0].episode)
                previous = None
                continue
            actions = self.learner.act(obs)
            for r, u in enumerate(self.ids):
                self.bus.publish(keys.uav(u, "action"), codec.Action(tick=tick, uav_id=u, action=int(actions[r])))
            previous = (tick, obs, actions)

    def _next_tick(self, stop: threading.Event) -> tuple[int | None, dict]:
        """The oldest tick for which every hosted UAV's observation has arrived (older partial ones
        are dropped: the env has moved on and those UAVs hovered)."""
        n = len(self.ids)
        with self._cond:
            end = time.monotonic() + 0.5
            while not stop.is_set() and not self.over:
                complete = [t for t, m in self._obs.items() if len(m) == n]
                if complete:
                    tick = min(complete)
                    for t in [t for t in self._obs if t <= tick]:
                        msgs = self._obs.pop(t)
                    return tick, msgs
                if time.monotonic() > end:
                    break
                self._cond.wait(0.05)
        return None, {}

    def _learn(self, previous: tuple[int, torch.Tensor, torch.Tensor], obs: torch.Tensor) -> None:
        tick, prev_obs, actions = previous
        deadline = time.monotonic() + 0.5  # the state of a tick is published before the next observations
        with self._cond:
            while len(self._state.get(tick, {})) < len(self.ids) and time.monotonic() < deadline:
                self._cond.wait(0.01)
            states = self._state.pop(tick, {})
            for t in [t for t in self._state if t < tick]:
                del self._state[t]
        if len(states) < len(self.ids):
            self.bus.counts["missing_states"] += 1
            return
        reward = torch.tensor([states[r].reward for r in range(len(self.ids))])
        encounter = torch.tensor([states[r].encounter for r in range(len(self.ids))])
        done = torch.zeros(len(self.ids), dtype=torch.bool)
        self.learner.observe(prev_obs, actions, reward, obs, done, encounter)

    def _end_episode(self, episode: int) -> None:
        if self.cfg.learn:
            self.learner.end_episode(episode)
        self.episodes += 1
        if self.cfg.k and self.episodes % self.cfg.k == 0:
            contribution = self.episodes // self.cfg.k
            sent = (self.learner.gradients(FEDSGD_BATCHES) if self.cfg.submit == "gradients"
                    else {k: v.detach() for k, v in self.learner.params.items()})
            if self.cfg.submit == "gradients" and self.round == 0:  # no global yet: say where the gradient is
                sent = {**sent, **{f"at:{k}": v.detach() for k, v in self.learner.params.items()}}
            for r, u in enumerate(self.ids):
                local = {k: v[r] for k, v in sent.items()}
                self.bus.publish(self.bus.keys.fl_local(u), codec.LocalModel(
                    round=contribution, uav_id=u, experience=float(self.learner.experience[r]),
                    tensors=codec.tensors_to_msgs(local)))
            event(self.bus.log, "local models submitted", round=contribution, uavs=self.ids)

    def _adopt_global(self) -> None:
        with self._cond:
            pending, self._global = self._global, None
        if pending is None or pending[0].round <= self.round:
            return
        msg, model = pending
        self.learner.load_params(broadcast(model, len(self.ids)))
        self.round = msg.round
        event(self.bus.log, "global model adopted", round=msg.round, aggregator=msg.aggregator)


def warm_up() -> None:
    """What a warm spare (``services/spare.py``) runs before it says ready: the first learner a
    process builds pays torch's lazy set-up (seconds on a loaded machine, against 0.05 s for the
    next one), so a spare builds and runs a one-UAV learner on ``tiny`` and throws it away."""
    world = load_scenario("tiny")
    learner = BatchedDQN(1, ObsLayout.of(world), world.size_z, DQNConfig(buffer_size=64, srmb_size=64))
    learner.act(torch.zeros(1, learner.layout.size))


def main(bus_cfg: BusConfig, cfg: UavServiceConfig, stop: threading.Event | None = None) -> int:
    """Fly ``cfg.ids``, or (``ids=()``) the block of ``cfg.block`` ids this process leases on the bus."""
    stop = stop or shutdown_event()
    ready = Path(cfg.ready_file) if cfg.ready_file else None
    if ready is not None:
        ready.unlink(missing_ok=True)  # left from a run before a restart of the same container
    if cfg.ids:
        service = UavService(cfg)
        with Bus(bus_cfg, "uavproc", f"{cfg.ids[0]}-{cfg.ids[-1]}") as bus:
            service.run(bus, stop, ready)
        return 0
    uavs = load_scenario(cfg.scenario, **cfg.overrides).uavs
    blocks_of(uavs, cfg.block)  # a bad block size fails here, before the bus is opened
    with Bus(bus_cfg, "uavproc", f"auto-{secrets.token_hex(4)}") as bus:
        lease = BlockLease(bus, uavs, cfg.block)
        ids = lease.acquire(stop, on_standby=lambda: _write_ready(ready, "spare"))
        if ids is None:
            return 0
        service = UavService(dataclasses.replace(cfg, ids=ids, block=0))
        stop_both = threading.Event()
        threading.Thread(target=lambda: (_first(stop, lease.lost), stop_both.set()), daemon=True).start()
        service.run(bus, stop_both, ready)
        if lease.lost.is_set():
            event(bus.log, "exiting: another process holds these UAV ids", level=logging.ERROR, ids=list(ids))
            return 1
    return 0


def _first(*events: threading.Event) -> None:
    """Return once any of ``events`` is set."""
    while not any(e.wait(0.1) for e in events):
        pass


def _write_ready(path: Path | None, text: str) -> None:
    """The readiness file (a healthcheck reads it): the ids flown, or ``spare``."""
    if path is not None:
        with atomic_path(path) as tmp:
            tmp.write_text(text + "\n")


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("uav", help="fly UAV agents (own DQN + SRMB each) as a service on the bus")
    p.add_argument("--ids", required=True,
                   help="UAV ids, e.g. 0-9 or 0,2,5-7; or auto: lease a free block of --block ids over the bus "
                        "(replicas of one command fly every UAV once; spares stand by)")
    BusConfig.add_arguments(p)
    option = functools.partial(add_field_option, p, UavServiceConfig)
    option("block", metavar="B")
    option("ready_file", metavar="FILE")
    option("scenario", help="preset name (tiny, small, paper) or YAML path")
    p.add_argument("--uavs", type=int, help="swarm size (default: the scenario's)")
    option("k")
    option("checkpoint", metavar="FILE", help="start from a model checkpoint (model.pt)")
    option("seed", help="seeds exploration (and, shared, the initial network)")
    p.add_argument("--no-learn", action="store_true", help="fly the policy without training it")
    add_field_option(p, DQNConfig, "buffer_size")
    add_field_option(p, DQNConfig, "srmb_size")
    option("submit")
    p.add_argument("--eps-start", type=float, help="initial exploration (default 1, or 0.05 from a checkpoint)")
    p.add_argument("--altitude-band", type=int, nargs=2, metavar=("LO", "HI"),
                   help="fly between these altitudes (default: the checkpoint's band, if it was trained with one)")
    p.set_defaults(func=lambda a: main(BusConfig.from_args(a), config_from_args(
        UavServiceConfig, a, ids=() if a.ids == "auto" else parse_ids(a.ids),
        block=(a.block or AUTO_BLOCK) if a.ids == "auto" else a.block,
        overrides={"uavs": a.uavs} if a.uavs else {}, learn=not a.no_learn,
        dqn=config_from_args(DQNConfig, a, eps_start=_eps(a), altitude_band=tuple(a.altitude_band or ())))))


def _eps(a: argparse.Namespace) -> float:
    """A swarm that starts from a trained checkpoint explores little: it already knows how to fly."""
    return a.eps_start if a.eps_start is not None else (0.05 if a.checkpoint else 1.0)
