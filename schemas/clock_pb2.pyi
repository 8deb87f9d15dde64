from schemas import header_pb2 as _header_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ClockTick(_message.Message):
    __slots__ = ("header", "step", "sim_time", "dt")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    DT_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    step: int
    sim_time: float
    dt: float
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., step: _Optional[int] = ..., sim_time: _Optional[float] = ..., dt: _Optional[float] = ...) -> None: ...
