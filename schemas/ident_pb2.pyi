from schemas import header_pb2 as _header_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class IdentifiedModel(_message.Message):
    __slots__ = ("header", "model_id", "version", "fits", "source", "input", "order", "sample_time", "continuous", "denominator", "sections", "outputs", "has_initial_conditions", "covariance", "covariance_naive", "pole_sd", "provenance", "identification_json", "driver", "vehicle")
    class Section(_message.Message):
        __slots__ = ("coefficients",)
        COEFFICIENTS_FIELD_NUMBER: _ClassVar[int]
        coefficients: _containers.RepeatedScalarFieldContainer[float]
        def __init__(self, coefficients: _Optional[_Iterable[float]] = ...) -> None: ...
    class Output(_message.Message):
        __slots__ = ("name", "numerator", "section_coefficients", "initial_conditions", "fit_percent", "fit_identification_percent", "sigma")
        NAME_FIELD_NUMBER: _ClassVar[int]
        NUMERATOR_FIELD_NUMBER: _ClassVar[int]
        SECTION_COEFFICIENTS_FIELD_NUMBER: _ClassVar[int]
        INITIAL_CONDITIONS_FIELD_NUMBER: _ClassVar[int]
        FIT_PERCENT_FIELD_NUMBER: _ClassVar[int]
        FIT_IDENTIFICATION_PERCENT_FIELD_NUMBER: _ClassVar[int]
        SIGMA_FIELD_NUMBER: _ClassVar[int]
        name: str
        numerator: _containers.RepeatedScalarFieldContainer[float]
        section_coefficients: _containers.RepeatedScalarFieldContainer[float]
        initial_conditions: _containers.RepeatedScalarFieldContainer[float]
        fit_percent: float
        fit_identification_percent: float
        sigma: float
        def __init__(self, name: _Optional[str] = ..., numerator: _Optional[_Iterable[float]] = ..., section_coefficients: _Optional[_Iterable[float]] = ..., initial_conditions: _Optional[_Iterable[float]] = ..., fit_percent: _Optional[float] = ..., fit_identification_percent: _Optional[float] = ..., sigma: _Optional[float] = ...) -> None: ...
    class Matrix(_message.Message):
        __slots__ = ("rows", "cols", "values")
        ROWS_FIELD_NUMBER: _ClassVar[int]
        COLS_FIELD_NUMBER: _ClassVar[int]
        VALUES_FIELD_NUMBER: _ClassVar[int]
        rows: int
        cols: int
        values: _containers.RepeatedScalarFieldContainer[float]
        def __init__(self, rows: _Optional[int] = ..., cols: _Optional[int] = ..., values: _Optional[_Iterable[float]] = ...) -> None: ...
    class Provenance(_message.Message):
        __slots__ = ("source", "sha256", "t_start", "t_end", "software_version", "extra_json")
        SOURCE_FIELD_NUMBER: _ClassVar[int]
        SHA256_FIELD_NUMBER: _ClassVar[int]
        T_START_FIELD_NUMBER: _ClassVar[int]
        T_END_FIELD_NUMBER: _ClassVar[int]
        SOFTWARE_VERSION_FIELD_NUMBER: _ClassVar[int]
        EXTRA_JSON_FIELD_NUMBER: _ClassVar[int]
        source: str
        sha256: str
        t_start: float
        t_end: float
        software_version: str
        extra_json: str
        def __init__(self, source: _Optional[str] = ..., sha256: _Optional[str] = ..., t_start: _Optional[float] = ..., t_end: _Optional[float] = ..., software_version: _Optional[str] = ..., extra_json: _Optional[str] = ...) -> None: ...
    class Parameter(_message.Message):
        __slots__ = ("name", "value")
        NAME_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        name: str
        value: float
        def __init__(self, name: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    FITS_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    INPUT_FIELD_NUMBER: _ClassVar[int]
    ORDER_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_TIME_FIELD_NUMBER: _ClassVar[int]
    CONTINUOUS_FIELD_NUMBER: _ClassVar[int]
    DENOMINATOR_FIELD_NUMBER: _ClassVar[int]
    SECTIONS_FIELD_NUMBER: _ClassVar[int]
    OUTPUTS_FIELD_NUMBER: _ClassVar[int]
    HAS_INITIAL_CONDITIONS_FIELD_NUMBER: _ClassVar[int]
    COVARIANCE_FIELD_NUMBER: _ClassVar[int]
    COVARIANCE_NAIVE_FIELD_NUMBER: _ClassVar[int]
    POLE_SD_FIELD_NUMBER: _ClassVar[int]
    PROVENANCE_FIELD_NUMBER: _ClassVar[int]
    IDENTIFICATION_JSON_FIELD_NUMBER: _ClassVar[int]
    DRIVER_FIELD_NUMBER: _ClassVar[int]
    VEHICLE_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    model_id: str
    version: int
    fits: _containers.RepeatedScalarFieldContainer[float]
    source: str
    input: str
    order: int
    sample_time: float
    continuous: bool
    denominator: _containers.RepeatedScalarFieldContainer[float]
    sections: _containers.RepeatedCompositeFieldContainer[IdentifiedModel.Section]
    outputs: _containers.RepeatedCompositeFieldContainer[IdentifiedModel.Output]
    has_initial_conditions: bool
    covariance: IdentifiedModel.Matrix
    covariance_naive: IdentifiedModel.Matrix
    pole_sd: _containers.RepeatedScalarFieldContainer[float]
    provenance: IdentifiedModel.Provenance
    identification_json: str
    driver: _containers.RepeatedCompositeFieldContainer[IdentifiedModel.Parameter]
    vehicle: _containers.RepeatedCompositeFieldContainer[IdentifiedModel.Parameter]
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., model_id: _Optional[str] = ..., version: _Optional[int] = ..., fits: _Optional[_Iterable[float]] = ..., source: _Optional[str] = ..., input: _Optional[str] = ..., order: _Optional[int] = ..., sample_time: _Optional[float] = ..., continuous: _Optional[bool] = ..., denominator: _Optional[_Iterable[float]] = ..., sections: _Optional[_Iterable[_Union[IdentifiedModel.Section, _Mapping]]] = ..., outputs: _Optional[_Iterable[_Union[IdentifiedModel.Output, _Mapping]]] = ..., has_initial_conditions: _Optional[bool] = ..., covariance: _Optional[_Union[IdentifiedModel.Matrix, _Mapping]] = ..., covariance_naive: _Optional[_Union[IdentifiedModel.Matrix, _Mapping]] = ..., pole_sd: _Optional[_Iterable[float]] = ..., provenance: _Optional[_Union[IdentifiedModel.Provenance, _Mapping]] = ..., identification_json: _Optional[str] = ..., driver: _Optional[_Iterable[_Union[IdentifiedModel.Parameter, _Mapping]]] = ..., vehicle: _Optional[_Iterable[_Union[IdentifiedModel.Parameter, _Mapping]]] = ...) -> None: ...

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
