from schemas import header_pb2 as _header_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class IdentifiedModel(_message.Message):
    __slots__ = ("header", "model_id", "version", "model_json", "fits", "source")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_JSON_FIELD_NUMBER: _ClassVar[int]
    FITS_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    model_id: str
    version: int
    model_json: str
    fits: _containers.RepeatedScalarFieldContainer[float]
    source: str
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., model_id: _Optional[str] = ..., version: _Optional[int] = ..., model_json: _Optional[str] = ..., fits: _Optional[_Iterable[float]] = ..., source: _Optional[str] = ...) -> None: ...

class IdentRequest(_message.Message):
    __slots__ = ("header", "recording", "last_seconds", "structure", "publish")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    RECORDING_FIELD_NUMBER: _ClassVar[int]
    LAST_SECONDS_FIELD_NUMBER: _ClassVar[int]
    STRUCTURE_FIELD_NUMBER: _ClassVar[int]
    PUBLISH_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    recording: str
    last_seconds: float
    structure: str
    publish: bool
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., recording: _Optional[str] = ..., last_seconds: _Optional[float] = ..., structure: _Optional[str] = ..., publish: _Optional[bool] = ...) -> None: ...

class IdentReply(_message.Message):
    __slots__ = ("header", "ok", "error", "model")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    OK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    ok: bool
    error: str
    model: IdentifiedModel
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., ok: _Optional[bool] = ..., error: _Optional[str] = ..., model: _Optional[_Union[IdentifiedModel, _Mapping]] = ...) -> None: ...
