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
from dataclasses import dataclass
from pathlib import Path

import dlib
import numpy as np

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
        self.cfg = cfg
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
