from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Sighting(_message.Message):
    __slots__ = ("schema", "write_id", "uav_id", "tick", "time_s", "x", "y", "confidence", "emotion_scores", "encoding", "track_id", "face_jpeg")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    WRITE_ID_FIELD_NUMBER: _ClassVar[int]
    UAV_ID_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    TIME_S_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    EMOTION_SCORES_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    FACE_JPEG_FIELD_NUMBER: _ClassVar[int]
    schema: int
    write_id: str
    uav_id: int
    tick: int
    time_s: float
    x: float
    y: float
    confidence: float
    emotion_scores: _containers.RepeatedScalarFieldContainer[float]
    encoding: _containers.RepeatedScalarFieldContainer[float]
    track_id: int
    face_jpeg: bytes
    def __init__(self, schema: _Optional[int] = ..., write_id: _Optional[str] = ..., uav_id: _Optional[int] = ..., tick: _Optional[int] = ..., time_s: _Optional[float] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., confidence: _Optional[float] = ..., emotion_scores: _Optional[_Iterable[float]] = ..., encoding: _Optional[_Iterable[float]] = ..., track_id: _Optional[int] = ..., face_jpeg: _Optional[bytes] = ...) -> None: ...

class CoveredCells(_message.Message):
    __slots__ = ("schema", "write_id", "uav_id", "tick", "episode", "cells")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    WRITE_ID_FIELD_NUMBER: _ClassVar[int]
    UAV_ID_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    CELLS_FIELD_NUMBER: _ClassVar[int]
    schema: int
    write_id: str
    uav_id: int
    tick: int
    episode: int
    cells: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, schema: _Optional[int] = ..., write_id: _Optional[str] = ..., uav_id: _Optional[int] = ..., tick: _Optional[int] = ..., episode: _Optional[int] = ..., cells: _Optional[_Iterable[int]] = ...) -> None: ...

class DamageAssessment(_message.Message):
    __slots__ = ("schema", "write_id", "building_id", "severity", "uav_id", "tick", "x", "y")
    class Severity(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        SEVERITY_UNSPECIFIED: _ClassVar[DamageAssessment.Severity]
        MINOR: _ClassVar[DamageAssessment.Severity]
        MODERATE: _ClassVar[DamageAssessment.Severity]
        SEVERE: _ClassVar[DamageAssessment.Severity]
    SEVERITY_UNSPECIFIED: DamageAssessment.Severity
    MINOR: DamageAssessment.Severity
    MODERATE: DamageAssessment.Severity
    SEVERE: DamageAssessment.Severity
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    WRITE_ID_FIELD_NUMBER: _ClassVar[int]
    BUILDING_ID_FIELD_NUMBER: _ClassVar[int]
    SEVERITY_FIELD_NUMBER: _ClassVar[int]
    UAV_ID_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    schema: int
    write_id: str
    building_id: int
    severity: DamageAssessment.Severity
    uav_id: int
    tick: int
    x: int
    y: int
    def __init__(self, schema: _Optional[int] = ..., write_id: _Optional[str] = ..., building_id: _Optional[int] = ..., severity: _Optional[_Union[DamageAssessment.Severity, str]] = ..., uav_id: _Optional[int] = ..., tick: _Optional[int] = ..., x: _Optional[int] = ..., y: _Optional[int] = ...) -> None: ...

class Ack(_message.Message):
    __slots__ = ("schema", "write_ids")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    WRITE_IDS_FIELD_NUMBER: _ClassVar[int]
    schema: int
    write_ids: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, schema: _Optional[int] = ..., write_ids: _Optional[_Iterable[str]] = ...) -> None: ...

class RewardMap(_message.Message):
    __slots__ = ("schema", "mission", "episode", "tick", "size_x", "size_y", "rewards", "covered")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    MISSION_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    SIZE_X_FIELD_NUMBER: _ClassVar[int]
    SIZE_Y_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    COVERED_FIELD_NUMBER: _ClassVar[int]
    schema: int
    mission: str
    episode: int
    tick: int
    size_x: int
    size_y: int
    rewards: bytes
    covered: int
    def __init__(self, schema: _Optional[int] = ..., mission: _Optional[str] = ..., episode: _Optional[int] = ..., tick: _Optional[int] = ..., size_x: _Optional[int] = ..., size_y: _Optional[int] = ..., rewards: _Optional[bytes] = ..., covered: _Optional[int] = ...) -> None: ...

class KnownSurvivor(_message.Message):
    __slots__ = ("id", "x", "y", "last_seen_s", "priority", "emotion", "status")
    ID_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    LAST_SEEN_S_FIELD_NUMBER: _ClassVar[int]
    PRIORITY_FIELD_NUMBER: _ClassVar[int]
    EMOTION_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    id: int
    x: float
    y: float
    last_seen_s: float
    priority: float
    emotion: str
    status: str
    def __init__(self, id: _Optional[int] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., last_seen_s: _Optional[float] = ..., priority: _Optional[float] = ..., emotion: _Optional[str] = ..., status: _Optional[str] = ...) -> None: ...

class KnownSurvivors(_message.Message):
    __slots__ = ("schema", "mission", "survivors")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    MISSION_FIELD_NUMBER: _ClassVar[int]
    SURVIVORS_FIELD_NUMBER: _ClassVar[int]
    schema: int
    mission: str
    survivors: _containers.RepeatedCompositeFieldContainer[KnownSurvivor]
    def __init__(self, schema: _Optional[int] = ..., mission: _Optional[str] = ..., survivors: _Optional[_Iterable[_Union[KnownSurvivor, _Mapping]]] = ...) -> None: ...
