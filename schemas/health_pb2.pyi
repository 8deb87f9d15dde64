from schemas import header_pb2 as _header_pb2
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ServiceHealth(_message.Message):
    __slots__ = ("header", "service", "state", "pid", "received", "published", "decode_errors", "non_finite", "sequence_gaps", "restarts", "detail", "dropped")
    class State(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        STATE_UNSPECIFIED: _ClassVar[ServiceHealth.State]
        STARTING: _ClassVar[ServiceHealth.State]
        READY: _ClassVar[ServiceHealth.State]
        DEGRADED: _ClassVar[ServiceHealth.State]
        STOPPING: _ClassVar[ServiceHealth.State]
    STATE_UNSPECIFIED: ServiceHealth.State
    STARTING: ServiceHealth.State
    READY: ServiceHealth.State
    DEGRADED: ServiceHealth.State
    STOPPING: ServiceHealth.State
    HEADER_FIELD_NUMBER: _ClassVar[int]
    SERVICE_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    PID_FIELD_NUMBER: _ClassVar[int]
    RECEIVED_FIELD_NUMBER: _ClassVar[int]
    PUBLISHED_FIELD_NUMBER: _ClassVar[int]
    DECODE_ERRORS_FIELD_NUMBER: _ClassVar[int]
    NON_FINITE_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_GAPS_FIELD_NUMBER: _ClassVar[int]
    RESTARTS_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    service: str
    state: ServiceHealth.State
    pid: int
    received: int
    published: int
    decode_errors: int
    non_finite: int
    sequence_gaps: int
    restarts: int
    detail: str
    dropped: int
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., service: _Optional[str] = ..., state: _Optional[_Union[ServiceHealth.State, str]] = ..., pid: _Optional[int] = ..., received: _Optional[int] = ..., published: _Optional[int] = ..., decode_errors: _Optional[int] = ..., non_finite: _Optional[int] = ..., sequence_gaps: _Optional[int] = ..., restarts: _Optional[int] = ..., detail: _Optional[str] = ..., dropped: _Optional[int] = ...) -> None: ...
