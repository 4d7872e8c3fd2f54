"""`dreus perceive`'s chain and the bus pipeline give the same persons, faces, emotions and encodings on the same
frames.

The bus path runs in-process: the manager's pure core (``Pipeline``) hands its jobs to one real ``StageWorker`` per
stage and gets their results back, exactly the messages the processes exchange over Zenoh, without Zenoh. The
frames are the camera renderer's (four survivors at the lowest altitude, faces 32-45 px), as JPEG, the way the env
publishes them; the chain gets the same JPEG decoded, which is what the detect worker sees. Two UAV streams of three
frames each: frame 1 is untracked (ByteTrack confirms on a track's second frame), frame 2 encodes the new tracks,
frame 3 reuses their encodings.

The describe stage sees each face only through its crop, sent as PNG: lossless, so it works on the frame's own
pixels and its emotion scores and 128-d encodings equal the chain's (to ``ATOL``; they are in fact bit-identical
on these frames: same pixels, same models, same threads). The quality-92 JPEG crop it used to get moved an
encoding by 0.06-0.19.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import empty_world

from services.common import codec
from services.env.camera import Camera, CameraConfig
from services.perception.chain import Chain
from services.perception.detector import Persons, decode_jpeg
from services.perception.encodings import EncodingRule
from services.perception.pipeline import Pipeline, PipelineConfig, view_of
from services.perception.stages import StageWorker

SURVIVORS = [(5.25, 5.1), (5.75, 5.1), (5.25, 5.55), (5.75, 5.55)]
STREAMS = {0: 5, 1: 2}  # UAV -> camera seed: 3 and 2 faces found, 32-39 px, on rendered frames
TICKS = (1, 2, 3)
#: Largest difference allowed between the two paths' emotion scores and encodings (float32 values in [0, 1] and
#: about [-0.3, 0.3]): room for a float summation order only, 4 orders of magnitude under what a lossy crop does.
ATOL = 1e-5


def camera_frame(uav: int, seed: int, tick: int) -> codec.CameraFrame:
    w = empty_world(survivors=len(SURVIVORS))
    w.place_uavs(np.array([[5, 5, 1]]))
    xy = np.asarray(SURVIVORS, np.float64)
    w.place_survivors(np.floor(xy).astype(np.intp))
    w.mobility.pos[:] = xy
    cam = Camera(CameraConfig(), w.cfg, seed)
    image, _, gv = cam.render(w, 0)
    x, y = gv.cx - 0.5, gv.cy - 0.5
    return codec.CameraFrame(schema=1, tick=tick, uav_id=uav, jpeg=cam.encode(image), x=x, y=y, z=1,
                             width=gv.width, height=gv.height, cell_m=w.cfg.cell_m, time_s=10.0 * tick,
                             view_cells=gv.view_cells)


@pytest.fixture(scope="module")
def frames() -> list[codec.CameraFrame]:
    """Both streams' frames, interleaved by tick as a swarm's cameras send them."""
    return [camera_frame(uav, seed, tick) for tick in TICKS for uav, seed in STREAMS.items()]


@pytest.fixture(scope="module")
def chain() -> Chain:
    return Chain()


@pytest.fixture(scope="module")
def workers() -> dict[str, StageWorker]:
    return {s: StageWorker(s) for s in codec.PERCEPTION_STAGES}


def _key(face) -> tuple[int, ...]:
    return tuple(int(v) for v in face)


def run_chain(chain: Chain, frames: list[codec.CameraFrame], monkeypatch: pytest.MonkeyPatch,
              rule: EncodingRule) -> tuple[dict, dict]:
    """Per frame (uav, tick): (persons as (box, track), faces, {face: fresh encoding}, {face: emotion scores});
    and the encode counts. Both are recorded as the models return them (float32), not as ``Person`` rounds them."""
    monkeypatch.setattr(chain, "cfg", dataclasses.replace(chain.cfg, encoding=rule))
    monkeypatch.setattr(chain, "encodings", rule.cache())
    fresh: dict[tuple[int, ...], np.ndarray] = {}
    encode = chain.encoder.encode

    def recorded(image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        vectors = encode(image, boxes)
        fresh.update((_key(b), v) for b, v in zip(boxes, vectors, strict=True))
        return vectors

    monkeypatch.setattr(chain.encoder, "encode", recorded)
    scores: list[np.ndarray] = []
    predict = chain.emotions.predict
    monkeypatch.setattr(chain.emotions, "predict", lambda crops: scores.append(predict(crops)) or scores[-1])
    counts = dict(chain.encode_counts)
    out = {}
    for f in frames:
        fresh.clear()
        scores.clear()
        persons = chain.run(decode_jpeg(f.jpeg), uav_id=f.uav_id)
        faced = [_key(p.face) for p in persons if p.face is not None]  # the order the chain's emotions come in
        emotions = dict(zip(faced, scores[0], strict=True)) if faced else {}
        out[f.uav_id, f.tick] = ([(p.box, p.track_id) for p in persons], sorted(faced), dict(fresh), emotions)
    for uav in STREAMS:
        chain.forget(uav)
    return out, {k: v - counts[k] for k, v in chain.encode_counts.items()}


def run_bus(workers: dict[str, StageWorker], frames: list[codec.CameraFrame], rule: EncodingRule):
    """The same, through the manager's core and the stage workers; plus every frame's persons and sightings."""
    pipe = Pipeline(PipelineConfig(encoding=rule))
    for stage in codec.PERCEPTION_STAGES:
        pipe.ready(stage, "0", 1)
    out, seen = {}, {}
    for f in frames:
        pipe.frame(f)
        found, faces, fresh, sightings, described, emotions = Persons.empty(), [], {}, [], [], {}
        while jobs := pipe.dispatch():
            for stage, _, job in jobs:
                res = workers[stage].handle(job)
                assert res.error == "", res.error
                sightings += pipe.result(res)
                if stage == "face":
                    found, faces = Persons.from_msg(job.persons), sorted(_key((c.x0, c.y0, c.x1, c.y1))
                                                                         for c in res.faces.faces)
                elif stage == "describe":
                    described = [(c.x0, c.y0, c.x1, c.y1) for c in job.faces.faces]
                    fresh.update((_key((c.x0, c.y0, c.x1, c.y1)), np.array(d.encoding, np.float32))
                                 for c, d in zip(job.faces.faces, res.described, strict=True) if d.encoding)
                    emotions.update((_key((c.x0, c.y0, c.x1, c.y1)), np.array(d.emotion_scores, np.float32))
                                    for c, d in zip(job.faces.faces, res.described, strict=True))
        persons = [([round(float(v), 1) for v in b], t) for b, t in zip(found.boxes, found.track_id.tolist(),
                                                                        strict=True)]
        out[f.uav_id, f.tick] = (persons, faces, fresh, emotions)
        seen[f.uav_id, f.tick] = (f, found, described, sightings)
    return out, dict(pipe.encode_counts), seen


@pytest.mark.parametrize("min_px", [EncodingRule().min_px, 36.0])
def test_the_chain_and_the_bus_give_the_same_persons_faces_emotions_and_encodings(chain, workers, frames,
                                                                                  monkeypatch, min_px: float) -> None:
    """At the default rule every face is encoded; at 36 px the 32-35 px faces get none, on both paths (the bus
    used to measure max(w, h) and have no minimum at all). Every face's emotion scores and every fresh encoding
    are the chain's to ``ATOL``."""
    rule = EncodingRule(min_px=min_px)
    by_chain, chain_counts = run_chain(chain, frames, monkeypatch, rule)
    by_bus, bus_counts, _ = run_bus(workers, frames, rule)
    assert by_chain.keys() == by_bus.keys()
    for frame_id in by_chain:
        (c_persons, c_faces, c_fresh, c_emotions), (b_persons, b_faces, b_fresh, b_emotions) = (by_chain[frame_id],
                                                                                                by_bus[frame_id])
        assert c_persons == b_persons, frame_id  # boxes (to 0.1 px, as the chain reports them) and track ids
        assert c_faces == b_faces, frame_id
        assert c_fresh.keys() == b_fresh.keys(), frame_id  # the same faces encoded in this frame
        for face, v in c_fresh.items():
            assert v.shape == b_fresh[face].shape == (128,)
            np.testing.assert_allclose(b_fresh[face], v, rtol=0, atol=ATOL, err_msg=str((frame_id, face)))
        assert c_emotions.keys() == b_emotions.keys() == set(c_faces), frame_id  # every face described
        for face, p in c_emotions.items():
            assert p.shape == b_emotions[face].shape == (7,)
            np.testing.assert_allclose(b_emotions[face], p, rtol=0, atol=ATOL, err_msg=str((frame_id, face)))
    assert chain_counts == bus_counts
    n_faces = sum(len(faces) for _, faces, _, _ in by_chain.values())
    assert n_faces == len(TICKS) * 5  # 3 + 2 faces a tick, every tick
    tracked = [t for persons, _, _, _ in by_chain.values() for _, t in persons]
    assert 0 in tracked and any(tracked)  # the untracked first frames and the tracked later ones
    sizes = sorted({EncodingRule.side(f) for _, faces, _, _ in by_chain.values() for f in faces})
    assert sizes[0] < 36.0 <= sizes[-1]  # so min_px 36 parts the faces
    small = len(TICKS) * sum(EncodingRule.side(f) < min_px for f in by_chain[0, 1][1] + by_chain[1, 1][1])
    assert chain_counts["too_small"] == small and (small > 0) == (min_px > 24)
    assert chain_counts["encoded"] == 2 * (n_faces // len(TICKS) - small // len(TICKS))  # frames 1 and 2
    assert chain_counts["reused"] == n_faces - small - chain_counts["encoded"]  # frame 3: from the cache


def test_every_sighting_is_at_its_person_s_feet_tracked_or_not(workers, frames) -> None:
    """Each sighting's ground position is its person's feet through the frame's view, on the untracked first
    frames (faces with track id 0: they carry no person index) as on the tracked ones; none at the map's origin.
    A face's person is found here as the face stage found it: the one whose confident nose or eyes it holds."""
    _, _, seen = run_bus(workers, frames, EncodingRule())
    untracked_faces = 0
    for (uav, tick), (f, found, faces, sightings) in seen.items():
        feet = view_of(f).feet(found.boxes.astype(np.float64))
        if tick < 3:  # frame 3: every track was reported within resend_s and brings nothing new
            assert sightings, (uav, tick)
        for s in sightings:
            assert (s.x, s.y) != (0.0, 0.0)
            suffix = s.write_id.rsplit("-", 1)[1]
            if s.track_id:
                (i,) = np.flatnonzero(found.track_id == s.track_id)
            elif suffix.startswith("0u"):  # an untracked faceless person: its index
                i = int(suffix[2:])
            else:  # an untracked face, p-{uav}-{tick}-0f{face}
                x0, y0, x1, y1 = faces[int(suffix[2:])]
                kps = found.keypoints[:, :3]  # nose, left eye, right eye
                inside = (kps[..., 2] >= 0.5) & (x0 <= kps[..., 0]) & (kps[..., 0] <= x1) & (y0 <= kps[..., 1]) & (
                    kps[..., 1] <= y1)
                (i,) = np.flatnonzero(inside.any(axis=1))
                untracked_faces += 1
            np.testing.assert_allclose((s.x, s.y), feet[i], atol=1e-5, err_msg=s.write_id)
    assert untracked_faces == 5  # every face of the two streams' first frames
