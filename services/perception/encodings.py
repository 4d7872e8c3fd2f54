"""128-d face encodings for re-identifying survivors across drones and passes (dlib ResNet).

The same pipeline as the ``face_recognition`` package, without depending on it: dlib's 5-point
landmark model aligns the face in its box, then ``dlib_face_recognition_resnet_model_v1`` maps the
aligned 150x150 chip to a 128-d vector; two vectors of one person are usually within 0.6 (euclidean).
Both model files ship inside the ``face_recognition_models`` wheel and are found without importing
that package (its ``__init__`` imports the deprecated ``pkg_resources``). The 5-point model, not the
68-point one, because it is what ``face_recognition`` uses for encodings, is 10x smaller (9 MB) and aligns
just as well for the descriptor (which only needs eye corners and nose).
"""

from __future__ import annotations

import importlib.util
import math
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.common.config import check, setting

MODELS_PACKAGE = "face_recognition_models"
LANDMARKS_FILE = "shape_predictor_5_face_landmarks.dat"
RESNET_FILE = "dlib_face_recognition_resnet_model_v1.dat"
MATCH_THRESHOLD = 0.6  # dlib's: 99.38% on LFW at this distance
ENCODING_DIM = 128


@dataclass(frozen=True)
class EncoderConfig:
    """``jitters``: how many randomly jittered copies of each chip are encoded and averaged.

    1 is the fast default; 10 makes encodings a little more stable (lower same-person distance) and
    costs 10x the time, which a drone's CPU cannot afford per frame.
    """

    jitters: int = 1

    def __post_init__(self) -> None:
        if self.jitters < 0:
            raise ValueError(f"jitters must be >= 0, got {self.jitters}")


def model_path(name: str) -> Path:
    """Path of a model file inside the ``face_recognition_models`` wheel, located without importing it."""
    spec = importlib.util.find_spec(MODELS_PACKAGE)
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError(f"package {MODELS_PACKAGE!r} is not installed (it holds {name})")
    path = Path(next(iter(spec.submodule_search_locations))) / "models" / name
    if not path.is_file():
        raise FileNotFoundError(f"model file missing from {MODELS_PACKAGE}: {path}")
    return path


def clip_boxes(boxes: np.ndarray, image_shape: tuple[int, int]) -> np.ndarray:
    """Face boxes (F, 4) x0, y0, x1, y1 clipped to the image, as int. Pure.

    A box that merely overlaps an edge is clipped (a face at the frame border is still a face); one
    outside the image or degenerate (under 2 px a side once clipped) is a ValueError, because
    encoding it would give a vector that matches nobody, silently.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.size == 0:
        return np.zeros((0, 4), dtype=np.int64)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"face boxes must be (F, 4) x0, y0, x1, y1, got shape {boxes.shape}")
    if not np.isfinite(boxes).all():
        raise ValueError("face boxes contain NaN or inf")
    h, w = image_shape[:2]
    out = np.rint(np.clip(boxes, [0, 0, 0, 0], [w, h, w, h])).astype(np.int64)
    for raw, b in zip(boxes, out, strict=True):
        if raw[2] <= 0 or raw[3] <= 0 or raw[0] >= w or raw[1] >= h:
            raise ValueError(f"face box {raw.tolist()} lies outside the {w}x{h} image")
        if b[2] - b[0] < 2 or b[3] - b[1] < 2:
            raise ValueError(f"face box {raw.tolist()} is degenerate (under 2 px a side once clipped to {w}x{h})")
    return out


def _rgb(image: np.ndarray) -> np.ndarray:
    """BGR (or grey) uint8 -> contiguous RGB uint8, which dlib needs; ValueError with the reason."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise ValueError(f"image must be a uint8 numpy array, got {getattr(image, 'dtype', type(image))}")
    if image.ndim == 2:
        image = image[:, :, None].repeat(3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) BGR or (H, W) grey, got shape {image.shape}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"image is empty: shape {image.shape}")
    return np.ascontiguousarray(image[:, :, ::-1])


class FaceEncoder:
    """dlib landmarks + ResNet descriptor; loads both models once (~1 s), then ~0.1 s a face on a CPU."""

    def __init__(self, cfg: EncoderConfig = EncoderConfig()) -> None:  # noqa: B008 (frozen, so a shared default is safe)
        import dlib  # here, not at the top: the encoding rule and cache below are used where no model loads

        self.cfg = cfg
        self._dlib = dlib
        self._landmarks = dlib.shape_predictor(str(model_path(LANDMARKS_FILE)))
        self._resnet = dlib.face_recognition_model_v1(str(model_path(RESNET_FILE)))

    def encode(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """(F, 128) float32 encodings of the faces in ``boxes`` (F, 4) on a BGR uint8 image.

        All faces of a frame go to dlib in one call (its batch overload), which saves the per-call
        overhead but not the per-face network pass.
        """
        rgb = _rgb(image)
        clipped = clip_boxes(boxes, rgb.shape[:2])
        if len(clipped) == 0:
            return np.zeros((0, ENCODING_DIM), dtype=np.float32)
        dlib = self._dlib
        shapes = dlib.full_object_detections()
        for x0, y0, x1, y1 in clipped.tolist():
            # dlib rectangles are inclusive of right/bottom, our boxes exclusive.
            shapes.append(self._landmarks(rgb, dlib.rectangle(x0, y0, x1 - 1, y1 - 1)))
        vectors = self._resnet.compute_face_descriptor(rgb, shapes, self.cfg.jitters)
        return np.asarray([np.asarray(v) for v in vectors], dtype=np.float32).reshape(-1, ENCODING_DIM)


def distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance between encodings, broadcast over leading axes: (128,) vs (N, 128) -> (N,).

    Below ``MATCH_THRESHOLD`` (0.6) is the same person by dlib's calibration; lower it to trade
    missed re-identifications for fewer false merges of two survivors.
    """
    a, b = np.asarray(a, dtype=np.float32), np.asarray(b, dtype=np.float32)
    if a.shape[-1] != ENCODING_DIM or b.shape[-1] != ENCODING_DIM:
        raise ValueError(f"encodings must end in {ENCODING_DIM}, got {a.shape} and {b.shape}")
    return np.linalg.norm(a - b, axis=-1)


class TrackEncodings:
    """Encode a tracked face once, again only when a clearly better (larger) view of it comes, or after ``refresh``
    frames.

    Why: the dlib encoding (~0.1 s a face on these CPUs) is the chain's slowest stage; with three faces in view
    it alone would hold a stream under 4 frames/s. A face that ByteTrack keeps under one track id is the same
    person from frame to frame, so its encoding is reused. What it trades: a cached vector comes from an earlier,
    slightly different view; a larger view (``face_side_px >= grow`` x the side it was encoded at: more pixels
    for the 150x150 chip) re-encodes because re-identification gets better with it, and every ``refresh`` frames
    of a track re-encode anyway, so an id switch (the tracker moving an id onto someone else) is corrected within
    ``refresh`` frames instead of never.

    Keys are ``(uav_id, track_id)``; a ``track_id`` of 0 (untracked, ``key[-1] == 0``) is never cached, so
    ``need`` is always True for it and ``put`` ignores it. Frame counting is folded into ``need``: each call for a
    cached key is one more frame of that track (call it once per face per frame; there is no separate ``tick``).
    At most ``max_tracks`` keys are kept, the least recently used dropped first (tracks that ended are never
    asked for again and age out). Not thread-safe, like the chain that owns it.
    """

    def __init__(self, refresh: int = 30, grow: float = 1.3, max_tracks: int = 4096) -> None:
        if not isinstance(refresh, (int, np.integer)) or refresh < 1:
            raise ValueError(f"refresh must be an int >= 1 (frames), got {refresh!r}")
        if not (isinstance(grow, (int, float, np.integer, np.floating)) and math.isfinite(grow) and grow >= 1.0):
            raise ValueError(f"grow must be a finite number >= 1, got {grow!r}")
        if not isinstance(max_tracks, (int, np.integer)) or max_tracks < 1:
            raise ValueError(f"max_tracks must be an int >= 1, got {max_tracks!r}")
        self.refresh, self.grow, self.max_tracks = int(refresh), float(grow), int(max_tracks)
        # key -> [encoding (128,) float32, side it was encoded at (px), frames since]
        self._entries: OrderedDict[Hashable, list] = OrderedDict()

    @staticmethod
    def _untracked(key: Hashable) -> bool:
        return isinstance(key, tuple) and len(key) > 0 and key[-1] == 0

    @staticmethod
    def _side(face_side_px: float) -> float:
        side = float(face_side_px)
        if not (math.isfinite(side) and side >= 0):
            raise ValueError(f"face_side_px must be a finite number >= 0, got {face_side_px!r}")
        return side

    def need(self, key: Hashable, face_side_px: float) -> bool:
        """Whether this face must be encoded now: untracked, never encoded, ``refresh`` frames since its
        encoding, or seen ``grow`` times larger than then. Counts one frame for a cached key."""
        side = self._side(face_side_px)
        if self._untracked(key) or key not in self._entries:
            return True
        entry = self._entries[key]
        self._entries.move_to_end(key)
        entry[2] += 1
        return entry[2] >= self.refresh or side >= self.grow * entry[1]

    def put(self, key: Hashable, encoding: np.ndarray, face_side_px: float) -> None:
        """Store a fresh encoding of the face, seen ``face_side_px`` across; it replaces the old one (a
        refresh's newer, maybe smaller, view wins: after an id switch the newer face is the right one)."""
        side = self._side(face_side_px)
        vector = np.asarray(encoding, dtype=np.float32)
        if vector.shape != (ENCODING_DIM,):
            raise ValueError(f"encoding must be ({ENCODING_DIM},), got shape {vector.shape}")
        if self._untracked(key):
            return
        self._entries[key] = [vector.copy(), side, 0]
        self._entries.move_to_end(key)
        while len(self._entries) > self.max_tracks:
            self._entries.popitem(last=False)

    def get(self, key: Hashable) -> np.ndarray | None:
        """The cached (128,) encoding of this track, or None (untracked, never encoded, or evicted)."""
        entry = self._entries.get(key)
        if entry is None:
            return None
        self._entries.move_to_end(key)
        return entry[0]

    def forget(self, uav_id: Hashable) -> int:
        """Drop every track of one UAV (its tracker restarted: its ids will be reused for other people);
        returns how many were dropped."""
        gone = [k for k in self._entries if isinstance(k, tuple) and len(k) > 1 and k[0] == uav_id]
        for k in gone:
            del self._entries[k]
        return len(gone)

    def __len__(self) -> int:
        return len(self._entries)


ENCODED, REUSED, TOO_SMALL = "encoded", "reused", "too_small"


@dataclass(frozen=True)
class EncodingRule:
    """Which faces get a 128-d encoding: one rule for ``dreus perceive`` (``chain.Chain``) and the bus (the
    manager in ``pipeline.Pipeline`` decides, the describe workers encode), so both give a frame the same
    encodings.

    A face's size is ``side``: the geometric mean of its box sides, sqrt(w * h), in px. Faces under ``min_px`` get
    emotion scores but no encoding. The face stage finds faces down to ~10 px (it enlarges small head regions for
    the cascade), but dlib aligns a 150 px chip: from under 24 px (the cascade's own smallest window) it is mostly
    interpolation, matches nobody reliably, and still costs the full ~90 ms; on the rendered frames every face
    seen from the lowest altitude is 32-46 px and every one from higher up 10-15 px, so 24 px loses no useful
    encoding. 0 encodes all. On a stream a tracked face is encoded once and then reused (``TrackEncodings``),
    again after ``refresh`` frames of its track or when seen ``grow`` times larger; at most ``max_tracks`` tracks
    are kept. Lower refresh: faster recovery from a tracker's id switch, more dlib time."""

    min_px: float = setting(24.0, 0.0, 10_000.0, doc="faces smaller than this (px, sqrt(w*h)) get no encoding")
    refresh: int = setting(30, 1, 1_000_000, doc="frames of a track before its face is encoded again")
    grow: float = setting(1.3, 1.0, 1000.0, doc="a tracked face seen this many times larger is encoded again")
    max_tracks: int = setting(4096, 1, 10_000_000, doc="tracks whose encoding is kept (least recently used dropped)")

    def __post_init__(self) -> None:
        check(self)

    @staticmethod
    def side(face: Any) -> float:
        """The size of a face box (x0, y0, x1, y1) in px: sqrt(w * h), 0 for an empty box."""
        x0, y0, x1, y1 = (float(v) for v in face)
        return math.sqrt(max(x1 - x0, 0.0) * max(y1 - y0, 0.0))

    def cache(self) -> TrackEncodings:
        """An empty per-track cache with this rule's refresh, grow and size (one per chain or manager)."""
        return TrackEncodings(self.refresh, self.grow, self.max_tracks)

    def decide(self, face: Any, key: Hashable, cache: TrackEncodings | None) -> str:
        """What to do with one face now: ``TOO_SMALL`` (no encoding), ``ENCODED`` (run dlib on it) or ``REUSED``
        (its track's cached encoding stands). ``cache`` None (a photo): every face big enough is encoded. Counts
        one frame of the track in the cache (``TrackEncodings.need``), so call it once per face per frame."""
        side = self.side(face)
        if side < self.min_px:
            return TOO_SMALL
        return ENCODED if cache is None or cache.need(key, side) else REUSED
