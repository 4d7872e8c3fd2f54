"""Face detection (Haar + pose keypoints) and dlib encodings, on real photos that ship inside installed packages."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from matplotlib import cbook
from skimage import data

from services.perception.encodings import (
    MATCH_THRESHOLD,
    EncoderConfig,
    FaceEncoder,
    clip_boxes,
    distance,
    model_path,
)
from services.perception.faces import FaceConfig, FaceDetector, head_region, pick_face

CFG = FaceConfig()


@pytest.fixture(scope="module")
def astronaut() -> np.ndarray:
    return np.ascontiguousarray(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR))


@pytest.fixture(scope="module")
def hopper() -> np.ndarray:
    image = cv2.imread(str(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)))
    assert image is not None
    return image


@pytest.fixture(scope="module")
def detector() -> FaceDetector:
    return FaceDetector()


@pytest.fixture(scope="module")
def encoder() -> FaceEncoder:
    return FaceEncoder()


def face_keypoints(face: np.ndarray, conf: float = 0.9) -> np.ndarray:
    """COCO-17 keypoints with eyes, nose and ears where they sit in a frontal face box; the rest unseen."""
    x0, y0, x1, y1 = face.astype(float)
    w, h = x1 - x0, y1 - y0
    kps = np.zeros((17, 3))
    kps[0] = (x0 + 0.5 * w, y0 + 0.62 * h, conf)  # nose
    kps[1] = (x0 + 0.7 * w, y0 + 0.4 * h, conf)  # left eye: the person's left, the image's right
    kps[2] = (x0 + 0.3 * w, y0 + 0.4 * h, conf)
    kps[3] = (x0 + 0.95 * w, y0 + 0.45 * h, conf)  # ears
    kps[4] = (x0 + 0.05 * w, y0 + 0.45 * h, conf)
    return kps


def iou(a: np.ndarray, b: np.ndarray) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


# --- whole-image detection -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["astronaut", "hopper"])
def test_one_face_on_each_portrait(name: str, request: pytest.FixtureRequest, detector: FaceDetector) -> None:
    image = request.getfixturevalue(name)
    faces = detector.detect(image)
    assert faces.shape == (1, 4) and faces.dtype == np.int64
    x0, y0, x1, y1 = faces[0]
    assert 0 <= x0 < x1 <= image.shape[1] and 0 <= y0 < y1 <= image.shape[0]
    assert x1 - x0 >= 60  # a real face, not a 24-px texture hit


def test_detect_accepts_grey_and_bgra(astronaut: np.ndarray, detector: FaceDetector) -> None:
    grey = cv2.cvtColor(astronaut, cv2.COLOR_BGR2GRAY)
    bgra = cv2.cvtColor(astronaut, cv2.COLOR_BGR2BGRA)
    assert len(detector.detect(grey)) == len(detector.detect(bgra)) == 1


# --- encodings: the same face survives flips, darkness and scale; two people do not match ---------------------------


def variants(image: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "flipped": np.ascontiguousarray(image[:, ::-1]),
        "darkened x0.6": (image.astype(np.float32) * 0.6).astype(np.uint8),
        "rescaled x0.5": cv2.resize(image, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA),
        "rescaled x1.5": cv2.resize(image, None, fx=1.5, fy=1.5, interpolation=cv2.INTER_LINEAR),
    }


@pytest.mark.parametrize("name", ["astronaut", "hopper"])
def test_same_face_encodings_match(
    name: str, request: pytest.FixtureRequest, detector: FaceDetector, encoder: FaceEncoder
) -> None:
    image = request.getfixturevalue(name)
    base = encoder.encode(image, detector.detect(image)[:1])
    assert base.shape == (1, 128) and base.dtype == np.float32
    dists = {}
    for label, variant in variants(image).items():
        faces = detector.detect(variant)
        assert len(faces) >= 1, label
        dists[label] = float(distance(base[0], encoder.encode(variant, faces[:1])[0]))
    print(f"{name}: same-face distances {dists}")
    assert all(d < MATCH_THRESHOLD for d in dists.values()), dists


def test_different_people_do_not_match(
    astronaut: np.ndarray, hopper: np.ndarray, detector: FaceDetector, encoder: FaceEncoder
) -> None:
    a = encoder.encode(astronaut, detector.detect(astronaut))
    h = encoder.encode(hopper, detector.detect(hopper))
    d = float(distance(a[0], h[0]))
    print(f"astronaut vs Hopper: {d:.3f}")
    assert d > MATCH_THRESHOLD
    assert distance(np.vstack([a, h]), a[0]).shape == (2,)


def test_encoding_is_deterministic_and_clips_edge_boxes(astronaut: np.ndarray, encoder: FaceEncoder) -> None:
    box = np.array([[170.0, 60.0, 280.0, 170.0]])
    assert np.array_equal(encoder.encode(astronaut, box), encoder.encode(astronaut, box))
    edge = encoder.encode(astronaut, np.array([[-20.0, -20.0, 100.0, 100.0]]))  # overlaps a corner: clipped
    assert edge.shape == (1, 128) and np.isfinite(edge).all()
    assert clip_boxes(np.array([[-20.0, -5.0, 600.0, 100.0]]), (512, 512)).tolist() == [[0, 0, 512, 100]]


# --- keypoint guidance -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def astro_face(astronaut: np.ndarray, detector: FaceDetector) -> np.ndarray:
    return detector.detect(astronaut)[0]


def test_keypoints_at_the_face_find_it(astronaut: np.ndarray, astro_face: np.ndarray, detector: FaceDetector) -> None:
    person = np.array([[0.0, 0.0, 512.0, 512.0]])
    (face,) = detector.in_people(astronaut, person, face_keypoints(astro_face)[None])
    assert face is not None and face.shape == (4,)
    assert iou(face, astro_face) > 0.8


def test_a_face_under_min_face_px_is_not_reported(astronaut: np.ndarray, astro_face: np.ndarray) -> None:
    person = np.array([[0.0, 0.0, 512.0, 512.0]])
    side = int(min(astro_face[2] - astro_face[0], astro_face[3] - astro_face[1]))
    kps = face_keypoints(astro_face)[None]
    assert FaceDetector(FaceConfig(min_face_px=side)).in_people(astronaut, person, kps)[0] is not None
    assert FaceDetector(FaceConfig(min_face_px=side + 40)).in_people(astronaut, person, kps) == [None]


def test_unconfident_head_keypoints_give_no_face(
    astronaut: np.ndarray, astro_face: np.ndarray, detector: FaceDetector
) -> None:
    person = np.array([[0.0, 0.0, 512.0, 512.0]])
    kps = face_keypoints(astro_face, conf=0.0)
    kps[5:7] = (150, 400, 0.9), (400, 400, 0.9)  # shoulders seen, head not: from behind
    assert detector.in_people(astronaut, person, kps[None]) == [None]


def test_keypoints_on_the_shoulder_accept_no_face(
    astronaut: np.ndarray, astro_face: np.ndarray, detector: FaceDetector
) -> None:
    person = np.array([[0.0, 0.0, 512.0, 512.0]])
    shoulder = astro_face + np.array([180, 300, 180, 300])  # her right-hand shoulder and the background
    assert detector.in_people(astronaut, person, face_keypoints(shoulder)[None]) == [None]


def test_a_face_in_the_region_without_the_keypoints_is_rejected(
    astronaut: np.ndarray, astro_face: np.ndarray, detector: FaceDetector
) -> None:
    """Keypoints on her chest, ears wide: the search region holds the real face, which contains none of them."""
    w = astro_face[2] - astro_face[0]
    kps = face_keypoints(astro_face + np.array([0, 1.4 * w, 0, 1.4 * w]))
    kps[3, 0], kps[4, 0] = kps[0, 0] + 1.25 * w, kps[0, 0] - 1.25 * w
    region = head_region(np.array([0.0, 0.0, 512.0, 512.0]), kps, CFG, astronaut.shape[:2])
    assert region is not None
    x0, y0, x1, y1 = region.astype(int)
    assert len(detector.detect(astronaut[y0:y1, x0:x1])) >= 1  # the cascade alone would report it
    assert detector.in_people(astronaut, np.array([[0.0, 0.0, 512.0, 512.0]]), kps[None]) == [None]


def test_people_without_keypoints_search_their_crop(
    astronaut: np.ndarray, astro_face: np.ndarray, detector: FaceDetector
) -> None:
    people = np.array([[100.0, 0.0, 400.0, 512.0], [420.0, 300.0, 512.0, 512.0], [600.0, 0.0, 700.0, 100.0]])
    found = detector.in_people(astronaut, people, None)
    assert found[1] is None and found[2] is None  # no face there; the third lies outside the image
    assert found[0] is not None and iou(found[0], astro_face) > 0.8
    assert detector.in_people(astronaut, np.zeros((0, 4)), None) == []


def test_a_small_head_is_upscaled_and_found(
    astronaut: np.ndarray, astro_face: np.ndarray, detector: FaceDetector
) -> None:
    """An 18-px face (a drone's view) is under the cascade's 24-px window: found only as the head box is enlarged."""
    small = cv2.resize(astronaut, None, fx=0.2, fy=0.2, interpolation=cv2.INTER_AREA)
    person, kps = np.array([[0.0, 0.0, 102.0, 102.0]]), face_keypoints(astro_face * 0.2)[None]
    assert len(detector.detect(small)) == 0
    assert FaceDetector(FaceConfig(upscale_below=0)).in_people(small, person, kps) == [None]
    (face,) = detector.in_people(small, person, kps)
    assert face is not None and iou(face, astro_face * 0.2) > 0.5


def test_guidance_drops_the_whole_image_false_positives(astronaut: np.ndarray, astro_face: np.ndarray) -> None:
    """At 640 px the unguided cascade also fires on the background; the keypoint-guided search keeps her face."""
    big = cv2.resize(astronaut, (640, 640))
    detector = FaceDetector()
    print(f"whole-image cascade on the 640-px astronaut: {detector.detect(big).tolist()}")
    (face,) = detector.in_people(big, np.array([[0.0, 0.0, 640.0, 640.0]]), face_keypoints(astro_face * 1.25)[None])
    assert face is not None and iou(face, astro_face * 1.25) > 0.8


# --- head_region and pick_face (pure) --------------------------------------------------------------------------------


def test_head_region_from_eye_distance() -> None:
    kps = np.zeros((17, 3))
    kps[1], kps[2] = (120, 100, 0.9), (80, 100, 0.9)
    region = head_region(np.array([0.0, 0.0, 400.0, 600.0]), kps, CFG)
    side = 2.5 * 40 * (1 + 2 * CFG.head_margin)
    np.testing.assert_allclose(region, [100 - side / 2, 100 - side / 2, 100 + side / 2, 100 + side / 2])


def test_head_region_is_clipped_to_the_image() -> None:
    kps = np.zeros((17, 3))
    kps[0], kps[1], kps[2] = (10, 12, 0.8), (20, 5, 0.8), (2, 5, 0.8)
    box = np.array([0.0, 0.0, 60.0, 150.0])
    unclipped = head_region(box, kps, CFG)
    assert unclipped is not None and unclipped[0] < 0 and unclipped[1] < 0
    region = head_region(box, kps, CFG, (120, 80))
    assert region is not None and region[0] == 0 and region[1] == 0 and region[2] <= 80 and region[3] <= 120
    far = kps.copy()
    far[:3, :2] += 500  # the head lies outside the image
    assert head_region(box, far, CFG, (120, 80)) is None


def test_head_region_needs_a_confident_nose_or_eye() -> None:
    kps = np.zeros((17, 3))
    kps[:5] = (50, 50, 0.49)
    box = np.array([0.0, 0.0, 100.0, 300.0])
    assert head_region(box, kps, CFG) is None
    kps[3:5] = (30, 50, 0.9), (70, 50, 0.9)  # ears alone: the back of a head
    assert head_region(box, kps, CFG) is None
    kps[0, 2] = 0.5  # a nose at the threshold counts; the ears then give the scale
    region = head_region(box, kps, CFG)
    assert region is not None and region[2] - region[0] == pytest.approx(1.2 * 40 * (1 + 2 * CFG.head_margin))
    kps[3:5, 2] = 0.0  # nose only: scaled from the person box
    region = head_region(box, kps, CFG)
    assert region is not None and region[2] - region[0] == pytest.approx(0.4 * 100 * (1 + 2 * CFG.head_margin))


def test_pick_face_prefers_the_box_holding_the_keypoints() -> None:
    kps = face_keypoints(np.array([100, 100, 200, 200]))
    faces = np.array([[300, 300, 500, 500], [140, 150, 170, 180], [100, 95, 205, 205]], dtype=float)
    np.testing.assert_array_equal(pick_face(faces, kps, CFG), faces[2])
    assert pick_face(faces[:1], kps, CFG) is None
    kps[0, 2] = 0.0  # no nose: both eyes must lie inside
    eyes_cut = np.array([[100, 100, 160, 200]], dtype=float)
    assert pick_face(eyes_cut, kps, CFG) is None


# --- bad inputs ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("image", "reason"),
    [
        (np.zeros((0, 0, 3), np.uint8), "empty"),
        (np.zeros((64, 64, 3), np.float32), "uint8"),
        (np.zeros((2, 64, 64, 3), np.uint8), "shape"),
        (np.zeros((64, 64, 5), np.uint8), "shape"),
        ([[0, 1], [2, 3]], "numpy"),
    ],
)
def test_bad_images_raise(image, reason: str, detector: FaceDetector, encoder: FaceEncoder) -> None:
    with pytest.raises(ValueError, match=reason):
        detector.detect(image)
    with pytest.raises(ValueError, match=reason):
        encoder.encode(image, np.array([[0, 0, 10, 10]]))


@pytest.mark.parametrize(
    ("boxes", "reason"),
    [
        (np.array([600.0, 0.0, 700.0, 100.0]), r"\(F, 4\)"),
        (np.array([[600.0, 0.0, 700.0, 100.0]]), "outside"),
        (np.array([[-90.0, 10.0, -10.0, 100.0]]), "outside"),
        (np.array([[50.0, 50.0, 50.0, 90.0]]), "degenerate"),
        (np.array([[50.0, 50.0, 40.0, 90.0]]), "degenerate"),
        (np.array([[np.nan, 50.0, 40.0, 90.0]]), "NaN"),
    ],
)
def test_bad_face_boxes_raise(boxes: np.ndarray, reason: str, astronaut: np.ndarray, encoder: FaceEncoder) -> None:
    with pytest.raises(ValueError, match=reason):
        encoder.encode(astronaut, boxes)


def test_no_boxes_give_no_encodings(astronaut: np.ndarray, encoder: FaceEncoder) -> None:
    for empty in (np.zeros((0, 4)), np.zeros((0,)), []):
        out = encoder.encode(astronaut, empty)
        assert out.shape == (0, 128) and out.dtype == np.float32


def test_bad_person_inputs_and_configs_raise(astronaut: np.ndarray, detector: FaceDetector) -> None:
    with pytest.raises(ValueError, match=r"\(P, 4\)"):
        detector.in_people(astronaut, np.array([1.0, 2.0, 3.0, 4.0]), None)
    with pytest.raises(ValueError, match="keypoints"):
        detector.in_people(astronaut, np.array([[0.0, 0.0, 10.0, 10.0]]), np.zeros((2, 17, 3)))
    with pytest.raises(ValueError, match="encodings"):
        distance(np.zeros(128), np.zeros(64))
    with pytest.raises(ValueError):
        FaceConfig(scale_factor=1.0)
    with pytest.raises(ValueError):
        EncoderConfig(jitters=-1)
    with pytest.raises(FileNotFoundError):
        model_path("no_such_model.dat")
