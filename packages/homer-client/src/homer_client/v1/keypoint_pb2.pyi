from homer_client.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class LocateRequest(_message.Message):
    __slots__ = ("prompt", "frames", "backend", "segmentation", "segment_names")
    class SegmentNamesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: int
        value: str
        def __init__(self, key: _Optional[int] = ..., value: _Optional[str] = ...) -> None: ...
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    SEGMENTATION_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_NAMES_FIELD_NUMBER: _ClassVar[int]
    prompt: str
    frames: _containers.RepeatedCompositeFieldContainer[_common_pb2.CameraFrame]
    backend: str
    segmentation: _containers.RepeatedCompositeFieldContainer[_common_pb2.Tensor]
    segment_names: _containers.ScalarMap[int, str]
    def __init__(self, prompt: _Optional[str] = ..., frames: _Optional[_Iterable[_Union[_common_pb2.CameraFrame, _Mapping]]] = ..., backend: _Optional[str] = ..., segmentation: _Optional[_Iterable[_Union[_common_pb2.Tensor, _Mapping]]] = ..., segment_names: _Optional[_Mapping[int, str]] = ...) -> None: ...

class Keypoint(_message.Message):
    __slots__ = ("camera", "u", "v", "point_world")
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    U_FIELD_NUMBER: _ClassVar[int]
    V_FIELD_NUMBER: _ClassVar[int]
    POINT_WORLD_FIELD_NUMBER: _ClassVar[int]
    camera: str
    u: float
    v: float
    point_world: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, camera: _Optional[str] = ..., u: _Optional[float] = ..., v: _Optional[float] = ..., point_world: _Optional[_Iterable[float]] = ...) -> None: ...

class LocateResponse(_message.Message):
    __slots__ = ("points", "raw_answer", "backend", "inference_time_ms")
    POINTS_FIELD_NUMBER: _ClassVar[int]
    RAW_ANSWER_FIELD_NUMBER: _ClassVar[int]
    BACKEND_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_TIME_MS_FIELD_NUMBER: _ClassVar[int]
    points: _containers.RepeatedCompositeFieldContainer[Keypoint]
    raw_answer: str
    backend: str
    inference_time_ms: float
    def __init__(self, points: _Optional[_Iterable[_Union[Keypoint, _Mapping]]] = ..., raw_answer: _Optional[str] = ..., backend: _Optional[str] = ..., inference_time_ms: _Optional[float] = ...) -> None: ...
