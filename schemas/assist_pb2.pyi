from schemas import header_pb2 as _header_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class AssistCommand(_message.Message):
    __slots__ = ("header", "torque", "feedforward_torque", "feedback_torque", "model_id", "model_version", "step")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    TORQUE_FIELD_NUMBER: _ClassVar[int]
    FEEDFORWARD_TORQUE_FIELD_NUMBER: _ClassVar[int]
    FEEDBACK_TORQUE_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    torque: float
    feedforward_torque: float
    feedback_torque: float
    model_id: str
    model_version: int
    step: int
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., torque: _Optional[float] = ..., feedforward_torque: _Optional[float] = ..., feedback_torque: _Optional[float] = ..., model_id: _Optional[str] = ..., model_version: _Optional[int] = ..., step: _Optional[int] = ...) -> None: ...

class AssistApplied(_message.Message):
    __slots__ = ("header", "torque", "requested_torque", "magnitude_limited", "rate_limited", "cut", "step")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    TORQUE_FIELD_NUMBER: _ClassVar[int]
    REQUESTED_TORQUE_FIELD_NUMBER: _ClassVar[int]
    MAGNITUDE_LIMITED_FIELD_NUMBER: _ClassVar[int]
    RATE_LIMITED_FIELD_NUMBER: _ClassVar[int]
    CUT_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    torque: float
    requested_torque: float
    magnitude_limited: bool
    rate_limited: bool
    cut: bool
    step: int
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., torque: _Optional[float] = ..., requested_torque: _Optional[float] = ..., magnitude_limited: _Optional[bool] = ..., rate_limited: _Optional[bool] = ..., cut: _Optional[bool] = ..., step: _Optional[int] = ...) -> None: ...
