"""Each stage worker's job -> result on real photos from installed packages, and bad input refused."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.common import codec
from services.perception.stages import StageWorker

ASSETS = Path(importlib.util.find_spec("ultralytics").submodule_search_locations[0]) / "assets"


def frame_of(image: np.ndarray, tick: int = 1, uav: int = 2) -> codec.CameraFrame:
    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    h, w = image.shape[:2]
    return codec.CameraFrame(schema=1, tick=tick, uav_id=uav, jpeg=jpeg.tobytes(), x=5, y=5, z=1, width=w, height=h,
                             cell_m=10.0, time_s=10.0, view_cells=1.0)


@pytest.fixture(scope="module")
def workers() -> dict[str, StageWorker]:
    return {s: StageWorker(s) for s in codec.PERCEPTION_STAGES}


@pytest.fixture(scope="module")
def zidane() -> np.ndarray:
    return cv2.imread(str(ASSETS / "zidane.jpg"))


def job(stage: str, **parts) -> codec.PerceptionJob:
    return codec.PerceptionJob(schema=1, job_id=7, stage=stage, **parts)


def test_the_three_stages_turn_a_photo_into_described_faces(workers, zidane) -> None:
    f = frame_of(zidane)
    det = workers["detect"].handle(job("detect", frame=f), replica=3)
    assert (det.error, det.job_id, det.replica, det.stage) == ("", 7, 3, "detect")
    assert len(det.persons.persons) == 2 and det.busy_ms > 0
    assert all(len(p.keypoints) == 51 for p in det.persons.persons)
    codec.validate(det)
    for i, p in enumerate(det.persons.persons):  # the manager's tracker would set these
        p.track_id = i + 1
    faces = workers["face"].handle(job("face", frame=f, persons=det.persons))
    assert faces.error == "" and len(faces.faces.faces) == 1  # as the chain: Zidane's lowered head shows no face
    for fc in faces.faces.faces:
        crop = cv2.imdecode(np.frombuffer(fc.jpeg, np.uint8), cv2.IMREAD_COLOR)
        # the crop holds the face with a margin, and its corner says where it was cut
        assert fc.crop_x0 <= fc.x0 and fc.crop_y0 <= fc.y0
        assert fc.crop_x0 + crop.shape[1] >= fc.x1 and fc.crop_y0 + crop.shape[0] >= fc.y1
        assert crop.shape[1] > fc.x1 - fc.x0
    faces.faces.faces.append(faces.faces.faces[0])  # the same face again, under another track
    faces.faces.faces[1].track_id = 9
    for fc in faces.faces.faces:
        fc.encode = fc.track_id != 9  # the manager asks for encodings only where the track has none
    out = workers["describe"].handle(job("describe", faces=faces.faces))
    assert out.error == ""
    assert [d.track_id for d in out.described] == [fc.track_id for fc in faces.faces.faces]
    for d in out.described:
        assert len(d.emotion_scores) == 7 and sum(d.emotion_scores) == pytest.approx(1.0, abs=1e-3)
        assert len(d.encoding) == (0 if d.track_id == 9 else 128)
    assert out.described[0].emotion_scores == pytest.approx(out.described[1].emotion_scores)
    assert max(range(7), key=out.described[0].emotion_scores.__getitem__) == codec.EMOTIONS.index("neutral")


def test_the_described_encoding_matches_the_whole_frame_encoding(workers, zidane) -> None:
    """Cutting the face out with a margin must not change who it is (the crop is all describe sees)."""
    from services.perception.encodings import FaceEncoder, distance

    f = frame_of(zidane)
    det = workers["detect"].handle(job("detect", frame=f))
    faces = workers["face"].handle(job("face", frame=f, persons=det.persons)).faces
    for fc in faces.faces:
        fc.encode = True
    described = workers["describe"].handle(job("describe", faces=faces)).described
    image = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
    whole = FaceEncoder().encode(image, np.array([[fc.x0, fc.y0, fc.x1, fc.y1] for fc in faces.faces], int))
    for d, w in zip(described, whole, strict=True):
        assert distance(np.array(d.encoding), w) < 0.2


@pytest.mark.parametrize("bad, words", [
    (b"\xff\xd8\xff\xe0 not really a jpeg", "corrupt image"),
    (b"", "empty"),
])
def test_a_corrupt_frame_is_refused_with_a_reason(workers, bad: bytes, words: str) -> None:
    f = codec.CameraFrame(schema=1, tick=1, uav_id=0, jpeg=bad, width=640, height=480, cell_m=10.0)
    out = workers["detect"].handle(job("detect", frame=f))
    assert words in out.error and not out.persons.persons


def test_a_frame_of_the_wrong_size_or_an_oversized_one_is_refused(workers, zidane) -> None:
    f = frame_of(zidane)
    f.width = 640
    assert "its header says 640x720" in workers["detect"].handle(job("detect", frame=f)).error
    big = frame_of(np.zeros((16, 9000, 3), np.uint8))
    assert "exceeds" in workers["detect"].handle(job("detect", frame=big)).error
    # and the worker goes on: the next good frame is answered
    assert len(workers["detect"].handle(job("detect", frame=frame_of(zidane))).persons.persons) == 2


def test_a_job_for_another_stage_is_refused(workers, zidane) -> None:
    assert "a detect job sent to a face worker" in workers["face"].handle(job("detect", frame=frame_of(zidane))).error
