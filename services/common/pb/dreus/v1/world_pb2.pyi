from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Tick(_message.Message):
    __slots__ = ("schema", "mission", "tick", "episode", "world_time_s", "deadline_ms", "mission_over", "debris")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    MISSION_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    WORLD_TIME_S_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_MS_FIELD_NUMBER: _ClassVar[int]
    MISSION_OVER_FIELD_NUMBER: _ClassVar[int]
    DEBRIS_FIELD_NUMBER: _ClassVar[int]
    schema: int
    mission: str
    tick: int
    episode: int
    world_time_s: float
    deadline_ms: int
    mission_over: bool
    debris: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, schema: _Optional[int] = ..., mission: _Optional[str] = ..., tick: _Optional[int] = ..., episode: _Optional[int] = ..., world_time_s: _Optional[float] = ..., deadline_ms: _Optional[int] = ..., mission_over: _Optional[bool] = ..., debris: _Optional[_Iterable[int]] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("schema", "tick", "episode", "uav_id", "dim", "values", "last")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    UAV_ID_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    LAST_FIELD_NUMBER: _ClassVar[int]
    schema: int
    tick: int
    episode: int
    uav_id: int
    dim: int
    values: bytes
    last: bool
    def __init__(self, schema: _Optional[int] = ..., tick: _Optional[int] = ..., episode: _Optional[int] = ..., uav_id: _Optional[int] = ..., dim: _Optional[int] = ..., values: _Optional[bytes] = ..., last: _Optional[bool] = ...) -> None: ...

class Action(_message.Message):
    __slots__ = ("schema", "tick", "uav_id", "action")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    UAV_ID_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    schema: int
    tick: int
    uav_id: int
    action: int
    def __init__(self, schema: _Optional[int] = ..., tick: _Optional[int] = ..., uav_id: _Optional[int] = ..., action: _Optional[int] = ...) -> None: ...

class UavState(_message.Message):
    __slots__ = ("schema", "tick", "episode", "uav_id", "x", "y", "z", "collisions", "reward", "status", "encounter")
    class Status(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        STATUS_UNSPECIFIED: _ClassVar[UavState.Status]
        FLYING: _ClassVar[UavState.Status]
        HOVERING: _ClassVar[UavState.Status]
        LOST: _ClassVar[UavState.Status]
    STATUS_UNSPECIFIED: UavState.Status
    FLYING: UavState.Status
    HOVERING: UavState.Status
    LOST: UavState.Status
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    UAV_ID_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    COLLISIONS_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    ENCOUNTER_FIELD_NUMBER: _ClassVar[int]
    schema: int
    tick: int
    episode: int
    uav_id: int
    x: int
    y: int
    z: int
    collisions: int
    reward: float
    status: UavState.Status
    encounter: bool
    def __init__(self, schema: _Optional[int] = ..., tick: _Optional[int] = ..., episode: _Optional[int] = ..., uav_id: _Optional[int] = ..., x: _Optional[int] = ..., y: _Optional[int] = ..., z: _Optional[int] = ..., collisions: _Optional[int] = ..., reward: _Optional[float] = ..., status: _Optional[_Union[UavState.Status, str]] = ..., encounter: _Optional[bool] = ...) -> None: ...

class CameraFrame(_message.Message):
    __slots__ = ("schema", "tick", "uav_id", "jpeg", "x", "y", "z", "width", "height", "cell_m", "time_s", "view_cells")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    UAV_ID_FIELD_NUMBER: _ClassVar[int]
    JPEG_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    CELL_M_FIELD_NUMBER: _ClassVar[int]
    TIME_S_FIELD_NUMBER: _ClassVar[int]
    VIEW_CELLS_FIELD_NUMBER: _ClassVar[int]
    schema: int
    tick: int
    uav_id: int
    jpeg: bytes
    x: float
    y: float
    z: float
    width: int
    height: int
    cell_m: float
    time_s: float
    view_cells: float
    def __init__(self, schema: _Optional[int] = ..., tick: _Optional[int] = ..., uav_id: _Optional[int] = ..., jpeg: _Optional[bytes] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., cell_m: _Optional[float] = ..., time_s: _Optional[float] = ..., view_cells: _Optional[float] = ...) -> None: ...

class CameraTruth(_message.Message):
    __slots__ = ("schema", "tick", "uav_id", "survivor_ids", "boxes", "face")
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    UAV_ID_FIELD_NUMBER: _ClassVar[int]
    SURVIVOR_IDS_FIELD_NUMBER: _ClassVar[int]
    BOXES_FIELD_NUMBER: _ClassVar[int]
    FACE_FIELD_NUMBER: _ClassVar[int]
    schema: int
    tick: int
    uav_id: int
    survivor_ids: _containers.RepeatedScalarFieldContainer[int]
    boxes: _containers.RepeatedScalarFieldContainer[float]
    face: _containers.RepeatedScalarFieldContainer[bool]
    def __init__(self, schema: _Optional[int] = ..., tick: _Optional[int] = ..., uav_id: _Optional[int] = ..., survivor_ids: _Optional[_Iterable[int]] = ..., boxes: _Optional[_Iterable[float]] = ..., face: _Optional[_Iterable[bool]] = ...) -> None: ...
