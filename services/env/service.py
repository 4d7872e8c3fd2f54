"""The env service: owns the world and runs it in lockstep ticks over the bus.

Each tick: publish the Tick, each live UAV's Observation, then wait for their Actions until the
deadline (a late or missing action is hover), step the world, publish every UAV's state (with its
reward and whether the step was an encounter, which the UAV learners need). After an episode's
last step each UAV gets one more Observation marked ``last`` that completes its final transition.
UAVs are known by their liveliness tokens ``dreus/{m}/alive/uav/{id}``: they may join and leave at
any time, and a UAV without a token hovers. One JSON line per episode goes to stdout (the
launcher's progress).
"""

from __future__ import annotations

import argparse
import functools
import json
import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np

from services.common import codec
from services.common.actions import HOVER
from services.common.bus import Bus, BusConfig
from services.common.config import ConfigError, add_field_option, check, config_from_args, setting
from services.common.logs import event
from services.common.outbox import Outbox
from services.common.process import shutdown_event
from services.env.config import load_scenario
from services.env.sim_sightings import Identities
from services.env.world import World, episode_seed


@dataclass(frozen=True)
class EnvServiceConfig:
    scenario: str = "small"
    overrides: dict = field(default_factory=dict)
    episodes: int = setting(1, 1, 10_000_000)
    seed: int = setting(0, 0, 2**32 - 1)
    deadline_ms: int = setting(200, 1, 600_000, doc="wait this long for a tick's actions (late ones count as hover)")
    wait_uavs_s: float = setting(30.0, 0.0, 86_400.0, doc="wait this long at start for every UAV")
    outbox: str = ""  # SQLite file: covered cells go through it until the database acks them
    drain_s: float = setting(15.0, 0.0, 86_400.0, doc="at the mission's end, wait at most this long for "
                             "the database's last acks (a database restarting under load takes seconds)")
    sightings: bool = False  # with outbox: simulated perception's sightings of detected survivors too
    face_share: float = setting(0.8, 0.0, 1.0, doc="simulated sightings that show a face")
    camera: bool = False  # publish each UAV's rendered camera frame (and its ground truth) for perception
    camera_every: int = setting(1, 1, 1_000_000, doc="render the cameras every this many ticks")
    camera_px: int = setting(640, 32, 8192, doc="side of a camera frame in px")

    def __post_init__(self) -> None:
        check(self)
        if self.sightings and not self.outbox:
            raise ConfigError("sightings: simulated sightings go through the outbox (give --outbox)")
        if self.sightings and self.camera:
            raise ConfigError("camera: real perception makes the sightings; drop --sightings (simulated ones)")


class EnvService:
    def __init__(self, cfg: EnvServiceConfig) -> None:
        """Everything that can fail on bad configuration happens here, before the bus is opened."""
        self.cfg = cfg
        self.world_cfg = load_scenario(cfg.scenario, **cfg.overrides)
        self.world = World(self.world_cfg)
        self.camera = None
        if cfg.camera:
            from services.env.camera import Camera, CameraConfig

            self.camera = Camera(CameraConfig(width=cfg.camera_px, height=cfg.camera_px), self.world_cfg, cfg.seed)
        self._cond = threading.Condition()
        self._actions: dict[int, tuple[int, int]] = {}  # uav id -> (tick, action)
        self._alive: set[int] = set()
        self.tick = 0

    def _on_action(self, key: str, msg: codec.Action) -> None:
        with self._cond:
            self._actions[msg.uav_id] = (msg.tick, msg.action)
            self._cond.notify_all()

    def _on_alive(self, ident: str, up: bool) -> None:
        if not ident.isdigit() or int(ident) >= self.world.n_agents:
            return
        with self._cond:
            (self._alive.add if up else self._alive.discard)(int(ident))
            self._cond.notify_all()

    def _wait(self, ready, timeout: float, stop: threading.Event) -> bool:
        end = time.monotonic() + timeout
        with self._cond:
            while not ready() and not stop.is_set():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def run(self, bus: Bus, stop: threading.Event) -> list[dict]:
        self.bus = bus
        keys = bus.keys
        self.outbox = None
        if self.cfg.outbox:  # covered cells must not be lost: kept until the database acks them
            self.world.report_cells = True
            sender = bus.outbox_sender({keys.cells("env", 0): codec.CoveredCells,
                                        keys.damage("env", 0): codec.DamageAssessment,
                                        keys.sightings("env", 0): codec.Sighting})
            self.outbox = Outbox(self.cfg.outbox, sender, jitter_seed=self.cfg.seed)
            bus.subscribe(keys.acks("env", 0), codec.Ack, lambda k, m: self.outbox.ack(m.write_ids))
        try:
            return self._run(stop)
        finally:
            if self.outbox is not None:  # a drain; what is still unacked stays in the file for next time
                end = time.monotonic() + self.cfg.drain_s
                while self.outbox.pending() and time.monotonic() < end:
                    self.outbox.pump()
                    time.sleep(0.05)
                event(bus.log, "outbox closed", **self.outbox.stats())
                self.outbox.close()

    def _run(self, stop: threading.Event) -> list[dict]:
        keys, A = self.bus.keys, self.world.n_agents
        self.bus.subscribe(keys.uav("*", "action"), codec.Action, self._on_action)
        self.bus.watch_alive("uav", self._on_alive)
        if not self._wait(lambda: len(self._alive) == A, self.cfg.wait_uavs_s, stop):
            event(self.bus.log, "starting without every UAV", alive=sorted(self._alive), expected=A)
        results, late_before = [], 0
        for episode in range(self.cfg.episodes):
            if stop.is_set():
                break
            obs, _ = self.world.reset(episode_seed(self.cfg.seed, episode))
            if self.camera is not None:  # new survivors, new faces
                self.camera.reset(episode_seed(self.cfg.seed, episode))
            if self.cfg.sightings:  # new people every episode, as the world places new survivors
                eseed = episode_seed(self.cfg.seed, episode)
                self.people = Identities(self.world_cfg.survivors, max(self.world_cfg.size_x, self.world_cfg.size_y),
                                         eseed)
                self.sight_rng = np.random.default_rng([eseed, 1])
            done = False
            while not done and not stop.is_set():
                obs, done = self._step(obs, episode)
            self._send_obs(obs, episode, last=True)
            metrics = self.world.metrics()
            row = {"episode": episode, "tick": self.tick, **{k: metrics[k] for k in (
                "coverage_pct", "survivors_found_pct", "collisions", "reward")},
                "late_actions": self.bus.counts["late_actions"] - late_before, "uavs_alive": len(self._alive)}
            late_before = self.bus.counts["late_actions"]
            print(json.dumps(row), flush=True)
            results.append(row)
        self.bus.publish(keys.tick, codec.Tick(mission=self.bus.cfg.mission, tick=self.tick + 1,
                                               mission_over=True, world_time_s=self.tick * self.world_cfg.step_s))
        return results

    def _send_obs(self, obs: np.ndarray, episode: int, last: bool = False) -> list[int]:
        self.tick += 1
        with self._cond:
            expected = sorted(self._alive)
        for i in expected:
            msg = codec.obs_to_msg(self.tick, episode, i, obs[i])
            msg.last = last
            self.bus.publish(self.bus.keys.uav(i, "obs"), msg)
        return expected

    def _step(self, obs: np.ndarray, episode: int) -> tuple[np.ndarray, bool]:
        keys, cfg = self.bus.keys, self.cfg
        self.bus.publish(keys.tick, codec.Tick(mission=self.bus.cfg.mission, tick=self.tick + 1,
                                               episode=episode, deadline_ms=cfg.deadline_ms,
                                               world_time_s=(self.tick + 1) * self.world_cfg.step_s,
                                               debris=np.asarray(self.world.debris_positions).ravel().tolist()))
        expected = self._send_obs(obs, episode)
        tick = self.tick
        if expected:
            self._wait(lambda: all(self._actions.get(i, (0, 0))[0] == tick for i in expected),
                       cfg.deadline_ms / 1000, threading.Event())
        else:  # no UAV on the bus (all lost, or the router down): the world still moves at the deadline's pace
            self._wait(lambda: bool(self._alive), cfg.deadline_ms / 1000, threading.Event())
        actions = np.full(self.world.n_agents, HOVER, dtype=np.intp)
        with self._cond:
            for i, (t, a) in self._actions.items():
                if t == tick and i < len(actions):
                    actions[i] = a
        late = [i for i in expected if self._actions.get(i, (0, 0))[0] != tick]
        if late:
            self.bus.counts["late_actions"] += len(late)
        obs, rewards, _, truncated, info = self.world.step(actions)
        if self.outbox is not None:
            self._report(tick, episode, info)
        if self.camera is not None and tick % cfg.camera_every == 0:
            self._film(tick)
        encounter = (info["collisions"] > 0) | (info["strikes"] > 0)
        encounter[info["detections"]["uav"][info["detections"]["paid"]]] = True
        status = np.where(actions == HOVER, codec.UavState.HOVERING, codec.UavState.FLYING)
        for i in range(self.world.n_agents):
            x, y, z = (int(v) for v in self.world.pos[i])
            self.bus.publish(keys.uav(i, "state"), codec.UavState(
                tick=tick, episode=episode, uav_id=i, x=x, y=y, z=z, reward=float(rewards[i]),
                collisions=int(info["collisions"][i] > 0), status=int(status[i]), encounter=bool(encounter[i])))
        return obs, bool(truncated.all())


    def _film(self, tick: int) -> None:
        """Every UAV's camera frame, and apart from it what is really in view (for evaluation only). Frames go
        out with Zenoh's DROP congestion control: the newest view is what matters, and a slow perception chain
        must never hold up the tick."""
        keys, cell_m, t = self.bus.keys, self.world_cfg.cell_m, tick * self.world_cfg.step_s
        for i in range(self.world.n_agents):
            image, truth, view = self.camera.render(self.world, i)
            x, y, z = (int(v) for v in self.world.pos[i])
            self.bus.publish(keys.uav(i, "camera"), codec.CameraFrame(
                tick=tick, uav_id=i, jpeg=self.camera.encode(image), x=x, y=y, z=z, width=view.width,
                height=view.height, cell_m=cell_m, time_s=t, view_cells=view.view_cells), drop_when_congested=True)
            self.bus.publish(keys.uav(i, "truth"), codec.CameraTruth(
                tick=tick, uav_id=i, survivor_ids=truth.ids.tolist(), boxes=truth.boxes.ravel().tolist(),
                face=truth.face.tolist()), drop_when_congested=True)

    def _report(self, tick: int, episode: int, info: dict) -> None:
        """Covered cells and first damage assessments of this step, through the outbox to the database."""
        keys, b = self.bus.keys, self.world.buildings
        writes = [(keys.cells("env", 0), codec.CoveredCells(write_id=uuid.uuid4().hex, tick=tick, episode=episode,
                                                            cells=self.world.covered_now.tolist()))]
        for bid, by in zip(info["assessed"].tolist(), info["assessed_by"].tolist(), strict=True):
            writes.append((keys.damage("env", 0), codec.DamageAssessment(
                write_id=uuid.uuid4().hex, building_id=bid, severity=int(b.severity[bid]) + 1, uav_id=by, tick=tick,
                x=int(b.x0[bid] + b.width[bid] // 2), y=int(b.y0[bid] + b.depth[bid] // 2))))
        if self.cfg.sightings:
            writes += [(keys.sightings("env", 0), g) for g in self._sightings(tick, info["detections"])]
        self.outbox.put_many((msg.write_id, key, codec.encode(msg)) for key, msg in writes)
        self.outbox.pump()

    def _sightings(self, tick: int, det: dict) -> list:
        """Simulated perception: one sighting per paid detection (a first detection or a reacquaintance),
        with the detection probability at that distance as its confidence."""
        paid = det["paid"]
        if not paid.any():
            return []
        who, uav, d = det["survivor"][paid], det["uav"][paid], det["distance"][paid]
        cfg, rng = self.world_cfg, self.sight_rng
        conf = cfg.detect_p_max * np.exp(-cfg.detect_decay * (d - 1.0))
        return self.people.sightings(who, self.world.mobility.pos[who], np.full(len(who), tick * cfg.step_s), uav,
                                     rng.random(len(who)) < self.cfg.face_share, rng, tick, confidence=conf)


def main(bus_cfg: BusConfig, cfg: EnvServiceConfig, stop: threading.Event | None = None) -> int:
    stop = stop or shutdown_event()
    service = EnvService(cfg)
    with Bus(bus_cfg, "env", 0) as bus:
        service.run(bus, stop)
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("env", help="run the world as a service on the bus (lockstep ticks)")
    BusConfig.add_arguments(p)
    option = functools.partial(add_field_option, p, EnvServiceConfig)
    option("scenario", help="preset name (tiny, small, paper) or YAML path")
    p.add_argument("--uavs", type=int, help="swarm size (default: the scenario's)")
    option("episodes", help="episodes to run, then the mission is over")
    option("seed", help="the first episode's world seed")
    option("deadline_ms")
    option("wait_uavs_s", "--wait-uavs", metavar="S")
    option("outbox", metavar="FILE", help="SQLite file: send covered cells through an outbox (db acks)")
    option("drain_s", "--drain", metavar="S", help="with --outbox")
    option("sightings", help="with --outbox: also send simulated perception's sightings of detected survivors")
    option("face_share")
    option("camera", help="publish every UAV's rendered camera frame (perception)")
    option("camera_every")
    option("camera_px")
    p.set_defaults(func=lambda a: main(BusConfig.from_args(a), config_from_args(
        EnvServiceConfig, a, overrides={"uavs": a.uavs} if a.uavs else {})))
