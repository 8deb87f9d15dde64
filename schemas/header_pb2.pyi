from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from typing import ClassVar as _ClassVar, Optional as _Optional

DESCRIPTOR: _descriptor.FileDescriptor

class Header(_message.Message):
    __slots__ = ("seq", "stamp_ns", "sim_time", "sender")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_FIELD_NUMBER: _ClassVar[int]
    SENDER_FIELD_NUMBER: _ClassVar[int]
    seq: int
    stamp_ns: int
    sim_time: float
    sender: str
    def __init__(self, seq: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., sim_time: _Optional[float] = ..., sender: _Optional[str] = ...) -> None: ...
