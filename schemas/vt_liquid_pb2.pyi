from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class TactileFrame(_message.Message):
    __slots__ = ("capture_time_ns", "sensor_id", "sequence", "flux_ut")
    CAPTURE_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    SENSOR_ID_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    FLUX_UT_FIELD_NUMBER: _ClassVar[int]
    capture_time_ns: int
    sensor_id: str
    sequence: int
    flux_ut: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, capture_time_ns: _Optional[int] = ..., sensor_id: _Optional[str] = ..., sequence: _Optional[int] = ..., flux_ut: _Optional[_Iterable[float]] = ...) -> None: ...

class GripperState(_message.Message):
    __slots__ = ("capture_time_ns", "position_m", "force_n", "object_detected", "fault")
    CAPTURE_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    POSITION_M_FIELD_NUMBER: _ClassVar[int]
    FORCE_N_FIELD_NUMBER: _ClassVar[int]
    OBJECT_DETECTED_FIELD_NUMBER: _ClassVar[int]
    FAULT_FIELD_NUMBER: _ClassVar[int]
    capture_time_ns: int
    position_m: float
    force_n: float
    object_detected: bool
    fault: int
    def __init__(self, capture_time_ns: _Optional[int] = ..., position_m: _Optional[float] = ..., force_n: _Optional[float] = ..., object_detected: _Optional[bool] = ..., fault: _Optional[int] = ...) -> None: ...

class GripperCommand(_message.Message):
    __slots__ = ("command_time_ns", "position_m", "speed_m_s", "force_n", "source", "plan")
    COMMAND_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    POSITION_M_FIELD_NUMBER: _ClassVar[int]
    SPEED_M_S_FIELD_NUMBER: _ClassVar[int]
    FORCE_N_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    PLAN_FIELD_NUMBER: _ClassVar[int]
    command_time_ns: int
    position_m: float
    speed_m_s: float
    force_n: float
    source: str
    plan: str
    def __init__(self, command_time_ns: _Optional[int] = ..., position_m: _Optional[float] = ..., speed_m_s: _Optional[float] = ..., force_n: _Optional[float] = ..., source: _Optional[str] = ..., plan: _Optional[str] = ...) -> None: ...

class PumpState(_message.Message):
    __slots__ = ("capture_time_ns", "on", "commanded_flow_ml_s", "source")
    CAPTURE_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    ON_FIELD_NUMBER: _ClassVar[int]
    COMMANDED_FLOW_ML_S_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    capture_time_ns: int
    on: bool
    commanded_flow_ml_s: float
    source: str
    def __init__(self, capture_time_ns: _Optional[int] = ..., on: _Optional[bool] = ..., commanded_flow_ml_s: _Optional[float] = ..., source: _Optional[str] = ...) -> None: ...

class TrialEvent(_message.Message):
    __slots__ = ("event_time_ns", "kind", "phase", "text")
    class Kind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        KIND_UNSPECIFIED: _ClassVar[TrialEvent.Kind]
        PHASE: _ClassVar[TrialEvent.Kind]
        ANNOTATION: _ClassVar[TrialEvent.Kind]
        SLIP: _ClassVar[TrialEvent.Kind]
        DEFORMATION: _ClassVar[TrialEvent.Kind]
        FAULT: _ClassVar[TrialEvent.Kind]
        INTERRUPTED: _ClassVar[TrialEvent.Kind]
    KIND_UNSPECIFIED: TrialEvent.Kind
    PHASE: TrialEvent.Kind
    ANNOTATION: TrialEvent.Kind
    SLIP: TrialEvent.Kind
    DEFORMATION: TrialEvent.Kind
    FAULT: TrialEvent.Kind
    INTERRUPTED: TrialEvent.Kind
    EVENT_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    TEXT_FIELD_NUMBER: _ClassVar[int]
    event_time_ns: int
    kind: TrialEvent.Kind
    phase: str
    text: str
    def __init__(self, event_time_ns: _Optional[int] = ..., kind: _Optional[_Union[TrialEvent.Kind, str]] = ..., phase: _Optional[str] = ..., text: _Optional[str] = ...) -> None: ...

class VolumeSample(_message.Message):
    __slots__ = ("sample_time_ns", "volume_ml", "source")
    class Source(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        SOURCE_UNSPECIFIED: _ClassVar[VolumeSample.Source]
        SCALE: _ClassVar[VolumeSample.Source]
        PUMP_INTEGRAL: _ClassVar[VolumeSample.Source]
        SIMULATOR: _ClassVar[VolumeSample.Source]
    SOURCE_UNSPECIFIED: VolumeSample.Source
    SCALE: VolumeSample.Source
    PUMP_INTEGRAL: VolumeSample.Source
    SIMULATOR: VolumeSample.Source
    SAMPLE_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    VOLUME_ML_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    sample_time_ns: int
    volume_ml: float
    source: VolumeSample.Source
    def __init__(self, sample_time_ns: _Optional[int] = ..., volume_ml: _Optional[float] = ..., source: _Optional[_Union[VolumeSample.Source, str]] = ...) -> None: ...

class VolumeEstimate(_message.Message):
    __slots__ = ("input_time_ns", "volume_ml", "filtered_volume_ml", "class_probabilities", "model_id", "latency_ns", "low_ml", "high_ml", "novelty", "novel")
    INPUT_TIME_NS_FIELD_NUMBER: _ClassVar[int]
    VOLUME_ML_FIELD_NUMBER: _ClassVar[int]
    FILTERED_VOLUME_ML_FIELD_NUMBER: _ClassVar[int]
    CLASS_PROBABILITIES_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    LATENCY_NS_FIELD_NUMBER: _ClassVar[int]
    LOW_ML_FIELD_NUMBER: _ClassVar[int]
    HIGH_ML_FIELD_NUMBER: _ClassVar[int]
    NOVELTY_FIELD_NUMBER: _ClassVar[int]
    NOVEL_FIELD_NUMBER: _ClassVar[int]
    input_time_ns: int
    volume_ml: float
    filtered_volume_ml: float
    class_probabilities: _containers.RepeatedScalarFieldContainer[float]
    model_id: str
    latency_ns: int
    low_ml: float
    high_ml: float
    novelty: float
    novel: bool
    def __init__(self, input_time_ns: _Optional[int] = ..., volume_ml: _Optional[float] = ..., filtered_volume_ml: _Optional[float] = ..., class_probabilities: _Optional[_Iterable[float]] = ..., model_id: _Optional[str] = ..., latency_ns: _Optional[int] = ..., low_ml: _Optional[float] = ..., high_ml: _Optional[float] = ..., novelty: _Optional[float] = ..., novel: _Optional[bool] = ...) -> None: ...
