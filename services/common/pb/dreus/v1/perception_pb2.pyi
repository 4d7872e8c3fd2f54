from google.protobuf.internal import containers as _containers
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
        __slots__ = ("track_id", "jpeg", "x0", "y0", "x1", "y1", "ground_x", "ground_y")
        TRACK_ID_FIELD_NUMBER: _ClassVar[int]
        JPEG_FIELD_NUMBER: _ClassVar[int]
        X0_FIELD_NUMBER: _ClassVar[int]
        Y0_FIELD_NUMBER: _ClassVar[int]
        X1_FIELD_NUMBER: _ClassVar[int]
        Y1_FIELD_NUMBER: _ClassVar[int]
        GROUND_X_FIELD_NUMBER: _ClassVar[int]
        GROUND_Y_FIELD_NUMBER: _ClassVar[int]
        track_id: int
        jpeg: bytes
        x0: float
        y0: float
        x1: float
        y1: float
        ground_x: float
        ground_y: float
        def __init__(self, track_id: _Optional[int] = ..., jpeg: _Optional[bytes] = ..., x0: _Optional[float] = ..., y0: _Optional[float] = ..., x1: _Optional[float] = ..., y1: _Optional[float] = ..., ground_x: _Optional[float] = ..., ground_y: _Optional[float] = ...) -> None: ...
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    TICK_FIELD_NUMBER: _ClassVar[int]
    UAV_ID_FIELD_NUMBER: _ClassVar[int]
    FACES_FIELD_NUMBER: _ClassVar[int]
    schema: int
    tick: int
    uav_id: int
    faces: _containers.RepeatedCompositeFieldContainer[FaceCrops.Face]
    def __init__(self, schema: _Optional[int] = ..., tick: _Optional[int] = ..., uav_id: _Optional[int] = ..., faces: _Optional[_Iterable[_Union[FaceCrops.Face, _Mapping]]] = ...) -> None: ...
