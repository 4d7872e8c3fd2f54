"""The perception queue manager's core: frames in, jobs out to stage replicas, results in, sightings out.

Pure (no bus, no models): the manager process feeds it messages and a clock and publishes what it
returns, so the same logic is tested here without Zenoh. Three stages run as separate worker
processes, each possibly with several replicas:

``detect`` (a camera frame -> persons with pose keypoints) -> ``face`` (frame + persons -> face
crops) -> ``describe`` (face crops -> emotion scores and encodings).

Why the manager holds the state and the workers hold none: with N detector replicas a UAV's frames
land on different processes, so per-UAV state there (a ByteTrack, the encoding cache) would split
and give one person several track ids. Tracking is cheap (well under a millisecond a frame), so the
manager runs each UAV's tracker on the detect results, decides which faces still need an encoding
(one per track, again for a clearly larger view: ``TrackEncodings``), and assembles the sightings;
workers are interchangeable and a dead one loses nothing but its in-flight jobs, which are queued
again.

Each stage has a :class:`~services.perception.queues.StageQueue` (per-UAV bounded, the oldest frame
of a UAV dropped first, frames of UAVs that had people in view first) and a least-loaded
:class:`~services.perception.queues.Dispatcher`. A job unanswered after ``job_timeout_s`` is queued
again (its replica is presumed stuck); a late answer to it is ignored.

Sightings: one per tracked person per processed frame would flood the database with repeats, so a
(UAV, track) is reported again only after ``resend_s`` of world time, or at once when it brings
something new (a described face). Untracked detections (ByteTrack confirms a track on its second
frame, and a UAV that moves a whole view per step often never shows it twice) are reported every
time, the faceless ones only from ``untracked_conf`` up (a lone low-score box is more often rubble
than a person); the database identifies them by face or position. Write ids are derived from (UAV,
tick, track or index), so a job done twice after a requeue writes the same sighting, which the
database applies once. A described face's thumbnail (``Described.face_jpeg``) goes on its sighting;
one that is malformed or over ``codec.FACE_JPEG_MAX_BYTES`` is dropped and counted (``bad_face_crops``),
and its sighting is sent without it.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.common import codec
from services.common.config import ConfigError, check, setting
from services.common.view import GroundView
from services.perception.detector import Tracks
from services.perception.encodings import ENCODED, REUSED, TOO_SMALL, EncodingRule
from services.perception.persons import Persons
from services.perception.queues import Dispatcher, LatencyStats, StageQueue

STAGES = codec.PERCEPTION_STAGES


@dataclass(frozen=True)
class PipelineConfig:
    per_uav: int = setting(2, 1, 1000, doc="frames of one UAV waiting at a stage; more and its oldest is dropped")
    total: int = setting(64, 1, 100_000, doc="frames waiting at a stage in all")
    job_timeout_s: float = setting(10.0, 0.1, 3600.0, doc="a job unanswered this long is queued again")
    resend_s: float = setting(30.0, 0.0, 1e6, doc="world seconds before a (UAV, track) is reported again")
    untracked_conf: float = setting(0.5, 0.0, 1.0, doc="report an untracked faceless person from this score up")
    #: which faces the describe stage encodes, and how long a track's encoding is reused: the chain's rule
    encoding: EncodingRule = field(default_factory=EncodingRule)

    def __post_init__(self) -> None:
        check(self)
        if not isinstance(self.encoding, EncodingRule):
            raise ConfigError(f"encoding: expected an EncodingRule, got {type(self.encoding).__name__}")


@dataclass
class _Work:
    job: Any  # the PerceptionJob to send
    meta: Any  # the source CameraFrame (its JPEG dropped past the face stage): tick, UAV, pose, world time


@dataclass
class _Pending:
    stage: str
    replica: str
    work: _Work
    source: int  # UAV id
    urgent: bool
    sent_at: float


@dataclass
class _Seen:
    time_s: float
    face: bool


@dataclass
class Pipeline:
    cfg: PipelineConfig = field(default_factory=PipelineConfig)
    clock: Callable[[], float] = time.monotonic

    def __post_init__(self) -> None:
        c = self.cfg
        self.queues = {s: StageQueue(c.per_uav, c.total, self.clock) for s in STAGES}
        self.replicas = {s: Dispatcher() for s in STAGES}
        self.wait = {s: LatencyStats() for s in STAGES}
        self.busy = {s: LatencyStats() for s in STAGES}
        self.counts = {s: Counter() for s in STAGES}
        self.totals: Counter = Counter()  # frames_in, bad_frames, sightings, bad_face_crops, late_results, ...
        self.tracks = Tracks()
        self.encodings = c.encoding.cache()
        self.encode_counts: Counter = Counter({ENCODED: 0, REUSED: 0, TOO_SMALL: 0})  # faces, as Chain.encode_counts
        self._pending: dict[int, _Pending] = {}
        self._next_id = 0
        self._people: dict[int, bool] = {}  # UAV -> its last detected frame had people (its next frames go first)
        self._seen: dict[tuple[int, int], _Seen] = {}

    # ------------------------------------------------------------------ inputs
    def frame(self, msg: codec.CameraFrame) -> None:
        """A camera frame: queued for detection (frames of a UAV that had people in view go first)."""
        self.totals["frames_in"] += 1
        job = codec.PerceptionJob(schema=codec.SCHEMA_VERSION, stage="detect", frame=msg)
        self._offer("detect", msg.uav_id, _Work(job, msg), self._people.get(msg.uav_id, False))

    def ready(self, stage: str, replica: str, credits: int) -> None:
        """A replica is up with ``credits`` slots (announced again every few seconds; idempotent)."""
        self.replicas[stage].announce(replica, credits)

    def gone(self, stage: str, replica: str) -> None:
        """A replica's liveliness token vanished: forget it and queue its in-flight jobs again."""
        self.replicas[stage].announce(replica, 0)
        for job_id in [j for j, p in self._pending.items() if p.stage == stage and p.replica == replica]:
            self._requeue(job_id)

    def result(self, msg: codec.PerceptionResult) -> list[codec.Sighting]:
        """A worker's answer: the next stage's job and/or the sightings it completes."""
        pending = self._pending.pop(msg.job_id, None)
        if pending is None or pending.stage != msg.stage:
            self.totals["late_results"] += 1  # answered after a requeue, or for a previous manager
            return []
        self.replicas[msg.stage].done(pending.replica)
        counts, error, found = self.counts[msg.stage], msg.error, None
        if msg.stage == "detect" and not error:
            try:
                found = Persons.from_msg(msg.persons)
            except ValueError as err:  # a detector answering in a shape this manager cannot use: a failed job
                error = str(err)
        if error:
            counts["failed"] += 1
            self.totals["bad_frames"] += 1
            return []
        counts["done"] += 1
        self.busy[msg.stage].add(msg.busy_ms)
        work = pending.work
        if found is not None:
            return self._detected(work.meta, found)
        if msg.stage == "face":
            return self._faced(work, msg.faces)
        return self._described(work, msg.described)

    def expire(self) -> int:
        """Queue again the jobs unanswered for ``job_timeout_s``; how many."""
        now = self.clock()
        old = [j for j, p in self._pending.items() if now - p.sent_at >= self.cfg.job_timeout_s]
        for job_id in old:
            self._requeue(job_id)
        return len(old)

    # ------------------------------------------------------------------ outputs
    def dispatch(self) -> list[tuple[str, str, codec.PerceptionJob]]:
        """``(stage, replica, job)`` for every job that has a free replica now, later stages first (they
        finish work already paid for)."""
        out = []
        for stage in reversed(STAGES):
            q, d = self.queues[stage], self.replicas[stage]
            while len(q):
                replica = d.pick()
                if replica is None:
                    break
                item = q.take()
                self.wait[stage].add((self.clock() - item.queued_at) * 1e3)
                self._next_id += 1
                work = item.payload
                work.job.job_id = self._next_id
                self._pending[self._next_id] = _Pending(stage, replica, work, item.source, item.urgent, self.clock())
                out.append((stage, str(replica), work.job))
        return out

    def stats(self) -> codec.PerceptionStats:
        stages = []
        for s in STAGES:
            c, w, b = self.counts[s], self.wait[s].summary(), self.busy[s].summary()
            stages.append(codec.PerceptionStats.Stage(
                stage=s, depth=len(self.queues[s]), replicas=len(self.replicas[s].capacity),
                in_flight=sum(1 for p in self._pending.values() if p.stage == s), done=c["done"],
                dropped=sum(self.queues[s].drops.values()), failed=c["failed"], requeued=c["requeued"],
                wait_p50_ms=w["p50_ms"], wait_p99_ms=w["p99_ms"], busy_p50_ms=b["p50_ms"], busy_p99_ms=b["p99_ms"]))
        t = self.totals
        return codec.PerceptionStats(schema=codec.SCHEMA_VERSION, frames_in=t["frames_in"], sightings=t["sightings"],
                                     bad_frames=t["bad_frames"], stages=stages, bad_face_crops=t["bad_face_crops"])

    # ------------------------------------------------------------------ stages
    def _offer(self, stage: str, uav: int, work: _Work, urgent: bool) -> None:
        self.queues[stage].offer(uav, work, urgent)  # a dropped job is counted by the queue and forgotten

    def _requeue(self, job_id: int) -> None:
        p = self._pending.pop(job_id)
        self.replicas[p.stage].done(p.replica)
        self.counts[p.stage]["requeued"] += 1
        self._offer(p.stage, p.source, p.work, p.urgent)

    def _detected(self, frame: codec.CameraFrame, found: Persons) -> list[codec.Sighting]:
        self._people[frame.uav_id] = len(found) > 0
        if not len(found):
            return []
        persons = self.tracks.update(frame.uav_id, found).to_msg(frame.tick, frame.uav_id)
        job = codec.PerceptionJob(schema=codec.SCHEMA_VERSION, stage="face", frame=frame, persons=persons)
        self._offer("face", frame.uav_id, _Work(job, frame), True)
        return []

    def _faced(self, work: _Work, faces: codec.FaceCrops) -> list[codec.Sighting]:
        """Sightings of the persons without a face now; the faces go on to be described."""
        frame, found = work.meta, Persons.from_msg(work.job.persons)
        ground = view_of(frame).feet(found.boxes.astype(np.float64))
        owner = [_person_of(f, found) for f in faces.faces]  # each face's person (index into found), or None
        with_face = {f.track_id for f in faces.faces if f.track_id}
        untracked_faced = {i for f, i in zip(faces.faces, owner, strict=True) if not f.track_id and i is not None}
        out = []
        for i, (track, conf, (gx, gy)) in enumerate(zip(found.track_id.tolist(), found.confidence.tolist(),
                                                       ground.tolist(), strict=True)):
            if track:
                if track not in with_face and self._due(frame.uav_id, track, frame.time_s, False):
                    out.append(_sighting(frame, track, gx, gy, conf))
            elif conf >= self.cfg.untracked_conf and i not in untracked_faced:  # else describe reports it
                out.append(_sighting(frame, 0, gx, gy, conf, suffix=f"u{i}"))
        rule = self.cfg.encoding
        for f, i in zip(faces.faces, owner, strict=True):  # every face at its person's ground position, tracked or not
            box = (f.x0, f.y0, f.x1, f.y1)
            if i is None:  # no person box overlaps it: the ground under the face itself
                f.ground_x, f.ground_y = view_of(frame).feet(np.array([box], np.float64))[0]
            else:
                f.ground_x, f.ground_y = ground[i].tolist()
                f.confidence = float(found.confidence[i])
            what = rule.decide(box, (frame.uav_id, f.track_id), self.encodings)
            self.encode_counts[what] += 1
            f.encode = what == ENCODED
        if faces.faces:
            faces.tick, faces.uav_id = frame.tick, frame.uav_id
            faces.schema = codec.SCHEMA_VERSION
            nxt = codec.PerceptionJob(schema=codec.SCHEMA_VERSION, stage="describe", faces=faces)
            self._offer("describe", frame.uav_id, _Work(nxt, _meta(frame)), True)
        self.totals["sightings"] += len(out)
        return out

    def _described(self, work: _Work, described: list) -> list[codec.Sighting]:
        faces, frame, out = work.job.faces, work.meta, []
        by_track = {d.track_id: d for d in described}
        for i, f in enumerate(faces.faces):
            d = by_track.get(f.track_id) if f.track_id else (described[i] if i < len(described) else None)
            if d is None:
                continue
            key = (frame.uav_id, f.track_id)
            if d.encoding:
                self.encodings.put(key, np.asarray(d.encoding, np.float32), EncodingRule.side((f.x0, f.y0, f.x1, f.y1)))
            if f.track_id and not self._due(frame.uav_id, f.track_id, frame.time_s, True) and not d.encoding:
                continue  # a face of this track was reported within resend_s and nothing new came
            s = _sighting(frame, f.track_id, f.ground_x, f.ground_y, f.confidence,
                          suffix="" if f.track_id else f"f{i}")
            s.emotion_scores.extend(d.emotion_scores)
            s.encoding.extend(d.encoding)
            if d.face_jpeg:  # the face's thumbnail rides along; a bad one is dropped, the sighting still goes
                if codec.face_jpeg_problem(d.face_jpeg) is None:
                    s.face_jpeg = d.face_jpeg
                else:
                    self.totals["bad_face_crops"] += 1
            out.append(s)
        self.totals["sightings"] += len(out)
        return out

    def _due(self, uav: int, track: int, time_s: float, face: bool) -> bool:
        """Whether (uav, track) should be reported now (see the module docstring), and note it if so."""
        seen = self._seen.get((uav, track))
        if seen is not None and time_s - seen.time_s < self.cfg.resend_s and (seen.face or not face):
            return False
        self._seen[(uav, track)] = _Seen(time_s, face or (seen.face if seen else False))
        return True


def _person_of(f: Any, found: Persons) -> int | None:
    """Index of the person a face belongs to (faces carry no person index): the one of its track; for an untracked
    face the first untracked person whose box holds it, else the untracked one whose box overlaps it most (a face
    cut a little past its person's box is still that person's); None when there is none."""
    if f.track_id:
        hits = np.flatnonzero(found.track_id == f.track_id)
        return int(hits[0]) if hits.size else None
    untracked = np.flatnonzero(found.track_id == 0)
    b = found.boxes[untracked].astype(np.float64)
    holds = (b[:, 0] <= f.x0) & (f.x1 <= b[:, 2]) & (b[:, 1] <= f.y0) & (f.y1 <= b[:, 3])
    if holds.any():
        return int(untracked[np.argmax(holds)])
    overlap = (np.clip(np.minimum(b[:, 2], f.x1) - np.maximum(b[:, 0], f.x0), 0, None)
               * np.clip(np.minimum(b[:, 3], f.y1) - np.maximum(b[:, 1], f.y0), 0, None))
    return int(untracked[np.argmax(overlap)]) if overlap.size and overlap.max() > 0 else None


def view_of(frame: codec.CameraFrame) -> GroundView:
    """The ground a frame shows, from the pose and view width the env sent with it."""
    return GroundView(cx=frame.x + 0.5, cy=frame.y + 0.5, view_cells=frame.view_cells, width=frame.width,
                      height=frame.height)


def _meta(frame: codec.CameraFrame) -> codec.CameraFrame:
    """The frame without its JPEG: what the describe stage's sightings need (tick, UAV, time)."""
    meta = codec.CameraFrame()
    meta.CopyFrom(frame)
    meta.jpeg = b""
    return meta


def _sighting(frame: codec.CameraFrame, track: int, x: float, y: float, confidence: float,
              suffix: str = "") -> codec.Sighting:
    return codec.Sighting(schema=codec.SCHEMA_VERSION, write_id=f"p-{frame.uav_id}-{frame.tick}-{track}{suffix}",
                          uav_id=frame.uav_id, tick=frame.tick, time_s=frame.time_s, x=float(x), y=float(y),
                          confidence=float(min(max(confidence, 0.0), 1.0)), track_id=track)
