from schemas import header_pb2 as _header_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class VehicleState(_message.Message):
    __slots__ = ("header", "slip_angle", "yaw_rate", "heading_error", "lateral_offset", "steering_angle", "steering_rate", "lateral_offset_cg", "lateral_acceleration", "aligning_torque", "speed", "s", "step")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    SLIP_ANGLE_FIELD_NUMBER: _ClassVar[int]
    YAW_RATE_FIELD_NUMBER: _ClassVar[int]
    HEADING_ERROR_FIELD_NUMBER: _ClassVar[int]
    LATERAL_OFFSET_FIELD_NUMBER: _ClassVar[int]
    STEERING_ANGLE_FIELD_NUMBER: _ClassVar[int]
    STEERING_RATE_FIELD_NUMBER: _ClassVar[int]
    LATERAL_OFFSET_CG_FIELD_NUMBER: _ClassVar[int]
    LATERAL_ACCELERATION_FIELD_NUMBER: _ClassVar[int]
    ALIGNING_TORQUE_FIELD_NUMBER: _ClassVar[int]
    SPEED_FIELD_NUMBER: _ClassVar[int]
    S_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    slip_angle: float
    yaw_rate: float
    heading_error: float
    lateral_offset: float
    steering_angle: float
    steering_rate: float
    lateral_offset_cg: float
    lateral_acceleration: float
    aligning_torque: float
    speed: float
    s: float
    step: int
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., slip_angle: _Optional[float] = ..., yaw_rate: _Optional[float] = ..., heading_error: _Optional[float] = ..., lateral_offset: _Optional[float] = ..., steering_angle: _Optional[float] = ..., steering_rate: _Optional[float] = ..., lateral_offset_cg: _Optional[float] = ..., lateral_acceleration: _Optional[float] = ..., aligning_torque: _Optional[float] = ..., speed: _Optional[float] = ..., s: _Optional[float] = ..., step: _Optional[int] = ...) -> None: ...

class RoadPreview(_message.Message):
    __slots__ = ("header", "curvature", "preview_distances", "curvatures_ahead", "s")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    CURVATURE_FIELD_NUMBER: _ClassVar[int]
    PREVIEW_DISTANCES_FIELD_NUMBER: _ClassVar[int]
    CURVATURES_AHEAD_FIELD_NUMBER: _ClassVar[int]
    S_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    curvature: float
    preview_distances: _containers.RepeatedScalarFieldContainer[float]
    curvatures_ahead: _containers.RepeatedScalarFieldContainer[float]
    s: float
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., curvature: _Optional[float] = ..., preview_distances: _Optional[_Iterable[float]] = ..., curvatures_ahead: _Optional[_Iterable[float]] = ..., s: _Optional[float] = ...) -> None: ...
