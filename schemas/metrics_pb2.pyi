from schemas import header_pb2 as _header_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Indicators(_message.Message):
    __slots__ = ("t_co", "t_res", "t_cont", "p_m", "p_c", "lateral_error_max", "lateral_error_mean", "lateral_error_std")
    T_CO_FIELD_NUMBER: _ClassVar[int]
    T_RES_FIELD_NUMBER: _ClassVar[int]
    T_CONT_FIELD_NUMBER: _ClassVar[int]
    P_M_FIELD_NUMBER: _ClassVar[int]
    P_C_FIELD_NUMBER: _ClassVar[int]
    LATERAL_ERROR_MAX_FIELD_NUMBER: _ClassVar[int]
    LATERAL_ERROR_MEAN_FIELD_NUMBER: _ClassVar[int]
    LATERAL_ERROR_STD_FIELD_NUMBER: _ClassVar[int]
    t_co: float
    t_res: float
    t_cont: float
    p_m: float
    p_c: float
    lateral_error_max: float
    lateral_error_mean: float
    lateral_error_std: float
    def __init__(self, t_co: _Optional[float] = ..., t_res: _Optional[float] = ..., t_cont: _Optional[float] = ..., p_m: _Optional[float] = ..., p_c: _Optional[float] = ..., lateral_error_max: _Optional[float] = ..., lateral_error_mean: _Optional[float] = ..., lateral_error_std: _Optional[float] = ...) -> None: ...

class MetricsLive(_message.Message):
    __slots__ = ("header", "indicators", "window_start", "window_end", "samples")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    INDICATORS_FIELD_NUMBER: _ClassVar[int]
    WINDOW_START_FIELD_NUMBER: _ClassVar[int]
    WINDOW_END_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    indicators: Indicators
    window_start: float
    window_end: float
    samples: int
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., indicators: _Optional[_Union[Indicators, _Mapping]] = ..., window_start: _Optional[float] = ..., window_end: _Optional[float] = ..., samples: _Optional[int] = ...) -> None: ...

class TrialSummary(_message.Message):
    __slots__ = ("header", "indicators", "start_time", "end_time", "samples", "participant", "condition", "trial")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    INDICATORS_FIELD_NUMBER: _ClassVar[int]
    START_TIME_FIELD_NUMBER: _ClassVar[int]
    END_TIME_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    PARTICIPANT_FIELD_NUMBER: _ClassVar[int]
    CONDITION_FIELD_NUMBER: _ClassVar[int]
    TRIAL_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    indicators: Indicators
    start_time: float
    end_time: float
    samples: int
    participant: str
    condition: str
    trial: int
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., indicators: _Optional[_Union[Indicators, _Mapping]] = ..., start_time: _Optional[float] = ..., end_time: _Optional[float] = ..., samples: _Optional[int] = ..., participant: _Optional[str] = ..., condition: _Optional[str] = ..., trial: _Optional[int] = ...) -> None: ...

class LatencyStats(_message.Message):
    __slots__ = ("header", "p50_ms", "p99_ms", "max_ms", "mean_ms", "samples", "lost", "window_s")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    P50_MS_FIELD_NUMBER: _ClassVar[int]
    P99_MS_FIELD_NUMBER: _ClassVar[int]
    MAX_MS_FIELD_NUMBER: _ClassVar[int]
    MEAN_MS_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    LOST_FIELD_NUMBER: _ClassVar[int]
    WINDOW_S_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    p50_ms: float
    p99_ms: float
    max_ms: float
    mean_ms: float
    samples: int
    lost: int
    window_s: float
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., p50_ms: _Optional[float] = ..., p99_ms: _Optional[float] = ..., max_ms: _Optional[float] = ..., mean_ms: _Optional[float] = ..., samples: _Optional[int] = ..., lost: _Optional[int] = ..., window_s: _Optional[float] = ...) -> None: ...
