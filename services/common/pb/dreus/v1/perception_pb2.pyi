from . import world_pb2 as _world_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class PersonBoxes(_message.Message):
    __slots__ = ("schema", "tick", "uav_id", "persons")
    class Person(_message.Message):
        __slots__ = ("track_id", "x0", "y0", "x1", "y1", "confidence", "keypoints")
        TRACK_ID_FIELD_NUMBER: _ClassVar[int]
        X0_FIELD_NUMBER: _ClassVar[int]
        Y0_FIELD_NUMBER: _ClassVar[int]
        X1_FIELD_NUMBER: _ClassVar[int]
        Y1_FIELD_NUMBER: _ClassVar[int]
        CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
        KEYPOINTS_FIELD_NUMBER: _ClassVar[int]
        track_id: int
        x0: float
        y0: float
        x1: float
        y1: float
        confidence: float
        keypoints: _containers.RepeatedScalarFieldContainer[float]
        def __init__(self, track_id: _Optional[int] = ..., x0: _Optional[float] = ..., y0: _Optional[float] = ..., x1: _Optional[float] = ..., y1: _Optional[float] = ..., confidence: _Optional[float] = ..., keypoints: _Optional[_Iterable[float]] = ...) -> None: ...
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    UAV_ID_FIELD_NUMBER: _ClassVar[int]
    PERSONS_FIELD_NUMBER: _ClassVar[int]
    schema: int
    tick: int
    uav_id: int
    persons: _containers.RepeatedCompositeFieldContainer[PersonBoxes.Person]
    def __init__(self, schema: _Optional[int] = ..., tick: _Optional[int] = ..., uav_id: _Optional[int] = ..., persons: _Optional[_Iterable[_Union[PersonBoxes.Person, _Mapping]]] = ...) -> None: ...

class FaceCrops(_message.Message):
    __slots__ = ("schema", "tick", "uav_id", "faces")
    class Face(_message.Message):
        __slots__ = ("track_id", "image", "x0", "y0", "x1", "y1", "ground_x", "ground_y", "crop_x0", "crop_y0", "encode", "confidence", "format", "pad_grey")
        class Format(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
            __slots__ = ()
            FORMAT_UNSPECIFIED: _ClassVar[FaceCrops.Face.Format]
            PNG: _ClassVar[FaceCrops.Face.Format]
        FORMAT_UNSPECIFIED: FaceCrops.Face.Format
        PNG: FaceCrops.Face.Format
        TRACK_ID_FIELD_NUMBER: _ClassVar[int]
        IMAGE_FIELD_NUMBER: _ClassVar[int]
        X0_FIELD_NUMBER: _ClassVar[int]
        Y0_FIELD_NUMBER: _ClassVar[int]
        X1_FIELD_NUMBER: _ClassVar[int]
        Y1_FIELD_NUMBER: _ClassVar[int]
        GROUND_X_FIELD_NUMBER: _ClassVar[int]
        GROUND_Y_FIELD_NUMBER: _ClassVar[int]
        CROP_X0_FIELD_NUMBER: _ClassVar[int]
        CROP_Y0_FIELD_NUMBER: _ClassVar[int]
        ENCODE_FIELD_NUMBER: _ClassVar[int]
        CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
        FORMAT_FIELD_NUMBER: _ClassVar[int]
        PAD_GREY_FIELD_NUMBER: _ClassVar[int]
        track_id: int
        image: bytes
        x0: float
        y0: float
        x1: float
        y1: float
        ground_x: float
        ground_y: float
        crop_x0: float
        crop_y0: float
        encode: bool
        confidence: float
        format: FaceCrops.Face.Format
        pad_grey: float
        def __init__(self, track_id: _Optional[int] = ..., image: _Optional[bytes] = ..., x0: _Optional[float] = ..., y0: _Optional[float] = ..., x1: _Optional[float] = ..., y1: _Optional[float] = ..., ground_x: _Optional[float] = ..., ground_y: _Optional[float] = ..., crop_x0: _Optional[float] = ..., crop_y0: _Optional[float] = ..., encode: _Optional[bool] = ..., confidence: _Optional[float] = ..., format: _Optional[_Union[FaceCrops.Face.Format, str]] = ..., pad_grey: _Optional[float] = ...) -> None: ...
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    UAV_ID_FIELD_NUMBER: _ClassVar[int]
    FACES_FIELD_NUMBER: _ClassVar[int]
    schema: int
    tick: int
    uav_id: int
    faces: _containers.RepeatedCompositeFieldContainer[FaceCrops.Face]
    def __init__(self, schema: _Optional[int] = ..., tick: _Optional[int] = ..., uav_id: _Optional[int] = ..., faces: _Optional[_Iterable[_Union[FaceCrops.Face, _Mapping]]] = ...) -> None: ...

class PerceptionJob(_message.Message):
    __slots__ = ("schema", "job_id", "stage", "frame", "persons", "faces")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    JOB_ID_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    PERSONS_FIELD_NUMBER: _ClassVar[int]
    FACES_FIELD_NUMBER: _ClassVar[int]
    schema: int
    job_id: int
    stage: str
    frame: _world_pb2.CameraFrame
    persons: PersonBoxes
    faces: FaceCrops
    def __init__(self, schema: _Optional[int] = ..., job_id: _Optional[int] = ..., stage: _Optional[str] = ..., frame: _Optional[_Union[_world_pb2.CameraFrame, _Mapping]] = ..., persons: _Optional[_Union[PersonBoxes, _Mapping]] = ..., faces: _Optional[_Union[FaceCrops, _Mapping]] = ...) -> None: ...

class Described(_message.Message):
    __slots__ = ("track_id", "emotion_scores", "encoding", "face_jpeg")
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    EMOTION_SCORES_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    FACE_JPEG_FIELD_NUMBER: _ClassVar[int]
    track_id: int
    emotion_scores: _containers.RepeatedScalarFieldContainer[float]
    encoding: _containers.RepeatedScalarFieldContainer[float]
    face_jpeg: bytes
    def __init__(self, track_id: _Optional[int] = ..., emotion_scores: _Optional[_Iterable[float]] = ..., encoding: _Optional[_Iterable[float]] = ..., face_jpeg: _Optional[bytes] = ...) -> None: ...

class PerceptionResult(_message.Message):
    __slots__ = ("schema", "job_id", "stage", "replica", "persons", "faces", "described", "busy_ms", "error")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    JOB_ID_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    REPLICA_FIELD_NUMBER: _ClassVar[int]
    PERSONS_FIELD_NUMBER: _ClassVar[int]
    FACES_FIELD_NUMBER: _ClassVar[int]
    DESCRIBED_FIELD_NUMBER: _ClassVar[int]
    BUSY_MS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    schema: int
    job_id: int
    stage: str
    replica: int
    persons: PersonBoxes
    faces: FaceCrops
    described: _containers.RepeatedCompositeFieldContainer[Described]
    busy_ms: float
    error: str
    def __init__(self, schema: _Optional[int] = ..., job_id: _Optional[int] = ..., stage: _Optional[str] = ..., replica: _Optional[int] = ..., persons: _Optional[_Union[PersonBoxes, _Mapping]] = ..., faces: _Optional[_Union[FaceCrops, _Mapping]] = ..., described: _Optional[_Iterable[_Union[Described, _Mapping]]] = ..., busy_ms: _Optional[float] = ..., error: _Optional[str] = ...) -> None: ...

class WorkerReady(_message.Message):
    __slots__ = ("schema", "stage", "replica", "credits")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    REPLICA_FIELD_NUMBER: _ClassVar[int]
    CREDITS_FIELD_NUMBER: _ClassVar[int]
    schema: int
    stage: str
    replica: int
    credits: int
    def __init__(self, schema: _Optional[int] = ..., stage: _Optional[str] = ..., replica: _Optional[int] = ..., credits: _Optional[int] = ...) -> None: ...

class PerceptionStats(_message.Message):
    __slots__ = ("schema", "frames_in", "sightings", "bad_frames", "stages", "bad_face_crops")
    class Stage(_message.Message):
        __slots__ = ("stage", "depth", "replicas", "in_flight", "done", "dropped", "failed", "requeued", "wait_p50_ms", "wait_p99_ms", "busy_p50_ms", "busy_p99_ms")
        STAGE_FIELD_NUMBER: _ClassVar[int]
        DEPTH_FIELD_NUMBER: _ClassVar[int]
        REPLICAS_FIELD_NUMBER: _ClassVar[int]
        IN_FLIGHT_FIELD_NUMBER: _ClassVar[int]
        DONE_FIELD_NUMBER: _ClassVar[int]
        DROPPED_FIELD_NUMBER: _ClassVar[int]
        FAILED_FIELD_NUMBER: _ClassVar[int]
        REQUEUED_FIELD_NUMBER: _ClassVar[int]
        WAIT_P50_MS_FIELD_NUMBER: _ClassVar[int]
        WAIT_P99_MS_FIELD_NUMBER: _ClassVar[int]
        BUSY_P50_MS_FIELD_NUMBER: _ClassVar[int]
        BUSY_P99_MS_FIELD_NUMBER: _ClassVar[int]
        stage: str
        depth: int
        replicas: int
        in_flight: int
        done: int
        dropped: int
        failed: int
        requeued: int
        wait_p50_ms: float
        wait_p99_ms: float
        busy_p50_ms: float
        busy_p99_ms: float
        def __init__(self, stage: _Optional[str] = ..., depth: _Optional[int] = ..., replicas: _Optional[int] = ..., in_flight: _Optional[int] = ..., done: _Optional[int] = ..., dropped: _Optional[int] = ..., failed: _Optional[int] = ..., requeued: _Optional[int] = ..., wait_p50_ms: _Optional[float] = ..., wait_p99_ms: _Optional[float] = ..., busy_p50_ms: _Optional[float] = ..., busy_p99_ms: _Optional[float] = ...) -> None: ...
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    FRAMES_IN_FIELD_NUMBER: _ClassVar[int]
    SIGHTINGS_FIELD_NUMBER: _ClassVar[int]
    BAD_FRAMES_FIELD_NUMBER: _ClassVar[int]
    STAGES_FIELD_NUMBER: _ClassVar[int]
    BAD_FACE_CROPS_FIELD_NUMBER: _ClassVar[int]
    schema: int
    frames_in: int
    sightings: int
    bad_frames: int
    stages: _containers.RepeatedCompositeFieldContainer[PerceptionStats.Stage]
    bad_face_crops: int
    def __init__(self, schema: _Optional[int] = ..., frames_in: _Optional[int] = ..., sightings: _Optional[int] = ..., bad_frames: _Optional[int] = ..., stages: _Optional[_Iterable[_Union[PerceptionStats.Stage, _Mapping]]] = ..., bad_face_crops: _Optional[int] = ...) -> None: ...
