from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class LinkRules(_message.Message):
    __slots__ = ("schema", "version", "rules")
    class Rule(_message.Message):
        __slots__ = ("role", "pattern", "drop", "delay_ms", "jitter_ms", "stall", "cut", "keep_order")
        ROLE_FIELD_NUMBER: _ClassVar[int]
        PATTERN_FIELD_NUMBER: _ClassVar[int]
        DROP_FIELD_NUMBER: _ClassVar[int]
        DELAY_MS_FIELD_NUMBER: _ClassVar[int]
        JITTER_MS_FIELD_NUMBER: _ClassVar[int]
        STALL_FIELD_NUMBER: _ClassVar[int]
        CUT_FIELD_NUMBER: _ClassVar[int]
        KEEP_ORDER_FIELD_NUMBER: _ClassVar[int]
        role: str
        pattern: str
        drop: float
        delay_ms: float
        jitter_ms: float
        stall: bool
        cut: bool
        keep_order: bool
        def __init__(self, role: _Optional[str] = ..., pattern: _Optional[str] = ..., drop: _Optional[float] = ..., delay_ms: _Optional[float] = ..., jitter_ms: _Optional[float] = ..., stall: _Optional[bool] = ..., cut: _Optional[bool] = ..., keep_order: _Optional[bool] = ...) -> None: ...
    SCHEMA_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    RULES_FIELD_NUMBER: _ClassVar[int]
    schema: int
    version: int
    rules: _containers.RepeatedCompositeFieldContainer[LinkRules.Rule]
    def __init__(self, schema: _Optional[int] = ..., version: _Optional[int] = ..., rules: _Optional[_Iterable[_Union[LinkRules.Rule, _Mapping]]] = ...) -> None: ...
