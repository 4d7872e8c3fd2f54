"""The queue manager's core without the bus or the models: dispatch, requeue, tracking, sightings."""

from __future__ import annotations

import numpy as np
import pytest

from services.common import codec
from services.common.config import ConfigError
from services.perception.pipeline import Pipeline, PipelineConfig, view_of

JPEG = b"\xff\xd8\xff\xe0" + bytes(20)
PNG = codec.FaceCrops.Face.PNG  # the pure core never opens a crop: the bytes are a stand-in
CROP = b"\x89PNG\r\n\x1a\n"


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def frame(uav: int, tick: int, x: float = 10.0, y: float = 10.0) -> codec.CameraFrame:
    return codec.CameraFrame(schema=1, tick=tick, uav_id=uav, jpeg=JPEG, x=x, y=y, z=1, width=640, height=640,
                             cell_m=10.0, time_s=10.0 * tick, view_cells=1.0)


def persons(*boxes: tuple[float, float, float, float]) -> codec.PersonBoxes:
    return codec.PersonBoxes(schema=1, persons=[
        codec.PersonBoxes.Person(x0=b[0], y0=b[1], x1=b[2], y1=b[3], confidence=0.9, keypoints=[0.0] * 51)
        for b in boxes])


def result(job: codec.PerceptionJob, replica: str, **fields) -> codec.PerceptionResult:
    fields.setdefault("stage", job.stage)
    return codec.PerceptionResult(schema=1, job_id=job.job_id, replica=int(replica), busy_ms=5.0, **fields)


def faces_for(job: codec.PerceptionJob, which: list[int]) -> codec.FaceCrops:
    out = codec.FaceCrops(schema=1)
    for i in which:
        p = job.persons.persons[i]
        out.faces.append(codec.FaceCrops.Face(track_id=p.track_id, image=CROP, format=PNG, x0=p.x0 + 10, y0=p.y0,
                                              x1=p.x0 + 40, y1=p.y0 + 30))
    return out


@pytest.fixture
def pipe() -> Pipeline:
    p = Pipeline(PipelineConfig(per_uav=2, total=8, job_timeout_s=5.0, resend_s=30.0), clock=Clock())
    for stage in ("detect", "face", "describe"):
        p.ready(stage, "0", 1)
    return p


def run_frame(p: Pipeline, f: codec.CameraFrame, boxes, with_face: list[int], encoding: bool = True):
    """One frame through all three stages; the sightings it produced."""
    p.frame(f)
    (stage, rep, job), = p.dispatch()
    assert stage == "detect" and job.frame.tick == f.tick
    out = p.result(result(job, rep, persons=persons(*boxes)))
    if not boxes:
        return out
    (stage, rep, job), = p.dispatch()
    assert stage == "face" and len(job.persons.persons) == len(boxes)
    out += p.result(result(job, rep, faces=faces_for(job, with_face)))
    if not with_face:
        return out
    (stage, rep, djob), = p.dispatch()
    assert stage == "describe"
    described = [codec.Described(track_id=fc.track_id, emotion_scores=[1 / 7] * 7,
                                 encoding=[0.1] * 128 if fc.encode and encoding else [])
                 for fc in djob.faces.faces]
    return out + p.result(result(djob, rep, described=described))


def test_a_frame_becomes_sightings_with_ground_positions_tracks_and_faces(pipe: Pipeline) -> None:
    boxes = [(100, 200, 160, 400), (400, 300, 460, 500)]
    first = run_frame(pipe, frame(3, 1), boxes, [0])
    # ByteTrack confirms tracks on a stream's second frame: before that, each person is reported untracked
    assert sorted((s.track_id, s.write_id, len(s.encoding)) for s in first) == [(0, "p-3-1-0f0", 128),
                                                                                (0, "p-3-1-0u1", 0)]
    second = run_frame(pipe, frame(3, 2), boxes, [0])
    assert len(second) == 2 and all(s.track_id > 0 and s.write_id == f"p-3-2-{s.track_id}" for s in second)
    by_face = {bool(s.emotion_scores): s for s in second}
    faced, faceless = by_face[True], by_face[False]
    assert len(faced.emotion_scores) == 7 and len(faced.encoding) == 128 and faceless.encoding == []
    # ground: the feet (bottom-centre of the box) through the frame's view, around the UAV cell centre
    feet = view_of(frame(3, 2)).feet(np.array(boxes, float))
    np.testing.assert_allclose(sorted((s.x, s.y) for s in second), sorted(map(tuple, feet.tolist())))
    assert all(10.0 <= s.x <= 11.0 and 10.0 <= s.y <= 11.0 for s in second)  # one cell in view
    assert run_frame(pipe, frame(3, 3), boxes, [0]) == []  # within resend_s and nothing new
    assert len(run_frame(pipe, frame(4, 1), boxes, [0])) == 2  # another UAV's stream has its own tracks


def test_every_sighting_is_at_its_person_s_feet_tracked_or_not(pipe: Pipeline) -> None:
    """Before ByteTrack confirms a track, a faced person's sighting went out at the map's origin (0, 0): a
    rescue team would have been sent to the corner of the map."""
    boxes = [(100, 200, 160, 400), (400, 300, 460, 500)]
    feet = view_of(frame(3, 1)).feet(np.array(boxes, float))
    for tick in (1, 2):  # tick 1: untracked, tick 2: tracked
        sent = run_frame(pipe, frame(3, tick), boxes, [0, 1])
        assert len(sent) == 2
        np.testing.assert_allclose(sorted((s.x, s.y) for s in sent), sorted(map(tuple, feet.tolist())))


def test_track_is_reported_again_after_resend_s_and_encoded_once(pipe: Pipeline) -> None:
    boxes = [(100, 200, 160, 400)]
    sent = []
    for tick in range(1, 9):  # 10 s a tick: resend after 30 s
        sent += run_frame(pipe, frame(1, tick), boxes, [0])
    assert [s.tick for s in sent] == [1, 2, 5, 8]  # tick 1: untracked, with its face
    # untracked at tick 1 (always encoded), then the track's face is encoded once and reused
    assert [bool(s.encoding) for s in sent] == [True, True, False, False]
    assert all(len(s.emotion_scores) == 7 for s in sent)


def test_frames_of_uavs_with_people_go_first_and_a_full_uav_drops_its_oldest(pipe: Pipeline) -> None:
    run_frame(pipe, frame(1, 1), [(1, 1, 50, 50)], [])  # UAV 1 had people in view
    run_frame(pipe, frame(2, 1), [], [])
    for tick in (2, 3, 4):
        pipe.frame(frame(2, tick))
        pipe.frame(frame(1, tick))
    assert pipe.queues["detect"].drops["source_full"] == 2  # per_uav=2: ticks 2 of each were dropped
    (_, rep, job), = pipe.dispatch()
    assert (job.frame.uav_id, job.frame.tick) == (1, 3)
    assert pipe.stats().stages[0].dropped == 2


def test_a_dead_worker_s_jobs_go_to_another_replica(pipe: Pipeline) -> None:
    pipe.ready("detect", "1", 1)
    pipe.frame(frame(1, 1))
    pipe.frame(frame(2, 1))
    sent = {job.frame.uav_id: rep for _, rep, job in pipe.dispatch()}
    assert sorted(sent.values()) == ["0", "1"]
    pipe.gone("detect", sent[1])
    assert pipe.dispatch() == []  # the other replica is busy: the requeued frame waits for it
    busy = [j for j in pipe._pending.values()][0]
    pipe.result(result(busy.work.job, busy.replica, persons=persons()))
    (_, rep, job), = pipe.dispatch()
    assert job.frame.uav_id == 1 and rep == sent[2]
    assert pipe.stats().stages[0].requeued == 1 and pipe.stats().stages[0].replicas == 1


def test_an_unanswered_job_is_queued_again_and_its_late_answer_ignored(pipe: Pipeline) -> None:
    pipe.frame(frame(1, 1))
    (_, rep, job), = pipe.dispatch()
    late = result(job, rep, persons=persons(), stage="detect")  # what the stuck worker answers, too late
    pipe.clock.t += 6.0
    assert pipe.expire() == 1
    (_, rep2, job2), = pipe.dispatch()
    assert job2.frame.tick == 1 and job2.job_id != late.job_id
    assert pipe.result(late) == []
    assert pipe.totals["late_results"] == 1


def test_a_refused_frame_is_counted_and_the_replica_freed(pipe: Pipeline) -> None:
    pipe.frame(frame(1, 1))
    (_, rep, job), = pipe.dispatch()
    assert pipe.result(result(job, rep, error="corrupt image payload")) == []
    stats = pipe.stats()
    assert stats.bad_frames == 1 and stats.stages[0].failed == 1 and stats.stages[0].in_flight == 0
    pipe.frame(frame(1, 2))
    assert len(pipe.dispatch()) == 1  # the credit came back


def test_config_is_checked() -> None:
    with pytest.raises(ConfigError, match="per_uav"):
        PipelineConfig(per_uav=0)


def test_an_untracked_faceless_person_is_reported_only_from_untracked_conf(pipe: Pipeline) -> None:
    pipe.frame(frame(1, 1))
    (_, rep, job), = pipe.dispatch()
    found = persons((10, 10, 60, 200), (300, 10, 360, 200))
    found.persons[1].confidence = 0.3  # under untracked_conf 0.5
    pipe.result(result(job, rep, persons=found))
    (_, rep, job), = pipe.dispatch()
    out = pipe.result(result(job, rep, faces=codec.FaceCrops(schema=1)))
    assert [(s.write_id, s.confidence) for s in out] == [("p-1-1-0u0", pytest.approx(0.9))]


def _face_job(p: Pipeline, boxes) -> codec.PerceptionJob:
    """One frame of UAV 1 through detect: the face job the manager sends on."""
    p.frame(frame(1, 1))
    (_, rep, job), = p.dispatch()
    p.result(result(job, rep, persons=persons(*boxes)))
    (stage, _, job), = p.dispatch()
    assert stage == "face"
    return job


def _faces(job: codec.PerceptionJob, *boxes) -> codec.FaceCrops:
    return codec.FaceCrops(schema=1, faces=[codec.FaceCrops.Face(track_id=0, image=CROP, format=PNG, x0=b[0], y0=b[1],
                                                                x1=b[2], y1=b[3]) for b in boxes])


def test_an_untracked_face_cut_past_its_person_s_box_is_at_that_person_s_feet(pipe: Pipeline) -> None:
    """Faces carry no person index: an untracked face's person is the untracked box that holds it, else the one
    it overlaps most, so its sighting is at that person's feet, not under the face nor at (0, 0)."""
    boxes = [(100, 200, 160, 400), (400, 300, 460, 500)]
    job = _face_job(pipe, boxes)
    assert [p.track_id for p in job.persons.persons] == [0, 0]  # a stream's first frame: nothing tracked yet
    faces = _faces(job, (410, 290, 440, 320), (110, 210, 140, 240))  # person 1's face pokes out of its box's top
    assert pipe.result(result(job, "0", faces=faces)) == []  # both persons have a face: describe reports them
    (_, rep, djob), = pipe.dispatch()
    feet = view_of(frame(1, 1)).feet(np.array(boxes, float))
    got = [(f.ground_x, f.ground_y) for f in djob.faces.faces]
    np.testing.assert_allclose(got, feet[[1, 0]], rtol=1e-6)
    described = [codec.Described(track_id=0, emotion_scores=[1 / 7] * 7) for _ in djob.faces.faces]
    sent = pipe.result(result(djob, rep, described=described))
    assert [s.write_id for s in sent] == ["p-1-1-0f0", "p-1-1-0f1"]
    np.testing.assert_allclose([(s.x, s.y) for s in sent], feet[[1, 0]], rtol=1e-6)


def test_the_manager_asks_for_encodings_by_the_chain_s_rule(pipe: Pipeline) -> None:
    """The encoding rule is the chain's (EncodingRule): size sqrt(w * h), none under 24 px. A 36 x 16 face is
    24 px (encoded), a 35 x 16 one 23.7 px (emotion only), whatever max(w, h) would say."""
    job = _face_job(pipe, [(100, 200, 160, 400), (400, 300, 460, 500)])
    pipe.result(result(job, "0", faces=_faces(job, (110, 210, 146, 226), (410, 310, 445, 326))))
    (_, _, djob), = pipe.dispatch()
    assert [f.encode for f in djob.faces.faces] == [True, False]
    assert pipe.encode_counts == {"encoded": 1, "reused": 0, "too_small": 1}


def test_a_detect_result_in_a_shape_the_manager_cannot_use_is_a_failed_job(pipe: Pipeline) -> None:
    pipe.frame(frame(1, 1))
    (_, rep, job), = pipe.dispatch()
    found = persons((10, 10, 60, 200))
    del found.persons[0].keypoints[3:]  # one (x, y, score) triple, not 17
    assert pipe.result(result(job, rep, persons=found)) == [] and pipe.dispatch() == []
    assert pipe.stats().bad_frames == 1 and pipe.stats().stages[0].failed == 1
