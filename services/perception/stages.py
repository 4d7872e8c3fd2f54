"""What one perception worker does with a job: the model side of a stage, message in, message out.

A worker process holds the models of one stage and nothing about any UAV (the manager keeps the
trackers and the encoding cache, see ``pipeline.py``), so any replica can take any job. Bad input
(a corrupt or empty JPEG, a frame whose size is not what its header says, a frame over
``MAX_SIDE``, a face crop that does not decode) never raises out of :meth:`StageWorker.handle`: the
result carries the reason in ``error``, the manager counts it and the worker goes on with the next job.

Face crops travel to the describe stage with a margin around the face (``CROP_MARGIN`` of its side):
the emotion net was trained on loose crops (fer adds 10 px) and dlib's landmarks look just outside
the box, so a tight crop would change both results. They travel as PNG, lossless, so describe sees
the frame's own pixels and its emotion scores and encodings are the chain's (a quality-92 JPEG crop
moved an encoding by 0.06-0.19; the PNG is ~12 KB a face against ~3 KB). Where fer's crop passes the
frame's edge it pads with the frame's bottom-row grey, which the crop alone does not have: the face
stage sends it (``pad_grey``). Describe also returns each face's small JPEG thumbnail
(``Described.face_jpeg``, ``thumbnail.py``), cut from that crop, for the sighting and the rescue console.
"""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np

from services.common import codec
from services.perception.detector import DetectorConfig, decode_jpeg
from services.perception.persons import Persons

CROP_MARGIN = 0.5  # of the face side, on each side of the face in a crop


class StageWorker:
    """The models of one stage (loaded once, ~1-3 s) and the job -> result function."""

    def __init__(self, stage: str, threads: int = 2, detector: DetectorConfig | None = None) -> None:
        if stage not in codec.PERCEPTION_STAGES:
            raise ValueError(f"stage: {stage!r} is not one of {', '.join(codec.PERCEPTION_STAGES)}")
        self.stage = stage
        if stage == "detect":
            from dataclasses import replace

            from services.perception.detector import PersonDetector

            self.detector = PersonDetector(replace(detector or DetectorConfig(), threads=threads))
        elif stage == "face":
            from services.perception.faces import FaceDetector

            self.faces = FaceDetector()
        else:
            from services.perception.emotion import EmotionClassifier, EmotionConfig
            from services.perception.encodings import FaceEncoder

            self.emotions = EmotionClassifier(EmotionConfig(threads=threads))
            self.encoder = FaceEncoder()

    def handle(self, job: codec.PerceptionJob, replica: int = 0) -> codec.PerceptionResult:
        t0 = time.perf_counter()
        out = codec.PerceptionResult(schema=codec.SCHEMA_VERSION, job_id=job.job_id, stage=self.stage, replica=replica)
        if job.stage != self.stage:
            out.error = f"a {job.stage} job sent to a {self.stage} worker"
            return out
        try:
            if self.stage == "detect":
                out.persons.CopyFrom(self._detect(job.frame))
            elif self.stage == "face":
                out.faces.CopyFrom(self._face(job.frame, job.persons))
            else:
                out.described.extend(self._describe(job.faces))
        except ValueError as err:  # bad input: reported, counted by the manager; the worker goes on
            out.error = str(err)[:500]
        out.busy_ms = (time.perf_counter() - t0) * 1e3
        return out

    # ------------------------------------------------------------------ stages
    def _detect(self, frame: codec.CameraFrame) -> codec.PersonBoxes:
        return self.detector.detect(frame_image(frame)).to_msg(frame.tick, frame.uav_id)

    def _face(self, frame: codec.CameraFrame, persons: codec.PersonBoxes) -> codec.FaceCrops:
        image = frame_image(frame)
        out = codec.FaceCrops(schema=codec.SCHEMA_VERSION, tick=frame.tick, uav_id=frame.uav_id)
        found = Persons.from_msg(persons)  # the same float32 arrays the detector gave, as the chain uses them
        if not len(found):
            return out
        faces = self.faces.in_people(image, found.boxes, found.keypoints)
        pad = pad_grey(image)
        for track, conf, face in zip(found.track_id.tolist(), found.confidence.tolist(), faces, strict=True):
            if face is None:
                continue
            crop, (cx, cy) = crop_with_margin(image, face)
            out.faces.append(codec.FaceCrops.Face(
                track_id=track, image=encode_crop(crop), format=codec.FaceCrops.Face.PNG, x0=face[0], y0=face[1],
                x1=face[2], y1=face[3], crop_x0=cx, crop_y0=cy, confidence=conf, pad_grey=pad))
        return out

    def _describe(self, faces: codec.FaceCrops) -> list[codec.Described]:
        from services.perception.emotion import crop_face
        from services.perception.thumbnail import face_jpeg

        crops, boxes = [], []
        for f in faces.faces:
            crop = decode_crop(f)
            x0, y0 = round(f.x0 - f.crop_x0), round(f.y0 - f.crop_y0)
            box = np.array([x0, y0, x0 + round(f.x1 - f.x0), y0 + round(f.y1 - f.y0)], np.int64)
            if box[2] <= box[0] or box[3] <= box[1]:
                raise ValueError(f"track {f.track_id}: empty face box")
            crops.append(crop)
            boxes.append(box)
        probs = self.emotions.predict([crop_face(c, (b[0], b[1], b[2] - b[0], b[3] - b[1]), pad=f.pad_grey)
                                       for f, c, b in zip(faces.faces, crops, boxes, strict=True)])
        out = []
        for f, c, b, p in zip(faces.faces, crops, boxes, probs, strict=True):
            d = codec.Described(track_id=f.track_id, emotion_scores=p.tolist(), face_jpeg=face_jpeg(c, b) or b"")
            if f.encode:
                d.encoding.extend(self.encoder.encode(c, b[None])[0].tolist())
            out.append(d)
        return out


def frame_image(frame: codec.CameraFrame) -> np.ndarray:
    """The frame's BGR image; ValueError when the JPEG is corrupt or not the size the header says."""
    image = decode_jpeg(frame.jpeg)
    if image.shape[:2] != (frame.height, frame.width):
        raise ValueError(f"frame is {image.shape[1]}x{image.shape[0]} px, its header says {frame.width}x{frame.height}")
    return image


def encode_crop(crop: np.ndarray) -> bytes:
    """A BGR uint8 crop as PNG bytes (lossless: ``decode_crop`` gives back the same array)."""
    ok, png = cv2.imencode(".png", crop)
    if not ok:
        raise ValueError("the face crop could not be encoded as PNG")
    return png.tobytes()


def decode_crop(face: codec.FaceCrops.Face) -> np.ndarray:
    """The BGR uint8 pixels of a face's crop; ValueError when they are not what the message says.

    The codec has checked the PNG's kind, size and checksums; this is the decode itself, and a stream that
    still fails (a forged one with matching checksums) is bad input like a corrupt frame.
    """
    if face.format != codec.FaceCrops.Face.PNG:
        raise ValueError(f"track {face.track_id}: crop format {face.format} is not PNG")
    crop = cv2.imdecode(np.frombuffer(face.image, np.uint8), cv2.IMREAD_UNCHANGED) if face.image else None
    if crop is None or crop.dtype != np.uint8 or crop.ndim != 3 or crop.shape[2] != 3:
        raise ValueError(f"track {face.track_id}: the face crop does not decode as a BGR image")
    return crop


def pad_grey(image: np.ndarray) -> float:
    """The grey fer pads a frame with (``emotion.crop_face``'s default: the mean of its bottom two rows)."""
    return cv2.mean(cv2.cvtColor(image[-2:], cv2.COLOR_BGR2GRAY))[0]


def crop_with_margin(image: np.ndarray, face: Any) -> tuple[np.ndarray, tuple[int, int]]:
    """The face with ``CROP_MARGIN`` around it (clipped to the image) and the crop's top-left corner."""
    x0, y0, x1, y1 = (int(v) for v in face)
    m = int(round(CROP_MARGIN * max(x1 - x0, y1 - y0)))
    h, w = image.shape[:2]
    cx0, cy0, cx1, cy1 = max(0, x0 - m), max(0, y0 - m), min(w, x1 + m), min(h, y1 + m)
    return image[cy0:cy1, cx0:cx1], (cx0, cy0)

