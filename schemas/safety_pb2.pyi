from schemas import header_pb2 as _header_pb2
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SafetyEvent(_message.Message):
    __slots__ = ("header", "kind", "reason", "value", "limit", "source")
    class Kind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        KIND_UNSPECIFIED: _ClassVar[SafetyEvent.Kind]
        TORQUE_LIMIT: _ClassVar[SafetyEvent.Kind]
        RATE_LIMIT: _ClassVar[SafetyEvent.Kind]
        DRIVER_OVERRIDE: _ClassVar[SafetyEvent.Kind]
        STALE_INPUT: _ClassVar[SafetyEvent.Kind]
        NON_FINITE_INPUT: _ClassVar[SafetyEvent.Kind]
        BAD_MESSAGE: _ClassVar[SafetyEvent.Kind]
        SERVICE_RESTART: _ClassVar[SafetyEvent.Kind]
        EMERGENCY_STOP: _ClassVar[SafetyEvent.Kind]
        RESUMED: _ClassVar[SafetyEvent.Kind]
        LATERAL_ACCELERATION: _ClassVar[SafetyEvent.Kind]
        LATERAL_JERK: _ClassVar[SafetyEvent.Kind]
    KIND_UNSPECIFIED: SafetyEvent.Kind
    TORQUE_LIMIT: SafetyEvent.Kind
    RATE_LIMIT: SafetyEvent.Kind
    DRIVER_OVERRIDE: SafetyEvent.Kind
    STALE_INPUT: SafetyEvent.Kind
    NON_FINITE_INPUT: SafetyEvent.Kind
    BAD_MESSAGE: SafetyEvent.Kind
    SERVICE_RESTART: SafetyEvent.Kind
    EMERGENCY_STOP: SafetyEvent.Kind
    RESUMED: SafetyEvent.Kind
    LATERAL_ACCELERATION: SafetyEvent.Kind
    LATERAL_JERK: SafetyEvent.Kind
    HEADER_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    VALUE_FIELD_NUMBER: _ClassVar[int]
    LIMIT_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    kind: SafetyEvent.Kind
    reason: str
    value: float
    limit: float
    source: str
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., kind: _Optional[_Union[SafetyEvent.Kind, str]] = ..., reason: _Optional[str] = ..., value: _Optional[float] = ..., limit: _Optional[float] = ..., source: _Optional[str] = ...) -> None: ...

class SafetyCommand(_message.Message):
    __slots__ = ("header", "command", "reason", "operator")
    class Command(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        COMMAND_UNSPECIFIED: _ClassVar[SafetyCommand.Command]
        EMERGENCY_STOP: _ClassVar[SafetyCommand.Command]
        RELEASE: _ClassVar[SafetyCommand.Command]
    COMMAND_UNSPECIFIED: SafetyCommand.Command
    EMERGENCY_STOP: SafetyCommand.Command
    RELEASE: SafetyCommand.Command
    HEADER_FIELD_NUMBER: _ClassVar[int]
    COMMAND_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    OPERATOR_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    command: SafetyCommand.Command
    reason: str
    operator: str
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., command: _Optional[_Union[SafetyCommand.Command, str]] = ..., reason: _Optional[str] = ..., operator: _Optional[str] = ...) -> None: ...
