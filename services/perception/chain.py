"""The perception chain on one frame: persons -> faces -> emotion + encoding, without the bus.

Why a separate composition: the bus workers split these stages across processes, but a person
checking the models on a photo or a clip (``dreus perceive``) needs them in one call, with the same
settings and the same order (keypoint-guided faces first, so emotion and encoding only see faces the
pose model vouches for). Each stage's wall time is kept in ``Chain.timings_ms`` after every call, so
the CLI can report where a frame's time goes without re-running anything.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import cv2
import numpy as np

from services.common.codec import EMOTIONS
from services.perception.detector import DetectorConfig, PersonDetector, Tracks, check_image
from services.perception.encodings import ENCODED, REUSED, TOO_SMALL, EncodingRule
from services.perception.persons import Persons


@dataclass(frozen=True)
class ChainConfig:
    """``threads``: torch CPU threads for the detector and the emotion net (one process-wide setting);
    ``encode``: compute 128-d face encodings (dlib, ~0.1 s a face, the slowest stage: off when only
    counting people); ``detector``: YOLO settings (its own ``threads`` is overridden by ``threads``);
    ``encoding``: which faces are encoded and how long a track's encoding is reused (``EncodingRule``, the same
    rule as the bus's manager: faces under 24 px get none, a tracked face is encoded again after 30 frames or
    when seen 1.3 times larger)."""

    threads: int = 2
    encode: bool = True
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    encoding: EncodingRule = field(default_factory=EncodingRule)

    def __post_init__(self) -> None:
        if not 1 <= self.threads <= 256:
            raise ValueError(f"threads must be in [1, 256], got {self.threads}")
        if not isinstance(self.encoding, EncodingRule):
            raise ValueError(f"encoding must be an EncodingRule, got {type(self.encoding).__name__}")


@dataclass
class Person:
    """One person in a frame, JSON-ready (plain lists and floats). ``box`` xyxy px; ``confidence`` YOLO's,
    None for a face-only person from ``Chain.run_photo``; ``track_id`` 0 when untracked; ``face`` xyxy int px
    or None; ``emotion`` scores in ``EMOTIONS`` order (None without a face); ``encoding`` 128 floats or None;
    ``face_jpeg`` the face's small thumbnail (``thumbnail.face_jpeg``, what a sighting carries), left out of
    ``to_dict`` (bytes, and personal data: a JSON report of a photo does not need it)."""

    box: list[float]
    confidence: float | None
    track_id: int
    face: list[int] | None = None
    emotion: dict[str, float] | None = None
    emotion_top: str | None = None
    encoding: list[float] | None = None
    face_jpeg: bytes | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        del out["face_jpeg"]
        return out


class Chain:
    """All perception stages, built once (model loads take ~1-2 s); not thread-safe (one per worker)."""

    def __init__(self, cfg: ChainConfig = ChainConfig()) -> None:  # noqa: B008 (frozen, so a shared default is safe)
        from dataclasses import replace

        from services.perception.emotion import EmotionClassifier, EmotionConfig
        from services.perception.faces import FaceDetector

        self.cfg = cfg
        self.detector = PersonDetector(replace(cfg.detector, threads=cfg.threads))
        self.faces = FaceDetector()
        self.emotions = EmotionClassifier(EmotionConfig(threads=cfg.threads))
        self.encoder = None
        if cfg.encode:
            from services.perception.encodings import FaceEncoder

            self.encoder = FaceEncoder()
        self.tracks = Tracks()
        self.encodings = cfg.encoding.cache()
        self.timings_ms: dict[str, float] = {}
        #: faces encoded by dlib, given a tracked face's cached encoding, or left without one (under
        #: ``encoding.min_px``), since construction
        self.encode_counts: dict[str, int] = {ENCODED: 0, REUSED: 0, TOO_SMALL: 0}

    def _timed(self, stage: str, t0: float) -> float:
        now = time.perf_counter()
        self.timings_ms[stage] = round((now - t0) * 1e3, 2)
        return now

    def _describe(self, image: np.ndarray, persons: list[Person], t: float, uav_id: int | None = None) -> list[Person]:
        """Fill emotion (and encoding) for the persons that have a face; time both stages."""
        from services.perception.emotion import crop_face
        from services.perception.thumbnail import face_jpeg

        with_face = [p for p in persons if p.face is not None]
        for p in with_face:  # the bus's describe stage cuts the same pixels from its crop: the same bytes
            p.face_jpeg = face_jpeg(image, p.face)
        if with_face:
            # crop_face wants (x, y, w, h) and adds fer's margin: the net was trained on loose crops
            crops = [crop_face(image, (f[0], f[1], f[2] - f[0], f[3] - f[1])) for f in (p.face for p in with_face)]
            probs = self.emotions.predict(crops)
            for p, row in zip(with_face, probs, strict=True):
                p.emotion = {name: round(float(v), 4) for name, v in zip(EMOTIONS, row, strict=True)}
                p.emotion_top = EMOTIONS[int(row.argmax())]
        t = self._timed("emotion", t)
        if self.encoder is not None:
            if with_face:
                self._encode(image, with_face, uav_id)
            self._timed("encoding", t)
        return persons

    def _encode(self, image: np.ndarray, with_face: list[Person], uav_id: int | None) -> None:
        """Encodings for the faced persons as ``cfg.encoding`` decides (``EncodingRule.decide``): on a photo every
        face big enough; on a stream (``uav_id``) only the tracked faces the cache says need it (new, clearly
        larger, or due for a refresh), the rest from the cache. One dlib call for all faces to encode."""
        assert self.encoder is not None
        cache = None if uav_id is None else self.encodings
        decided = [(p, self.cfg.encoding.decide(p.face, (uav_id, p.track_id), cache)) for p in with_face]
        for _, what in decided:
            self.encode_counts[what] += 1
        todo = [p for p, what in decided if what == ENCODED]
        if todo:
            vectors = self.encoder.encode(image, np.array([p.face for p in todo]))
            for p, v in zip(todo, vectors, strict=True):
                p.encoding = [round(float(x), 6) for x in v]
                if uav_id is not None:
                    self.encodings.put((uav_id, p.track_id), v, EncodingRule.side(p.face))
        for p in (p for p, what in decided if what == REUSED):
            cached = self.encodings.get((uav_id, p.track_id))
            assert cached is not None  # need() is False only for a cached key
            p.encoding = [round(float(x), 6) for x in cached]

    def run(self, image: np.ndarray, uav_id: int | None = None) -> list[Person]:
        """The persons in one BGR uint8 frame, with face, emotion and encoding where a face was found.

        With ``uav_id`` the detections go through that UAV's ByteTrack, so a clip's frames passed in order
        keep their track ids, and a tracked face is encoded once and then reused (``TrackEncodings``): what keeps a
        stream with faces in view at >= 10 frames/s. Without it every ``track_id`` is 0 (a single photo has nothing
        to track) and every face is encoded.
        """
        check_image(image)
        self.timings_ms = {}
        t = time.perf_counter()
        found = self.detector.detect(image)
        if uav_id is not None:
            found = self.tracks.update(uav_id, found)
        t = self._timed("detect", t)
        persons = self._with_faces(image, found)
        return self._describe(image, persons, time.perf_counter(), uav_id)

    def _with_faces(self, image: np.ndarray, found: Persons) -> list[Person]:
        t = time.perf_counter()
        faces = self.faces.in_people(image, found.boxes, found.keypoints)
        persons = [
            Person([round(float(v), 1) for v in found.boxes[i]], round(float(found.confidence[i]), 4),
                   int(found.track_id[i]), None if faces[i] is None else [int(v) for v in faces[i]])
            for i in range(len(found))
        ]
        self._timed("faces", t)
        return persons

    def run_photo(self, image: np.ndarray) -> list[Person]:
        """Like ``run`` (untracked), with a fallback for portraits: when YOLO finds no person (a head filling
        the frame has no body for it to see) but the whole-image face cascade finds faces, each face becomes
        a person whose box is the face box and whose confidence is None (the cascade gives no score). The
        whole-image cascade is unfiltered by keypoints, hence only a fallback, never merged with YOLO's."""
        persons = self.run(image)
        if persons:
            return persons
        t = time.perf_counter()
        boxes = self.faces.detect(image)
        persons = [Person([float(v) for v in b], None, 0, [int(v) for v in b]) for b in boxes]
        t = self._timed("faces_whole_image", t)
        return self._describe(image, persons, t)

    def forget(self, uav_id: int) -> None:
        """Drop a stream's tracker (next clip starts with fresh ids) and its cached encodings (those ids will
        name other people)."""
        self.tracks.forget(uav_id)
        self.encodings.forget(uav_id)


def annotate(image: np.ndarray, persons: list[Person]) -> np.ndarray:
    """A copy of ``image`` with person boxes (green), track ids, face boxes (yellow) and top emotions drawn;
    a copy so the caller's frame (still needed for the next stage or frame) is never altered."""
    out = check_image(image).copy()
    scale = max(0.4, min(out.shape[:2]) / 900)
    thick = max(1, round(2 * scale))
    for p in persons:
        x0, y0, x1, y1 = (round(v) for v in p.box)
        cv2.rectangle(out, (x0, y0), (x1, y1), (0, 200, 0), thick)
        label = f"#{p.track_id}" if p.track_id else ""
        if p.confidence is not None:
            label = f"{label} {p.confidence:.2f}".strip()
        if label:
            cv2.putText(out, label, (x0 + 2, max(12, y0 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (0, 200, 0),
                        thick, cv2.LINE_AA)
        if p.face is not None:
            fx0, fy0, fx1, fy1 = p.face
            cv2.rectangle(out, (fx0, fy0), (fx1, fy1), (0, 220, 255), thick)
            if p.emotion_top and p.emotion:
                text = f"{p.emotion_top} {p.emotion[p.emotion_top]:.2f}"
                cv2.putText(out, text, (fx0, min(out.shape[0] - 4, fy1 + round(18 * scale))),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (0, 220, 255), thick, cv2.LINE_AA)
    return out
