"""PersonDetector / Tracks / decode_jpeg on real photos shipped inside the ultralytics wheel."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.perception.detector import (
    DetectorConfig,
    PersonDetector,
    Persons,
    Tracks,
    cache_dir,
    check_image,
    decode_jpeg,
    default_weights,
    exported_onnx,
    sha256_file,
)

# find_spec locates the package without importing it, so the detector's offline env is set before the import.
ASSETS = Path(importlib.util.find_spec("ultralytics").origin).parent / "assets"
NOSE = 0


def _read(name: str) -> np.ndarray:
    image = cv2.imread(str(ASSETS / name))
    assert image is not None, name
    return image


@pytest.fixture(scope="module")
def detector() -> PersonDetector:
    return PersonDetector(DetectorConfig(threads=2))


@pytest.fixture(scope="module")
def bus() -> np.ndarray:
    return _read("bus.jpg")


@pytest.fixture(scope="module")
def zidane() -> np.ndarray:
    return _read("zidane.jpg")


def _shift(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(image, m, (image.shape[1], image.shape[0]), borderMode=cv2.BORDER_CONSTANT)


def test_import_is_cheap() -> None:
    # The module must not import ultralytics/torch itself (only PersonDetector does, lazily).
    import services.perception.detector as mod

    assert "ultralytics" not in vars(mod) and "torch" not in vars(mod)


@pytest.mark.parametrize(("name", "count"), [("bus.jpg", 4), ("zidane.jpg", 2)])
def test_detects_the_people(detector: PersonDetector, name: str, count: int) -> None:
    image = _read(name)
    h, w = image.shape[:2]
    p = detector.detect(image)
    assert len(p) == count
    assert p.boxes.shape == (count, 4) and p.boxes.dtype == np.float32
    assert p.keypoints.shape == (count, 17, 3) and p.keypoints.dtype == np.float32
    assert p.track_id.dtype == np.int64 and not p.track_id.any()
    assert np.all((p.confidence > 0) & (p.confidence <= 1))
    assert np.all(p.boxes[:, [0, 1]] >= 0) and np.all(p.boxes[:, 2] <= w) and np.all(p.boxes[:, 3] <= h)
    assert np.all(p.boxes[:, 2] > p.boxes[:, 0]) and np.all(p.boxes[:, 3] > p.boxes[:, 1])


def test_ultralytics_kept_offline(detector: PersonDetector) -> None:
    from ultralytics.utils import USER_CONFIG_DIR

    assert os.environ["YOLO_OFFLINE"] == "1"
    assert Path(USER_CONFIG_DIR).is_relative_to(os.environ["YOLO_CONFIG_DIR"])  # not ~/.config/Ultralytics


def test_detect_many_matches_detect(detector: PersonDetector, bus: np.ndarray, zidane: np.ndarray) -> None:
    many = detector.detect_many([bus, zidane])
    assert detector.detect_many([]) == []
    for image, batched in zip([bus, zidane], many, strict=True):
        single = detector.detect(image)
        assert len(batched) == len(single)
        order_b, order_s = np.argsort(batched.boxes[:, 0]), np.argsort(single.boxes[:, 0])
        np.testing.assert_allclose(batched.boxes[order_b], single.boxes[order_s], atol=1.0)


def test_blank_frame_has_nobody(detector: PersonDetector) -> None:
    p = detector.detect(np.zeros((240, 320, 3), np.uint8))
    assert len(p) == 0 and p.keypoints.shape == (0, 17, 3)


def _centre(box: np.ndarray) -> np.ndarray:
    return np.array([box[0] + box[2], box[1] + box[3]]) / 2


def _nose_inside(p: Persons) -> None:
    for box, kps in zip(p.boxes, p.keypoints, strict=True):
        if kps[NOSE, 2] >= 0.5:
            x, y = kps[NOSE, :2]
            assert box[0] <= x <= box[2] and box[1] <= y <= box[3]


def test_tracking_keeps_ids_per_uav(detector: PersonDetector, bus: np.ndarray, zidane: np.ndarray) -> None:
    tracks = Tracks()
    frames = [detector.detect(_shift(bus, 0, 2 * k)) for k in range(5)]  # the edge person is lost on x shifts
    history = [tracks.update(1, f) for f in frames]
    assert not history[0].track_id.any()  # ByteTrack confirms a track on its 2nd frame: 0 until then
    first = dict(zip(history[1].track_id.tolist(), history[1].boxes, strict=True))
    assert len(first) == 4 and 0 not in first
    for p, f in zip(history[1:], frames[1:], strict=True):
        assert set(p.track_id.tolist()) == set(first)
        assert p.keypoints is f.keypoints and p.boxes is f.boxes  # rows untouched: ids written back by index
        _nose_inside(p)
        for tid, box in zip(p.track_id.tolist(), p.boxes, strict=True):  # each id stays on the same person
            nearest = min(first, key=lambda t, b=box: float(np.abs(_centre(first[t]) - _centre(b)).sum()))
            assert nearest == tid

    # Reordered input: ids follow their boxes (and keypoints), not the row position.
    rev = Persons(frames[4].boxes[::-1], frames[4].confidence[::-1], frames[4].keypoints[::-1], frames[4].track_id)
    got = tracks.update(1, rev)
    np.testing.assert_array_equal(got.track_id, history[4].track_id[::-1])
    _nose_inside(got)

    # A second UAV has its own tracker and id space; it does not disturb UAV 1.
    z = [tracks.update(2, detector.detect(_shift(zidane, 2 * k, 0))) for k in range(3)]
    assert set(z[-1].track_id.tolist()) == {1, 2}
    assert set(tracks.update(1, frames[4]).track_id.tolist()) == set(first)

    tracks.forget(1)
    tracks.forget(99)  # unknown UAV: no error
    assert not tracks.update(1, frames[0]).track_id.any()
    assert set(tracks.update(1, frames[1]).track_id.tolist()) == {1, 2, 3, 4}


def test_tracks_empty_frame() -> None:
    got = Tracks().update(7, Persons.empty())
    assert len(got) == 0 and got.track_id.dtype == np.int64



def _persons(n: int = 3, seed: int = 0) -> Persons:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 500, (n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(10, 100, (n, 2))], axis=1)
    return Persons(boxes, rng.uniform(0.3, 1.0, n), rng.uniform(0, 600, (n, 17, 3)), np.arange(n) * 3)


def test_persons_round_trip_through_the_bus_message(detector: PersonDetector, bus: np.ndarray) -> None:
    """to_msg -> from_msg gives the same arrays, bit for bit (the message holds the same float32 values)."""
    from services.common import codec

    for p in (Tracks().update(3, detector.detect(bus)), _persons(), Persons.empty()):
        msg = p.to_msg(tick=12, uav_id=3)
        codec.validate(msg)
        assert (msg.tick, msg.uav_id, len(msg.persons)) == (12, 3, len(p))
        back = Persons.from_msg(codec.decode(codec.encode(msg), codec.PersonBoxes))
        for name in ("boxes", "confidence", "keypoints", "track_id"):
            a, b = getattr(p, name), getattr(back, name)
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(a, b)
    msg = _persons(2).to_msg()
    del msg.persons[1].keypoints[:]  # a detector without a pose head: keypoints unknown, i.e. zeros
    assert not Persons.from_msg(msg).keypoints[1].any()
    del msg.persons[0].keypoints[6:]
    with pytest.raises(ValueError, match="person 0 .* 6 keypoint values"):
        Persons.from_msg(msg)


def test_persons_index_like_their_arrays() -> None:
    p = _persons(5)
    one = p[1]
    assert isinstance(one, Persons) and len(one) == 1 and one.boxes.shape == (1, 4)
    np.testing.assert_array_equal(one.keypoints[0], p.keypoints[1])
    np.testing.assert_array_equal(p[-1].track_id, [12])
    assert p[1:4].track_id.tolist() == [3, 6, 9] and len(p[5:]) == 0
    mask = p.confidence > np.median(p.confidence)
    np.testing.assert_array_equal(p[mask].boxes, p.boxes[mask])
    np.testing.assert_array_equal(p[[4, 0]].track_id, [12, 0])
    with pytest.raises(IndexError):
        p[5]
    with pytest.raises(IndexError, match="mask"):
        p[np.ones(4, bool)]


@pytest.mark.parametrize("change, reason", [
    (lambda p: {"boxes": p.boxes[:, :3]}, r"boxes must be \(P, 4\)"),
    (lambda p: {"confidence": p.confidence[:2]}, r"confidence must be \(3,\) for 3 boxes"),
    (lambda p: {"keypoints": p.keypoints[:, :5]}, r"keypoints must be \(3, 17, 3\)"),
    (lambda p: {"track_id": p.track_id[:, None]}, "track_id must be"),
    (lambda p: {"track_id": p.track_id + 0.5}, "track_id must be integers"),
    (lambda p: {"track_id": p.track_id - 1}, "track ids must be >= 0"),
    (lambda p: {"boxes": np.where(np.eye(3, 4, dtype=bool), np.nan, p.boxes)}, "boxes contain NaN"),
    (lambda p: {"confidence": np.array([0.5, np.inf, 0.5])}, "confidence contain NaN or inf"),
    (lambda p: {"keypoints": np.full_like(p.keypoints, np.nan)}, "keypoints contain NaN"),
    (lambda p: {"boxes": p.boxes[:, [2, 1, 0, 3]]}, "box 0 has its corners out of order"),
])
def test_persons_refuse_bad_arrays_with_a_reason(change, reason: str) -> None:
    import dataclasses

    p = _persons()
    with pytest.raises(ValueError, match=reason):
        dataclasses.replace(p, **change(p))


def test_decode_jpeg_round_trip(bus: np.ndarray) -> None:
    ok, buf = cv2.imencode(".jpg", bus)
    assert ok
    image = decode_jpeg(buf.tobytes())
    assert image.shape == bus.shape and image.dtype == np.uint8
    assert np.abs(image.astype(int) - bus.astype(int)).mean() < 5
    assert decode_jpeg((ASSETS / "zidane.jpg").read_bytes()).shape == (720, 1280, 3)


@pytest.mark.parametrize("data", [b"", b"not a jpeg at all", b"\xff\xd8\xff\xe0" + bytes(100), "str"])
def test_decode_jpeg_rejects_garbage(data: object) -> None:
    with pytest.raises(ValueError):
        decode_jpeg(data)  # type: ignore[arg-type]


def test_decode_jpeg_truncated(bus: np.ndarray) -> None:
    buf = cv2.imencode(".jpg", bus)[1].tobytes()
    with pytest.raises(ValueError):
        decode_jpeg(buf[:20])


@pytest.mark.parametrize(
    ("image", "reason"),
    [
        (np.zeros((0, 10, 3), np.uint8), "empty"),
        (np.zeros((10, 10), np.uint8), "shape"),
        (np.zeros((10, 10, 4), np.uint8), "shape"),
        (np.zeros((10, 10, 3), np.float32), "uint8"),
        (np.zeros((8193, 1, 3), np.uint8), "exceeds"),
        ([[0, 0, 0]], "numpy"),
    ],
)
def test_bad_arrays(detector: PersonDetector, image: object, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        check_image(image)
    with pytest.raises(ValueError, match=reason):
        detector.detect(image)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=reason):
        detector.detect_many([np.zeros((32, 32, 3), np.uint8), image])  # type: ignore[list-item]


@pytest.mark.parametrize(
    ("field", "value"),
    [("imgsz", 100), ("imgsz", 0), ("conf", 0.0), ("conf", 1.5), ("iou", -1.0), ("threads", 0), ("max_det", 0)],
)
def test_config_validation(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        DetectorConfig(**{field: value})


def test_missing_weights(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="weights"):
        PersonDetector(weights=tmp_path / "nope.pt")


# --- ONNX Runtime backend -------------------------------------------------------------------------------------------


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of xyxy boxes."""
    lo, hi = np.maximum(a[:, None, :2], b[None, :, :2]), np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area = lambda x: np.prod(x[:, 2:] - x[:, :2], axis=1)  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter)


@pytest.fixture(scope="module")
def torch_detector() -> PersonDetector:
    return PersonDetector(DetectorConfig(threads=2, backend="torch"))


@pytest.fixture(scope="module")
def onnx_detector() -> PersonDetector:
    return PersonDetector(DetectorConfig(threads=2, backend="onnx"))


@pytest.mark.parametrize(("name", "count"), [("bus.jpg", 4), ("zidane.jpg", 2)])
def test_onnx_matches_torch(torch_detector: PersonDetector, onnx_detector: PersonDetector, name: str,
                            count: int) -> None:
    image = _read(name)
    ref, got = torch_detector.detect(image), onnx_detector.detect(image)
    assert len(ref) == len(got) == count
    iou = _iou(ref.boxes, got.boxes)
    assert (iou.max(axis=1) > 0.9).all() and len(set(iou.argmax(axis=1).tolist())) == count  # one-to-one
    order = iou.argmax(axis=1)
    np.testing.assert_allclose(got.boxes[order], ref.boxes, atol=3.0)
    np.testing.assert_allclose(got.confidence[order], ref.confidence, atol=0.02)
    assert got.keypoints.shape == (count, 17, 3) and got.keypoints.dtype == np.float32
    np.testing.assert_allclose(got.keypoints[order][..., :2], ref.keypoints[..., :2], atol=3.0)


def test_onnx_backend_is_set_up(onnx_detector: PersonDetector, bus: np.ndarray, zidane: np.ndarray) -> None:
    import torch

    assert onnx_detector.model_file.suffix == ".onnx" and onnx_detector.model_file.is_file()
    sha = sha256_file(onnx_detector.weights)[:16]
    assert onnx_detector.model_file.name.endswith(f"-{sha}-640.onnx")
    session = onnx_detector.model.predictor.model.backend.session
    assert session.get_session_options().intra_op_num_threads == 2
    one = PersonDetector(DetectorConfig(threads=1, backend="onnx"))
    assert one.model.predictor.model.backend.session.get_session_options().intra_op_num_threads == 1
    assert torch.get_num_threads() == 1  # Ultralytics' own reset to cores-1 is undone after its set-up
    torch.set_num_threads(2)
    many = onnx_detector.detect_many([bus, zidane])  # a fixed batch-1 graph: Ultralytics runs the batch in turn
    assert [len(p) for p in many] == [4, 2]


def test_torch_threads_survive_ultralytics_setup() -> None:
    import torch

    PersonDetector(DetectorConfig(threads=2, backend="torch"))
    assert torch.get_num_threads() == 2


def test_export_is_cached_by_sha_and_size(tmp_path: Path) -> None:
    weights = default_weights()
    first = exported_onnx(weights, 320, cache=tmp_path)
    assert first.parent == tmp_path and first.stat().st_size > 1_000_000
    assert first.name == f"{weights.stem}-{sha256_file(weights)[:16]}-320.onnx"
    mtime = first.stat().st_mtime_ns
    assert exported_onnx(weights, 320, cache=tmp_path) == first and first.stat().st_mtime_ns == mtime  # reused
    assert [p.name for p in tmp_path.iterdir()] == [first.name]  # no temp folder or half file left behind
    small = PersonDetector(DetectorConfig(imgsz=320, backend="onnx"), weights=weights)
    assert small.model_file.name.endswith("-320.onnx")
    assert len(small.detect(_read("zidane.jpg"))) == 2


def test_cache_dir_follows_dreus_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DREUS_HOME", str(tmp_path))
    assert cache_dir() == tmp_path / "cache"
    monkeypatch.delenv("DREUS_HOME")
    assert cache_dir().parent == Path(tempfile.gettempdir())


def test_concurrent_exports_never_share_a_half_file(tmp_path: Path) -> None:
    """Two processes exporting into one empty cache at once: both get a complete, loadable graph."""
    code = ("import sys; from pathlib import Path; from services.perception.detector import default_weights, "
            "exported_onnx; print(exported_onnx(default_weights(), 256, cache=Path(sys.argv[1])))")
    root = Path(__file__).resolve().parents[1]
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], cwd=root, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err[-2000:] for _, err in outs]
    paths = {Path(out.strip().splitlines()[-1]) for out, _ in outs}
    assert len(paths) == 1 and [p.name for p in tmp_path.iterdir()] == [next(iter(paths)).name]
    import onnx

    onnx.checker.check_model(str(next(iter(paths))))


@pytest.mark.parametrize("backend", ["tensorrt", "", "ONNX", None])
def test_bad_backend(backend: object) -> None:
    with pytest.raises(ValueError, match="backend"):
        DetectorConfig(backend=backend)  # type: ignore[arg-type]


def test_rect_needs_torch() -> None:
    assert DetectorConfig(rect=True, backend="torch").rect
    with pytest.raises(ValueError, match="rect"):
        DetectorConfig(rect=True, backend="onnx")
