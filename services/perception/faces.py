"""Haar face detection on person crops, guided by the pose model's head keypoints.

Why Haar and not a learned face detector: OpenCV 4.x ships the cascades inside the wheel
(``cv2.data.haarcascades``), so nothing is downloaded at run time and a 640-px frame costs a few ms on
a CPU. Its weakness is false positives on texture (rubble, foliage, clothing); the pose keypoints of
YOLO11n-pose cut most of them: a face is searched only in a head box around confident nose/eye
keypoints and accepted only when it contains the nose or both eyes. A person with no confident
face keypoint (seen from behind, or too small) gets no face at all rather than a guessed one: the
database stores such sightings without an encoding.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

CASCADE_FILE = "haarcascade_frontalface_default.xml"

# COCO-17 keypoint indices (YOLO11n-pose order).
NOSE, LEFT_EYE, RIGHT_EYE, LEFT_EAR, RIGHT_EAR, LEFT_SHOULDER, RIGHT_SHOULDER = range(7)
FACE_POINTS = (NOSE, LEFT_EYE, RIGHT_EYE)


@dataclass(frozen=True)
class FaceConfig:
    """Cascade and keypoint-guidance settings.

    ``head_margin`` is the space left around the estimated face on each side, as a fraction of the
    face width: the head box is ``face_width * (1 + 2 * head_margin)`` wide. Too small and a face whose
    width was underestimated (eyes foreshortened by a turned head) is cut; too large and the cascade
    scans more background. ``upscale_below`` (px): head boxes smaller than this are enlarged to it
    before the cascade runs, since its smallest window is 24 px; this finds faces seen from a drone's
    height at the price of some blur-driven misses and a little time. ``min_face_frac``: in a head box
    the cascade skips windows narrower than this fraction of the keypoints' face-width estimate, the
    small scales that cost most of its time and give most of its false hits. ``equalize``: histogram
    equalisation before the cascade finds faces in very dark frames (night, smoke: 0.15x brightness)
    that it misses otherwise, at about twice the time on a whole image and more hits on flat texture.
    ``min_face_px``: faces found narrower than this (after the upscaling) are not reported. On the
    rendered frames, 10-15 px "faces" from 3-cell views were all false (precision 0: blur and texture
    upscaled), while real faces there are 32-46 px; dlib and the emotion net give nothing useful below
    ~20 px either.
    """

    scale_factor: float = 1.1
    min_neighbors: int = 5
    min_size: int = 24
    keypoint_conf: float = 0.5
    head_margin: float = 0.5
    upscale_below: int = 96
    min_face_frac: float = 0.4
    equalize: bool = True
    min_face_px: int = 20

    def __post_init__(self) -> None:
        if self.scale_factor <= 1.0:
            raise ValueError(f"scale_factor must be > 1, got {self.scale_factor}")
        if self.min_size < 1 or min(self.min_neighbors, self.head_margin, self.upscale_below, self.min_face_frac) < 0:
            raise ValueError(f"invalid FaceConfig {self}")


def face_width(box: np.ndarray, kps: np.ndarray, ok: np.ndarray) -> float:
    """The face width in px, estimated from whichever spans are visible (largest wins).

    The largest estimate wins because every span shrinks when the head turns, none grows; the person
    box is the last resort (a head is about 0.4 of a person box's width, standing or head-and-shoulders).
    """
    estimates = []
    if ok[LEFT_EYE] and ok[RIGHT_EYE]:
        estimates.append(2.5 * float(np.linalg.norm(kps[LEFT_EYE, :2] - kps[RIGHT_EYE, :2])))
    if ok[LEFT_EAR] and ok[RIGHT_EAR]:
        estimates.append(1.2 * float(np.linalg.norm(kps[LEFT_EAR, :2] - kps[RIGHT_EAR, :2])))
    if len(ok) > RIGHT_SHOULDER and ok[LEFT_SHOULDER] and ok[RIGHT_SHOULDER]:
        estimates.append(0.4 * float(np.linalg.norm(kps[LEFT_SHOULDER, :2] - kps[RIGHT_SHOULDER, :2])))
    best = max(estimates, default=0.0)
    return best if best > 0 else 0.4 * float(box[2] - box[0])


def head_region(
    box: np.ndarray, kps: np.ndarray, cfg: FaceConfig, image_shape: tuple[int, int] | None = None
) -> np.ndarray | None:
    """The square head search box (x0, y0, x1, y1 float) from one person's keypoints, or None.

    Pure. ``box`` is the person box, ``kps`` its (17, 3) keypoints in image coordinates. None when
    no nose/eye keypoint reaches ``cfg.keypoint_conf`` (a face needs a frontal view: ears alone are
    what a person seen from behind shows), or when the box, clipped to ``image_shape`` (height, width)
    if given, is empty or smaller than the cascade's smallest window.
    """
    kps = np.asarray(kps, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    ok = kps[:, 2] >= cfg.keypoint_conf
    face = [i for i in FACE_POINTS if ok[i]]
    if not face:
        return None
    cx, cy = kps[face, :2].mean(axis=0)
    half = 0.5 * face_width(box, kps, ok) * (1.0 + 2.0 * cfg.head_margin)
    region = np.array([cx - half, cy - half, cx + half, cy + half])
    if image_shape is not None:
        h, w = image_shape[:2]
        region = np.clip(region, [0, 0, 0, 0], [w, h, w, h])
    if min(region[2] - region[0], region[3] - region[1]) < cfg.min_size / 2:
        return None
    return region


def _inside(face: np.ndarray, xy: np.ndarray) -> bool:
    return bool(face[0] <= xy[0] <= face[2] and face[1] <= xy[1] <= face[3])


def pick_face(faces: np.ndarray, kps: np.ndarray, cfg: FaceConfig) -> np.ndarray | None:
    """The face box (of the candidates, image coords) the keypoints vouch for, or None. Pure.

    A face is accepted when it contains the confident nose, or both confident eyes; of those, the one
    containing the most confident face keypoints wins, then the larger. A cascade hit that contains
    no keypoint is texture, however face-like.
    """
    ok = kps[:, 2] >= cfg.keypoint_conf
    best, best_key = None, None
    for f in faces:
        nose = ok[NOSE] and _inside(f, kps[NOSE, :2])
        eyes = ok[LEFT_EYE] and ok[RIGHT_EYE] and _inside(f, kps[LEFT_EYE, :2]) and _inside(f, kps[RIGHT_EYE, :2])
        if not (nose or eyes):
            continue
        key = (sum(ok[i] and _inside(f, kps[i, :2]) for i in FACE_POINTS), (f[2] - f[0]) * (f[3] - f[1]))
        if best_key is None or key > best_key:
            best, best_key = f, key
    return best


def _grey(image: np.ndarray) -> np.ndarray:
    """The image as 2-D uint8 grey; ValueError with the reason for anything else."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise ValueError(f"image must be a uint8 numpy array, got {getattr(image, 'dtype', type(image))}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise ValueError(f"image must be (H, W), (H, W, 3) BGR or (H, W, 4) BGRA, got shape {image.shape}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"image is empty: shape {image.shape}")
    if image.ndim == 2:
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)


class FaceDetector:
    """OpenCV's frontal-face Haar cascade, on whole images or guided by pose keypoints."""

    def __init__(self, cfg: FaceConfig = FaceConfig()) -> None:  # noqa: B008 (frozen, so a shared default is safe)
        self.cfg = cfg
        path = Path(cv2.data.haarcascades) / CASCADE_FILE
        self._cascade = cv2.CascadeClassifier(str(path))
        if self._cascade.empty():
            raise FileNotFoundError(f"Haar cascade not found or unreadable: {path} (opencv-python-headless 4.x?)")

    def _run(self, grey: np.ndarray, min_size: int | None = None) -> np.ndarray:
        """Cascade on a grey image: (F, 4) int x0, y0, x1, y1, largest first; windows from ``min_size`` px."""
        min_size = max(self.cfg.min_size, min_size or 0)
        if min(grey.shape) < min_size:
            return np.zeros((0, 4), dtype=np.int64)
        found = self._cascade.detectMultiScale(
            cv2.equalizeHist(grey) if self.cfg.equalize else grey,
            scaleFactor=self.cfg.scale_factor,
            minNeighbors=self.cfg.min_neighbors,
            minSize=(min_size, min_size),
        )
        if len(found) == 0:
            return np.zeros((0, 4), dtype=np.int64)
        xywh = np.asarray(found, dtype=np.int64).reshape(-1, 4)
        boxes = np.concatenate([xywh[:, :2], xywh[:, :2] + xywh[:, 2:]], axis=1)
        return boxes[np.argsort(-(xywh[:, 2] * xywh[:, 3]), kind="stable")]

    def detect(self, image: np.ndarray) -> np.ndarray:
        """All faces on a whole image (a photo with no person boxes): (F, 4) int boxes, largest first.

        No keypoint filter here, so texture can give false positives: prefer ``in_people`` on frames.
        """
        return self._run(_grey(image))

    def _in_region(self, grey: np.ndarray, region: np.ndarray, min_face: float = 0.0) -> np.ndarray:
        """Cascade on one region of the grey frame, enlarged if small; boxes back in image coords.

        ``min_face`` (image px): the narrowest face worth looking for there.
        """
        x0, y0, x1, y1 = np.floor(region[:2]).astype(int).tolist() + np.ceil(region[2:]).astype(int).tolist()
        crop = grey[y0:y1, x0:x1]
        if crop.size == 0:
            return np.zeros((0, 4), dtype=np.float64)
        scale = 1.0
        side = min(crop.shape)
        if 0 < side < self.cfg.upscale_below:
            scale = self.cfg.upscale_below / side
            crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
        faces = self._run(crop, int(min_face * scale)).astype(np.float64) / scale
        return faces + np.array([x0, y0, x0, y0], dtype=np.float64)

    def in_people(self, image: np.ndarray, boxes: np.ndarray, keypoints: np.ndarray | None) -> list[np.ndarray | None]:
        """For each person box (P, 4) its best face box (4,) int in image coords, or None.

        With ``keypoints`` (P, 17, 3): the search is confined to ``head_region`` and filtered by
        ``pick_face``; no confident nose/eye means None. Without keypoints (a detector with no pose
        head), the whole person crop is searched and its largest face taken, unfiltered.
        """
        grey = _grey(image)
        boxes = np.asarray(boxes, dtype=np.float64)
        if boxes.size == 0:
            return []
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise ValueError(f"person boxes must be (P, 4), got shape {boxes.shape}")
        if not np.isfinite(boxes).all():
            raise ValueError("person boxes contain NaN or inf")
        if keypoints is not None:
            keypoints = np.asarray(keypoints, dtype=np.float64)
            if keypoints.shape != (len(boxes), 17, 3):
                raise ValueError(f"keypoints must be ({len(boxes)}, 17, 3) to match the boxes, got {keypoints.shape}")
        h, w = grey.shape
        out: list[np.ndarray | None] = []
        for p, box in enumerate(boxes):
            if keypoints is None:
                region = np.clip(box, [0, 0, 0, 0], [w, h, w, h])
                faces = self._in_region(grey, region) if (region[2:] > region[:2]).all() else np.zeros((0, 4))
                face = faces[0] if len(faces) else None
            else:
                kps = keypoints[p]
                region = head_region(box, kps, self.cfg, (h, w))
                if region is None:
                    face = None
                else:
                    min_face = self.cfg.min_face_frac * face_width(box, kps, kps[:, 2] >= self.cfg.keypoint_conf)
                    face = pick_face(self._in_region(grey, region, min_face), kps, self.cfg)
            if face is not None and min(face[2] - face[0], face[3] - face[1]) < self.cfg.min_face_px:
                face = None
            out.append(None if face is None else np.rint(face).astype(np.int64))
        return out
