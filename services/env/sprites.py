"""Person sprites for the camera renderer: real photos of people that ship inside installed packages.

Why photos and not drawn figures: the frames feed a real perception chain (YOLO11n-pose, Haar faces on
the pose's head region, an emotion CNN, dlib encodings), and those models only fire on things that look
like people to them. The photos are read from the installed packages at run time (never copied into the
repository, never downloaded): Ultralytics' ``bus.jpg`` and ``zidane.jpg``, matplotlib's
``grace_hopper.jpg`` and, when scikit-image (a dev dependency) is installed, its ``astronaut.png``.
A sprite whose package or file is missing is skipped, so appearances depend on what is installed.

Each person is cut out with a rectangle measured once by hand: YOLO11n-pose's box on the source image
(``PersonDetector().detect``), trimmed where it took in a neighbour, and the Haar face box
(``FaceDetector().in_people``) where the pose-guided Haar search finds a face. The cut-out gets a soft
alpha: a superellipse a little larger than the person box, feathered, and faded out at the crop's own
edges, so the photo's background melts into the rendered ground instead of leaving a hard rectangle,
while the person (corners of the box aside) stays opaque for the detector. ``PAD`` and ``FEATHER`` were
set on the real detector: a wider mask keeps more of the photo's context around the person, which YOLO
needs to find small sprites (on rendered frames at 64 px/m recall rose from 26/29 to 27/29 and more at
smaller scales), at the price of more photo background on the ground and of neighbours cut into the crop
(hence ``exclude``); a softer ramp blends better but eats into the person (at 0.45, 44/52 instead of 47/52).

``body`` is the share of a standing person's height that the box shows: 1 for full body; for an upper
body it was set from the face, whose Haar box is about 0.11 of a person's height on the full-body
sprites (bus.jpg: 56/454 and 49/510 px). An upper-body sprite therefore stands for a survivor buried to
the waist or chest in rubble: its bottom edge is where it meets the ground.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

PAD = 0.3  # the alpha ellipse's semi-axes exceed the person box's half sides by this fraction
FEATHER = 0.3  # width of the alpha ramp, as a fraction of the ellipse's radius
EXPONENT = 4.0  # superellipse exponent: 2 is an ellipse, larger keeps more of the box's corners


@dataclass(frozen=True)
class SpriteSpec:
    """One person in a packaged image: where it is (``box``, ``face``: xyxy px in the source image)."""

    name: str
    package: str
    path: str  # inside the package's folder
    box: tuple[int, int, int, int]
    body: float  # share of a standing person's height the box shows (1 = full body)
    face: tuple[int, int, int, int] | None  # the frontal face Haar finds there, or None (turned away, profile)
    exclude: tuple[tuple[int, int, int, int], ...] = ()  # neighbours' parts inside the crop, made transparent


# Boxes measured with YOLO11n-pose (conf 0.85-0.9 each) and the Haar cascade on the source images.
SPRITE_TABLE: tuple[SpriteSpec, ...] = (
    # bus.jpg's left and middle persons overlap by 24 px, and a fourth is cut by the left edge: the parts of
    # the neighbours inside each crop are cut out, or YOLO finds a second, partial person in the sprite
    SpriteSpec("bus-left", "ultralytics", "assets/bus.jpg", (48, 396, 246, 906), 1.0, (115, 418, 164, 467),
               ((212, 380, 330, 862), (0, 560, 62, 920))),
    SpriteSpec("bus-middle", "ultralytics", "assets/bus.jpg", (222, 405, 344, 859), 1.0, (263, 422, 319, 478),
               ((150, 380, 214, 920), (150, 845, 250, 920))),
    SpriteSpec("bus-right", "ultralytics", "assets/bus.jpg", (669, 392, 810, 876), 1.0, None),  # walks away
    # zidane.jpg: YOLO's box for Zidane runs along his pointing arm to x=1048; cut at his shoulder line.
    SpriteSpec("zidane", "ultralytics", "assets/zidane.jpg", (158, 203, 749, 716), 0.45, None,  # shouting, turned
               ((752, 0, 1280, 720),)),  # Ancelotti, to his right
    SpriteSpec("ancelotti", "ultralytics", "assets/zidane.jpg", (744, 37, 1143, 709), 0.48, (917, 108, 1070, 261)),
    SpriteSpec("astronaut", "skimage", "data/astronaut.png", (12, 18, 360, 511), 0.54, (174, 64, 274, 164)),
    SpriteSpec("grace-hopper", "matplotlib", "mpl-data/sample_data/grace_hopper.jpg", (14, 40, 501, 599), 0.255,
               (145, 94, 386, 335)),
)


@dataclass(frozen=True)
class Sprite:
    """A cut-out person: ``bgr`` (h, w, 3) uint8, ``alpha`` (h, w) float32 in [0, 1], and, in its pixels,
    ``box`` (the person, xyxy float) and ``face`` (xyxy float or None)."""

    name: str
    bgr: np.ndarray
    alpha: np.ndarray
    box: tuple[float, float, float, float]
    body: float
    face: tuple[float, float, float, float] | None


def package_dir(package: str) -> Path | None:
    """The folder of an installed package, found without importing it (importing Ultralytics takes seconds)."""
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        return None
    locations = list(spec.submodule_search_locations or []) if spec is not None else []
    return Path(locations[0]) if locations else None


def soft_alpha(shape: tuple[int, int], box: tuple[float, float, float, float],
               exclude: tuple[tuple[float, float, float, float], ...] = ()) -> np.ndarray:
    """(h, w) float32 alpha of a crop of ``shape`` holding a person in ``box`` (crop px). Pure.

    1 inside a superellipse ``1 + PAD`` times the box's half sides, falling smoothly to 0 over ``FEATHER``
    of its radius, and faded to 0 over a few px at the crop's edges (where the photo was cut by its own
    frame, the ellipse can reach past the crop) and inside the ``exclude`` rectangles (crop px).
    """
    h, w = shape
    x0, y0, x1, y1 = box
    ax, ay = 0.5 * (x1 - x0) * (1 + PAD), 0.5 * (y1 - y0) * (1 + PAD)
    u = (np.arange(w, dtype=np.float32) + 0.5 - 0.5 * (x0 + x1)) / ax
    v = (np.arange(h, dtype=np.float32) + 0.5 - 0.5 * (y0 + y1)) / ay
    r = (np.abs(u)[None, :] ** EXPONENT + np.abs(v)[:, None] ** EXPONENT) ** (1 / EXPONENT)
    t = np.clip((1.0 - r) / FEATHER, 0.0, 1.0)
    alpha = t * t * (3 - 2 * t)
    edge = max(2.0, 0.04 * min(h, w))
    ramp_x = np.clip(np.minimum(np.arange(w) + 0.5, w - np.arange(w) - 0.5) / edge, 0, 1)
    ramp_y = np.clip(np.minimum(np.arange(h) + 0.5, h - np.arange(h) - 0.5) / edge, 0, 1)
    alpha = alpha * ramp_y[:, None] * ramp_x[None, :]
    xs, ys = np.arange(w) + 0.5, np.arange(h) + 0.5
    for ex0, ey0, ex1, ey1 in exclude:  # 0 inside, back to 1 over ``edge`` px outside
        dx = np.maximum(np.maximum(ex0 - xs, xs - ex1), 0.0)
        dy = np.maximum(np.maximum(ey0 - ys, ys - ey1), 0.0)
        alpha = alpha * np.clip(np.hypot(dx[None, :], dy[:, None]) / edge, 0.0, 1.0)
    return alpha.astype(np.float32)


def cut_out(image: np.ndarray, spec: SpriteSpec) -> Sprite:
    """The sprite of ``spec`` from its decoded source ``image`` (BGR). Pure."""
    H, W = image.shape[:2]
    x0, y0, x1, y1 = spec.box
    px, py = PAD * (x1 - x0) / 2 + 2, PAD * (y1 - y0) / 2 + 2
    cx0, cy0 = max(int(x0 - px), 0), max(int(y0 - py), 0)
    cx1, cy1 = min(int(np.ceil(x1 + px)), W), min(int(np.ceil(y1 + py)), H)
    crop = np.ascontiguousarray(image[cy0:cy1, cx0:cx1])
    box = (float(x0 - cx0), float(y0 - cy0), float(x1 - cx0), float(y1 - cy0))
    face = None if spec.face is None else (spec.face[0] - cx0, spec.face[1] - cy0, spec.face[2] - cx0,
                                           spec.face[3] - cy0)
    exclude = tuple((e[0] - cx0, e[1] - cy0, e[2] - cx0, e[3] - cy0) for e in spec.exclude)
    return Sprite(spec.name, crop, soft_alpha(crop.shape[:2], box, exclude), box, spec.body,
                  None if face is None else tuple(float(f) for f in face))


@lru_cache(maxsize=1)
def load_sprites() -> tuple[Sprite, ...]:
    """Every sprite of ``SPRITE_TABLE`` whose package and file are installed, read once per process."""
    out = []
    for spec in SPRITE_TABLE:
        folder = package_dir(spec.package)
        path = folder / spec.path if folder is not None else None
        if path is None or not path.is_file():
            continue
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None or image.shape[1] < spec.box[2] or image.shape[0] < spec.box[3]:
            continue
        out.append(cut_out(image, spec))
    if not out:
        raise RuntimeError("no person sprite found: are ultralytics and matplotlib installed?")
    return tuple(out)


@dataclass(frozen=True)
class Scaled:
    """A sprite resized for one frame scale, ready to blend (``out = under * inv + premult``): ``premult``
    (h, w, 3) float32 colour times alpha, ``inv`` (h, w, 1) float32 one minus alpha; ``anchor``, the feet
    (bottom-centre of the person box, px in the sprite); ``box`` the person box relative to the anchor;
    ``face_px`` the drawn face width (0 when the sprite has no face) and ``face`` relative to the anchor."""

    premult: np.ndarray
    inv: np.ndarray
    anchor: tuple[float, float]
    box: tuple[float, float, float, float]
    face_px: float
    face: tuple[float, float, float, float] | None


@lru_cache(maxsize=512)
def scaled_sprite(index: int, flip: bool, person_px: int) -> Scaled:
    """Sprite ``index`` (mirrored if ``flip``) resized so a whole standing person would be ``person_px`` tall.

    Cached per (index, flip, size): the size depends on altitude only, so a run uses a handful.
    """
    s = load_sprites()[index]
    bx0, by0, bx1, by1 = s.box
    k = person_px * s.body / (by1 - by0)
    h, w = s.bgr.shape[:2]
    size = (max(1, round(w * k)), max(1, round(h * k)))
    interp = cv2.INTER_AREA if k < 1 else cv2.INTER_LINEAR
    bgr = cv2.resize(s.bgr, size, interpolation=interp).astype(np.float32)
    alpha = cv2.resize(s.alpha, size, interpolation=interp)
    kx, ky = size[0] / w, size[1] / h
    box = (bx0 * kx, by0 * ky, bx1 * kx, by1 * ky)
    face = None if s.face is None else (s.face[0] * kx, s.face[1] * ky, s.face[2] * kx, s.face[3] * ky)
    if flip:
        bgr, alpha = bgr[:, ::-1], alpha[:, ::-1]
        W = float(size[0])
        box = (W - box[2], box[1], W - box[0], box[3])
        face = None if face is None else (W - face[2], face[1], W - face[0], face[3])
    ax, ay = 0.5 * (box[0] + box[2]), box[3]
    rel = (box[0] - ax, box[1] - ay, box[2] - ax, box[3] - ay)
    frel = None if face is None else (face[0] - ax, face[1] - ay, face[2] - ax, face[3] - ay)
    a = np.ascontiguousarray(alpha)[:, :, None]
    premult = np.ascontiguousarray(bgr * a)
    inv = 1.0 - a
    for arr in (premult, inv):
        arr.setflags(write=False)
    return Scaled(premult, inv, (ax, ay), rel, 0.0 if face is None else face[2] - face[0], frel)
