"""The perception services on the bus: ``dreus perception manager`` and ``dreus perception worker``.

The manager subscribes to every UAV's camera, runs the :class:`~services.perception.pipeline.Pipeline`
(queues, least-loaded dispatch, tracking, sighting assembly) and sends the sightings through an
outbox, so that none is lost while the database is away. Workers (``--stage detect|face|describe``,
any number of ``--replica`` each) hold one stage's models: they announce their credits on
``perception/ready/{stage}/{r}`` every ``announce_s`` (a restarted manager learns of them within that
time), take jobs from ``perception/work/{stage}/{r}`` and answer on ``perception/done/{stage}/{r}``. A
worker's liveliness token (role ``perception-{stage}``) going away makes the manager queue its jobs
again.

Zenoh callbacks only touch the pipeline under a lock; publishing jobs, writing the outbox and the
stats happen in the ``run`` loop, woken by the callbacks. The manager prints one JSON line of stats
every ``stats_s`` (the launcher's progress) and publishes them on ``perception/stats``.
"""

from __future__ import annotations

import argparse
import json
import queue
import threading
import time
from dataclasses import dataclass, field

from services.common import codec
from services.common.bus import Bus, BusConfig
from services.common.config import ConfigError, add_field_option, check, config_from_args, setting
from services.common.logs import event
from services.common.outbox import Outbox
from services.common.process import shutdown_event
from services.perception.encodings import EncodingRule
from services.perception.pipeline import STAGES, Pipeline, PipelineConfig

MANAGER_ROLE = "perception"


def worker_role(stage: str) -> str:
    return f"perception-{stage}"


@dataclass(frozen=True)
class ManagerConfig:
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    outbox: str = setting("", doc="SQLite file: sightings wait there until the database acks them")
    stats_s: float = setting(1.0, 0.05, 3600.0, doc="print and publish the stats this often")

    def __post_init__(self) -> None:
        check(self)
        if not self.outbox:
            raise ConfigError("outbox: sightings go through an outbox (give --outbox FILE)")


class Manager:
    def __init__(self, cfg: ManagerConfig) -> None:
        self.cfg = cfg
        self.pipeline = Pipeline(cfg.pipeline)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._sightings: list[codec.Sighting] = []
        self._observed: list[tuple[str, object]] = []  # (key, PersonBoxes | FaceCrops) for observers
        self._bad_face_crops = 0  # as last reported (each new drop is logged once, with the stats)

    def _on_frame(self, key: str, msg: codec.CameraFrame) -> None:
        with self._lock:
            self.pipeline.frame(msg)
        self._wake.set()

    def _on_done(self, key: str, msg: codec.PerceptionResult) -> None:
        with self._lock:
            self._sightings += self.pipeline.result(msg)
            if not msg.error and msg.stage in ("detect", "face"):
                keys = self.bus.keys
                self._observed.append((keys.persons, msg.persons) if msg.stage == "detect" else (keys.faces, msg.faces))
        self._wake.set()

    def _on_ready(self, key: str, msg: codec.WorkerReady) -> None:
        with self._lock:
            self.pipeline.ready(msg.stage, str(msg.replica), msg.credits)
        self._wake.set()

    def _on_alive(self, stage: str, replica: str, up: bool) -> None:
        if not up:
            with self._lock:
                self.pipeline.gone(stage, replica)
            self._wake.set()

    def run(self, bus: Bus, stop: threading.Event) -> None:
        self.bus, keys = bus, bus.keys
        self.outbox = Outbox(self.cfg.outbox, bus.outbox_sender(codec.Sighting), jitter_seed=0)
        bus.subscribe(keys.acks(MANAGER_ROLE, 0), codec.Ack, lambda k, m: self.outbox.ack(m.write_ids))
        bus.subscribe(keys.uav("*", "camera"), codec.CameraFrame, self._on_frame)
        bus.subscribe(keys.perception("done"), codec.PerceptionResult, self._on_done)
        bus.subscribe(keys.perception("ready"), codec.WorkerReady, self._on_ready)
        for stage in STAGES:
            bus.watch_alive(worker_role(stage), lambda r, up, s=stage: self._on_alive(s, r, up))
        next_stats = time.monotonic() + self.cfg.stats_s
        try:
            while not stop.is_set():
                self._wake.wait(0.05)
                self._wake.clear()
                with self._lock:
                    self.pipeline.expire()
                    jobs = self.pipeline.dispatch()
                    sightings, self._sightings = self._sightings, []
                    observed, self._observed = self._observed, []
                for stage, replica, job in jobs:
                    bus.publish(keys.perception("work", stage, replica), job)
                for key, msg in observed:
                    bus.publish(key, msg, drop_when_congested=True)
                if sightings:
                    self.outbox.put_many((s.write_id, keys.sightings(MANAGER_ROLE, 0), codec.encode(s))
                                         for s in sightings)
                self.outbox.pump()
                if time.monotonic() >= next_stats:
                    next_stats += self.cfg.stats_s
                    self._report()
        finally:
            self._report()
            end = time.monotonic() + 3.0  # a short drain; what is unacked stays in the file for the next start
            while self.outbox.pending() and time.monotonic() < end:
                self.outbox.pump()
                time.sleep(0.05)
            event(bus.log, "outbox closed", **self.outbox.stats())
            self.outbox.close()

    def _report(self) -> None:
        with self._lock:
            stats = self.pipeline.stats()
        stats.bad_frames += self.bus.counts[f"dropped:{self.bus.keys.uav('*', 'camera')}"]
        if stats.bad_face_crops > self._bad_face_crops:  # dropped thumbnails: their sightings went without them
            event(self.bus.log, "dropped malformed or oversized face thumbnails (the sightings were sent)",
                  new=stats.bad_face_crops - self._bad_face_crops, total=stats.bad_face_crops)
            self._bad_face_crops = stats.bad_face_crops
        self.bus.publish(self.bus.keys.perception_stats, stats, drop_when_congested=True)
        print(json.dumps({"perception": stats_dict(stats), "outbox_pending": self.outbox.pending()}), flush=True)


def stats_dict(stats: codec.PerceptionStats) -> dict:
    """The stats as plain JSON numbers (for the launcher and logs; protobuf's own JSON writes uint64 as strings)."""
    def plain(m) -> dict:
        return {f.name: getattr(m, f.name) for f in m.DESCRIPTOR.fields if f.type != f.TYPE_MESSAGE}

    return {**plain(stats), "stages": [{k: round(v, 2) if isinstance(v, float) else v for k, v in plain(s).items()}
                                       for s in stats.stages]}


@dataclass(frozen=True)
class WorkerConfig:
    stage: str = setting("detect", choices=STAGES)
    replica: int = setting(0, 0, 9999)
    credits: int = setting(2, 1, 64, doc="jobs this worker holds at once (one running, the rest waiting)")
    threads: int = setting(2, 1, 256, doc="torch CPU threads")
    announce_s: float = setting(2.0, 0.05, 3600.0, doc="announce the credits again this often")

    def __post_init__(self) -> None:
        check(self)


def run_worker(bus: Bus, cfg: WorkerConfig, stop: threading.Event) -> dict:
    """Take jobs until ``stop``; the counts of what was done."""
    from services.perception.stages import StageWorker

    handler = StageWorker(cfg.stage, cfg.threads)  # models load before the worker announces itself
    keys, jobs = bus.keys, queue.Queue(maxsize=cfg.credits * 4)
    counts = {"done": 0, "errors": 0, "overflow": 0}

    def on_job(key: str, job: codec.PerceptionJob) -> None:
        try:
            jobs.put_nowait(job)
        except queue.Full:  # the manager sent more than the credits: its timeout queues the job again
            counts["overflow"] += 1

    bus.subscribe(keys.perception("work", cfg.stage, cfg.replica), codec.PerceptionJob, on_job)
    ready = codec.WorkerReady(stage=cfg.stage, replica=cfg.replica, credits=cfg.credits)
    next_announce = 0.0
    while not stop.is_set():
        if time.monotonic() >= next_announce:
            bus.publish(keys.perception("ready", cfg.stage, cfg.replica), ready)
            next_announce = time.monotonic() + cfg.announce_s
        try:
            job = jobs.get(timeout=0.1)
        except queue.Empty:
            continue
        result = handler.handle(job, cfg.replica)
        counts["errors" if result.error else "done"] += 1
        if result.error:
            event(bus.log, "refused a job", stage=cfg.stage, job=job.job_id, error=result.error)
        bus.publish(keys.perception("done", cfg.stage, cfg.replica), result)
    return counts


def replica_arg(text: str) -> int:
    """``--replica``: a number 0-9999, or ``auto`` for one derived from the host name and pid (replicas of a
    scaled container service share their command line, so they cannot be numbered there)."""
    import os
    import socket
    import zlib

    if text == "auto":
        return zlib.crc32(f"{socket.gethostname()}/{os.getpid()}".encode()) % 10_000
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a number nor 'auto'") from None


def main_manager(bus_cfg: BusConfig, cfg: ManagerConfig, stop: threading.Event | None = None) -> int:
    stop = stop or shutdown_event()
    manager = Manager(cfg)
    with Bus(bus_cfg, MANAGER_ROLE, 0) as bus:
        manager.run(bus, stop)
    return 0


def main_worker(bus_cfg: BusConfig, cfg: WorkerConfig, stop: threading.Event | None = None) -> int:
    stop = stop or shutdown_event()
    with Bus(bus_cfg, worker_role(cfg.stage), cfg.replica) as bus:
        event(bus.log, "worker done", **run_worker(bus, cfg, stop))
    return 0


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("perception", help="the perception chain on the bus: the queue manager and stage workers")
    ps = p.add_subparsers(dest="role", required=True, parser_class=type(p))

    m = ps.add_parser("manager", help="queues, dispatch, tracking and sightings (through an outbox)")
    BusConfig.add_arguments(m)
    add_field_option(m, ManagerConfig, "outbox", metavar="FILE", required=True)
    for name in ("per_uav", "total", "job_timeout_s", "resend_s", "untracked_conf"):
        add_field_option(m, PipelineConfig, name)
    for name in ("min_px", "refresh", "grow"):  # the encoding rule, the same as dreus perceive's
        add_field_option(m, EncodingRule, name, flag=f"--encode-{name.replace('_', '-')}")
    add_field_option(m, ManagerConfig, "stats_s")
    m.set_defaults(func=lambda a: main_manager(BusConfig.from_args(a), config_from_args(
        ManagerConfig, a, pipeline=config_from_args(PipelineConfig, a, encoding=config_from_args(EncodingRule, a)))))

    w = ps.add_parser("worker", help="one replica of one stage's models")
    BusConfig.add_arguments(w)
    add_field_option(w, WorkerConfig, "stage", required=True, help="which stage of the chain this worker runs")
    add_field_option(w, WorkerConfig, "replica", type=replica_arg,
                     help="this worker's number within its stage, or 'auto' (from the host name and pid: for "
                          "scaled containers)")
    for name in ("credits", "threads", "announce_s"):
        add_field_option(w, WorkerConfig, name)
    w.set_defaults(func=lambda a: main_worker(BusConfig.from_args(a), config_from_args(WorkerConfig, a)))
