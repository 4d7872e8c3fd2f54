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
    image = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
    for fc in faces.faces.faces:
        assert fc.format == codec.FaceCrops.Face.PNG
        crop = cv2.imdecode(np.frombuffer(fc.image, np.uint8), cv2.IMREAD_UNCHANGED)
        # the crop holds the face with a margin, and its corner says where it was cut
        assert fc.crop_x0 <= fc.x0 and fc.crop_y0 <= fc.y0
        assert fc.crop_x0 + crop.shape[1] >= fc.x1 and fc.crop_y0 + crop.shape[0] >= fc.y1
        assert crop.shape[1] > fc.x1 - fc.x0
        # lossless: exactly the frame's pixels there
        cx, cy = int(fc.crop_x0), int(fc.crop_y0)
        assert np.array_equal(crop, image[cy:cy + crop.shape[0], cx:cx + crop.shape[1]])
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


def test_a_face_at_the_frame_s_edge_is_described_as_the_chain_describes_it(workers, zidane) -> None:
    """fer pads the frame where its crop passes the edge, with the grey of the frame's bottom rows: a crop's own
    bottom rows give another grey (here 3e-3 on a score), so the face stage sends the frame's (``pad_grey``)."""
    from services.perception.emotion import crop_face
    from services.perception.stages import decode_crop

    f = frame_of(zidane[:250])  # cut 8 px under Ancelotti's chin: fer's 10 px margin passes the bottom edge
    det = workers["detect"].handle(job("detect", frame=f))
    faces = workers["face"].handle(job("face", frame=f, persons=det.persons)).faces
    (fc,) = faces.faces
    fc.encode = True
    (d,) = workers["describe"].handle(job("describe", faces=faces)).described
    image = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
    x0, y0, x1, y1 = (int(v) for v in (fc.x0, fc.y0, fc.x1, fc.y1))
    assert y1 + 10 > image.shape[0]  # the case: fer's crop leaves the frame
    emotions, encoder = workers["describe"].emotions, workers["describe"].encoder
    chain = emotions.predict([crop_face(image, (x0, y0, x1 - x0, y1 - y0))])[0]  # what the chain computes
    np.testing.assert_array_equal(np.array(d.emotion_scores, np.float32), chain)
    whole = encoder.encode(image, np.array([[x0, y0, x1, y1]]))[0]
    np.testing.assert_array_equal(np.array(d.encoding, np.float32), whole)
    crop = decode_crop(fc)
    own = emotions.predict([crop_face(crop, (x0 - int(fc.crop_x0), y0 - int(fc.crop_y0), x1 - x0, y1 - y0))])[0]
    assert np.abs(own - chain).max() > 1e-3  # without the frame's pad grey the scores would differ


def _forged_png(width: int, height: int, idat: bytes) -> bytes:
    """A PNG whose chunks are well formed and checksummed around image data that is not a zlib stream: it passes
    the codec's checks (kind, size, CRCs) and fails only when decoded."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def test_a_crop_that_does_not_decode_is_refused_and_the_worker_goes_on(workers, zidane) -> None:
    """Through the manager's core: the codec passes such a crop (its checksums match), describe refuses it with a
    reason (the worker logs it), the manager counts the job failed, and the worker answers the next good job."""
    from services.perception.pipeline import Pipeline

    pipe = Pipeline()
    for stage in codec.PERCEPTION_STAGES:
        pipe.ready(stage, "0", 1)
    pipe.frame(frame_of(zidane))
    ((_, _, detect),) = pipe.dispatch()
    pipe.result(workers["detect"].handle(detect))
    ((_, _, face),) = pipe.dispatch()
    faced = workers["face"].handle(face)
    good = codec.FaceCrops()
    good.CopyFrom(faced.faces)
    fc = faced.faces.faces[0]
    fc.image = _forged_png(int(fc.x1 - fc.crop_x0), int(fc.y1 - fc.crop_y0), b"not a zlib stream")
    codec.validate(faced)  # well formed on the wire
    pipe.result(faced)
    ((stage, _, describe),) = pipe.dispatch()
    out = workers["describe"].handle(describe)
    assert stage == "describe" and "does not decode as a BGR image" in out.error and not out.described
    codec.validate(out)
    assert pipe.result(out) == [] and pipe.counts["describe"]["failed"] == 1 and pipe.totals["bad_frames"] == 1
    assert len(workers["describe"].handle(job("describe", faces=good)).described) == 1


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


def _described_through_the_manager(workers, image):
    """A frame through the manager's core and the three real workers, untracked: (pipeline, describe result)."""
    from services.perception.pipeline import Pipeline

    pipe = Pipeline()
    for stage in codec.PERCEPTION_STAGES:
        pipe.ready(stage, "0", 1)
    pipe.frame(frame_of(image))
    ((_, _, detect),) = pipe.dispatch()
    pipe.result(workers["detect"].handle(detect))
    ((_, _, face),) = pipe.dispatch()
    pipe.result(workers["face"].handle(face))
    ((_, _, describe),) = pipe.dispatch()
    return pipe, describe, workers["describe"].handle(describe)


def test_a_described_face_s_sighting_carries_its_thumbnail_the_chain_makes_the_same(workers, zidane) -> None:
    """describe cuts the face's thumbnail from its crop, the manager puts it on the sighting, and the in-process
    chain cuts the same bytes from the whole frame: a 64 px JPEG of a few KB."""
    from services.perception.chain import Chain, ChainConfig

    pipe, _, out = _described_through_the_manager(workers, zidane)
    (d,) = out.described
    sightings = pipe.result(out)
    face = [s for s in sightings if s.face_jpeg]
    assert len(face) == 1 and face[0].face_jpeg == d.face_jpeg and face[0].emotion_scores
    data = face[0].face_jpeg
    assert codec.face_jpeg_problem(data) is None and max(codec.jpeg_size(data)) == 64
    assert 500 < len(data) <= 4096  # 64 px, quality 80: a few KB (the cap is 16 KiB)
    thumb = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert thumb.shape[2] == 3 and thumb.std() > 10  # a picture, not a flat patch
    codec.validate(face[0])
    seen = cv2.imdecode(np.frombuffer(frame_of(zidane).jpeg, np.uint8), cv2.IMREAD_COLOR)  # what the workers saw
    persons = Chain(ChainConfig(encode=False)).run(seen)
    assert [p.face_jpeg for p in persons if p.face is not None] == [data]
    assert "face_jpeg" not in persons[0].to_dict()  # the JSON report of `dreus perceive` leaves it out


@pytest.mark.parametrize("bad", [b"\xff\xd8\xff\xe0 not a jpeg", "cut", "huge"])
def test_a_bad_thumbnail_from_describe_is_dropped_and_counted_and_its_sighting_still_sent(workers, zidane, bad):
    pipe, _, out = _described_through_the_manager(workers, zidane)
    good = out.described[0].face_jpeg
    if bad == "cut":
        bad = good[: len(good) // 2]
    elif bad == "huge":  # a whole JPEG, but over the 16 KiB cap (comment segments after the SOI)
        bad = good[:2] + (b"\xff\xfe\xff\xff" + b"x" * 65533) + good[2:]
    out.described[0].face_jpeg = bad
    codec.validate(out)  # the result is well formed: the thumbnail alone is bad
    sightings = pipe.result(out)
    assert len(sightings) == 1 and sightings[0].emotion_scores and sightings[0].face_jpeg == b""
    assert pipe.totals["bad_face_crops"] == 1 and pipe.stats().bad_face_crops == 1
