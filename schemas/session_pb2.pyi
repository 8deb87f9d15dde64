from schemas import header_pb2 as _header_pb2
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SessionControl(_message.Message):
    __slots__ = ("header", "command", "participant", "condition", "trial", "operator_note")
    class Command(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        COMMAND_UNSPECIFIED: _ClassVar[SessionControl.Command]
        START_TRIAL: _ClassVar[SessionControl.Command]
        STOP_TRIAL: _ClassVar[SessionControl.Command]
        NOTE: _ClassVar[SessionControl.Command]
        SHUTDOWN: _ClassVar[SessionControl.Command]
    COMMAND_UNSPECIFIED: SessionControl.Command
    START_TRIAL: SessionControl.Command
    STOP_TRIAL: SessionControl.Command
    NOTE: SessionControl.Command
    SHUTDOWN: SessionControl.Command
    HEADER_FIELD_NUMBER: _ClassVar[int]
    COMMAND_FIELD_NUMBER: _ClassVar[int]
    PARTICIPANT_FIELD_NUMBER: _ClassVar[int]
    CONDITION_FIELD_NUMBER: _ClassVar[int]
    TRIAL_FIELD_NUMBER: _ClassVar[int]
    OPERATOR_NOTE_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    command: SessionControl.Command
    participant: str
    condition: str
    trial: int
    operator_note: str
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., command: _Optional[_Union[SessionControl.Command, str]] = ..., participant: _Optional[str] = ..., condition: _Optional[str] = ..., trial: _Optional[int] = ..., operator_note: _Optional[str] = ...) -> None: ...
