"""``Persons``: the persons of one frame, the one form they take in code on every path.

The detector (``detector.py``) makes it, the tracker fills its ids, the manager and the workers of the bus pipeline
pass it on as a ``PersonBoxes`` message only through ``to_msg`` / ``from_msg``, and the file chain (``chain.py``)
reads its rows. Modelled on supervision's ``Detections``: one type that checks itself when built and indexes like
its arrays, instead of numpy -> proto -> numpy by hand wherever persons cross a boundary.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.common import codec

N_KEYPOINTS = 17  # COCO's, in YOLO11n-pose's order


@dataclass
class Persons:
    """The persons in one frame: ``boxes`` (P,4) float32 xyxy px, ``confidence`` (P,) float32,
    ``keypoints`` (P,17,3) float32 (x, y, conf) in image px, ``track_id`` (P,) int64 (0 = untracked).
    Row i of every array is the same person.

    The one form persons take in code, on every path: the detector makes it, the tracker fills its ids, and it
    crosses the bus as a ``PersonBoxes`` message only through ``to_msg`` / ``from_msg`` (exact both ways: the
    message holds the same float32 values). Like supervision's ``Detections`` it checks itself when built
    (shapes agree, values finite, corners in order, ids >= 0: ValueError with the reason; arrays of the right
    dtype are kept, not copied) and indexes like its arrays: ``persons[i]``, a slice or a boolean mask gives a
    ``Persons`` of those rows."""

    boxes: np.ndarray
    confidence: np.ndarray
    keypoints: np.ndarray
    track_id: np.ndarray

    def __post_init__(self) -> None:
        ids = np.asarray(self.track_id)
        if ids.size and not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"track_id must be integers, got {ids.dtype}")
        self.boxes = np.asarray(self.boxes, np.float32)
        self.confidence = np.asarray(self.confidence, np.float32)
        self.keypoints = np.asarray(self.keypoints, np.float32)
        self.track_id = ids.astype(np.int64, copy=False)
        if self.boxes.ndim != 2 or self.boxes.shape[1] != 4:
            raise ValueError(f"boxes must be (P, 4) x0, y0, x1, y1, got shape {self.boxes.shape}")
        n = len(self.boxes)
        for name, shape in (("confidence", (n,)), ("keypoints", (n, N_KEYPOINTS, 3)), ("track_id", (n,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must be {shape} for {n} boxes, got shape {getattr(self, name).shape}")
        for name in ("boxes", "confidence", "keypoints"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"{name} contain NaN or inf")
        bad = np.flatnonzero((self.boxes[:, 2] < self.boxes[:, 0]) | (self.boxes[:, 3] < self.boxes[:, 1]))
        if bad.size:
            raise ValueError(f"box {int(bad[0])} has its corners out of order: {self.boxes[bad[0]].tolist()}")
        if (self.track_id < 0).any():
            raise ValueError(f"track ids must be >= 0 (0 = untracked), got {int(self.track_id.min())}")

    @classmethod
    def empty(cls) -> Persons:
        return cls(
            np.zeros((0, 4), np.float32),
            np.zeros(0, np.float32),
            np.zeros((0, N_KEYPOINTS, 3), np.float32),
            np.zeros(0, np.int64),
        )

    def __len__(self) -> int:
        return len(self.boxes)

    def __getitem__(self, index: int | slice | Sequence[int] | np.ndarray) -> Persons:
        """The persons at ``index`` (an int, a slice, int indices or a boolean mask of length P), as a Persons:
        an int gives one row, not a scalar (IndexError when out of range, as numpy's)."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        if isinstance(index, np.ndarray) and index.dtype == bool and index.shape != (len(self),):
            raise IndexError(f"a boolean mask must be ({len(self)},), got shape {index.shape}")
        return Persons(self.boxes[index], self.confidence[index], self.keypoints[index], self.track_id[index])

    @classmethod
    def from_msg(cls, msg: codec.PersonBoxes) -> Persons:
        """The persons of a bus message. A person without keypoints (a model with no pose head) gets zeros, i.e.
        unknown; any count but none or 17 (x, y, score) triples is a ValueError, like the checks above."""
        n = len(msg.persons)
        kps = np.zeros((n, N_KEYPOINTS, 3), np.float32)
        for i, p in enumerate(msg.persons):
            if len(p.keypoints) == N_KEYPOINTS * 3:
                kps[i] = np.asarray(p.keypoints, np.float32).reshape(N_KEYPOINTS, 3)
            elif len(p.keypoints):
                raise ValueError(f"person {i} (track {p.track_id}): {len(p.keypoints)} keypoint values, "
                                 f"not {N_KEYPOINTS} (x, y, score) triples or none")
        return cls(np.array([[p.x0, p.y0, p.x1, p.y1] for p in msg.persons], np.float32).reshape(n, 4),
                   np.array([p.confidence for p in msg.persons], np.float32).reshape(n), kps,
                   np.array([p.track_id for p in msg.persons], np.int64).reshape(n))

    def to_msg(self, tick: int = 0, uav_id: int = 0) -> codec.PersonBoxes:
        """These persons as the bus message of frame (``tick``, ``uav_id``), track ids and keypoints included."""
        return codec.PersonBoxes(schema=codec.SCHEMA_VERSION, tick=tick, uav_id=uav_id, persons=[
            codec.PersonBoxes.Person(track_id=t, x0=b[0], y0=b[1], x1=b[2], y1=b[3], confidence=c, keypoints=k)
            for b, c, k, t in zip(self.boxes.tolist(), self.confidence.tolist(),
                                  self.keypoints.reshape(len(self), N_KEYPOINTS * 3).tolist(), self.track_id.tolist(),
                                  strict=True)])
