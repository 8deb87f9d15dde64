from schemas import header_pb2 as _header_pb2
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SessionControl(_message.Message):
    __slots__ = ("header", "command", "participant", "condition", "trial", "operator_note", "settings", "software_version", "git_commit")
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
    class ConditionSettings(_message.Message):
        __slots__ = ("assistance", "sharing", "law", "alpha_ant", "alpha_comp", "gains", "gains_sha256", "torque_cap", "torque_scale")
        ASSISTANCE_FIELD_NUMBER: _ClassVar[int]
        SHARING_FIELD_NUMBER: _ClassVar[int]
        LAW_FIELD_NUMBER: _ClassVar[int]
        ALPHA_ANT_FIELD_NUMBER: _ClassVar[int]
        ALPHA_COMP_FIELD_NUMBER: _ClassVar[int]
        GAINS_FIELD_NUMBER: _ClassVar[int]
        GAINS_SHA256_FIELD_NUMBER: _ClassVar[int]
        TORQUE_CAP_FIELD_NUMBER: _ClassVar[int]
        TORQUE_SCALE_FIELD_NUMBER: _ClassVar[int]
        assistance: bool
        sharing: float
        law: str
        alpha_ant: float
        alpha_comp: float
        gains: str
        gains_sha256: str
        torque_cap: float
        torque_scale: float
        def __init__(self, assistance: _Optional[bool] = ..., sharing: _Optional[float] = ..., law: _Optional[str] = ..., alpha_ant: _Optional[float] = ..., alpha_comp: _Optional[float] = ..., gains: _Optional[str] = ..., gains_sha256: _Optional[str] = ..., torque_cap: _Optional[float] = ..., torque_scale: _Optional[float] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    COMMAND_FIELD_NUMBER: _ClassVar[int]
    PARTICIPANT_FIELD_NUMBER: _ClassVar[int]
    CONDITION_FIELD_NUMBER: _ClassVar[int]
    TRIAL_FIELD_NUMBER: _ClassVar[int]
    OPERATOR_NOTE_FIELD_NUMBER: _ClassVar[int]
    SETTINGS_FIELD_NUMBER: _ClassVar[int]
    SOFTWARE_VERSION_FIELD_NUMBER: _ClassVar[int]
    GIT_COMMIT_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    command: SessionControl.Command
    participant: str
    condition: str
    trial: int
    operator_note: str
    settings: SessionControl.ConditionSettings
    software_version: str
    git_commit: str
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., command: _Optional[_Union[SessionControl.Command, str]] = ..., participant: _Optional[str] = ..., condition: _Optional[str] = ..., trial: _Optional[int] = ..., operator_note: _Optional[str] = ..., settings: _Optional[_Union[SessionControl.ConditionSettings, _Mapping]] = ..., software_version: _Optional[str] = ..., git_commit: _Optional[str] = ...) -> None: ...
