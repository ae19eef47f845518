from homer_client.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Mode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MODE_UNSPECIFIED: _ClassVar[Mode]
    MODE_KEYPOSE: _ClassVar[Mode]
    MODE_DENSE: _ClassVar[Mode]
    MODE_TERMINATE: _ClassVar[Mode]
    MODE_BASE_KEYPOSE: _ClassVar[Mode]

class ControlForm(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CONTROL_FORM_UNSPECIFIED: _ClassVar[ControlForm]
    CONTROL_FORM_WHOLE_BODY: _ClassVar[ControlForm]
    CONTROL_FORM_BASE_ARM: _ClassVar[ControlForm]
MODE_UNSPECIFIED: Mode
MODE_KEYPOSE: Mode
MODE_DENSE: Mode
MODE_TERMINATE: Mode
MODE_BASE_KEYPOSE: Mode
CONTROL_FORM_UNSPECIFIED: ControlForm
CONTROL_FORM_WHOLE_BODY: ControlForm
CONTROL_FORM_BASE_ARM: ControlForm

class ResetRequest(_message.Message):
    __slots__ = ("session_id", "prompt", "seed")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    prompt: str
    seed: int
    def __init__(self, session_id: _Optional[str] = ..., prompt: _Optional[str] = ..., seed: _Optional[int] = ...) -> None: ...

class ResetResponse(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class Proprioception(_message.Message):
    __slots__ = ("ee_pose_world", "ee_pose_base", "gripper_opening", "base_pose", "q")
    EE_POSE_WORLD_FIELD_NUMBER: _ClassVar[int]
    EE_POSE_BASE_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_OPENING_FIELD_NUMBER: _ClassVar[int]
    BASE_POSE_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    ee_pose_world: _common_pb2.Pose
    ee_pose_base: _common_pb2.Pose
    gripper_opening: float
    base_pose: _containers.RepeatedScalarFieldContainer[float]
    q: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, ee_pose_world: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., ee_pose_base: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., gripper_opening: _Optional[float] = ..., base_pose: _Optional[_Iterable[float]] = ..., q: _Optional[_Iterable[float]] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("point_cloud", "frames", "proprio", "salient_point_world")
    POINT_CLOUD_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    PROPRIO_FIELD_NUMBER: _ClassVar[int]
    SALIENT_POINT_WORLD_FIELD_NUMBER: _ClassVar[int]
    point_cloud: _common_pb2.Tensor
    frames: _containers.RepeatedCompositeFieldContainer[_common_pb2.CameraFrame]
    proprio: Proprioception
    salient_point_world: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, point_cloud: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., frames: _Optional[_Iterable[_Union[_common_pb2.CameraFrame, _Mapping]]] = ..., proprio: _Optional[_Union[Proprioception, _Mapping]] = ..., salient_point_world: _Optional[_Iterable[float]] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("session_id", "observation", "policy_mode", "sequence")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    POLICY_MODE_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    observation: Observation
    policy_mode: Mode
    sequence: int
    def __init__(self, session_id: _Optional[str] = ..., observation: _Optional[_Union[Observation, _Mapping]] = ..., policy_mode: _Optional[_Union[Mode, str]] = ..., sequence: _Optional[int] = ...) -> None: ...

class DeltaAction(_message.Message):
    __slots__ = ("delta", "gripper", "next_policy_mode", "base_delta")
    DELTA_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_FIELD_NUMBER: _ClassVar[int]
    NEXT_POLICY_MODE_FIELD_NUMBER: _ClassVar[int]
    BASE_DELTA_FIELD_NUMBER: _ClassVar[int]
    delta: _common_pb2.Pose
    gripper: float
    next_policy_mode: Mode
    base_delta: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, delta: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., gripper: _Optional[float] = ..., next_policy_mode: _Optional[_Union[Mode, str]] = ..., base_delta: _Optional[_Iterable[float]] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("policy_mode", "target_pose_world", "gripper", "chunk", "next_policy_mode", "inference_time_ms")
    POLICY_MODE_FIELD_NUMBER: _ClassVar[int]
    TARGET_POSE_WORLD_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    NEXT_POLICY_MODE_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_TIME_MS_FIELD_NUMBER: _ClassVar[int]
    policy_mode: Mode
    target_pose_world: _common_pb2.Pose
    gripper: float
    chunk: _containers.RepeatedCompositeFieldContainer[DeltaAction]
    next_policy_mode: Mode
    inference_time_ms: float
    def __init__(self, policy_mode: _Optional[_Union[Mode, str]] = ..., target_pose_world: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., gripper: _Optional[float] = ..., chunk: _Optional[_Iterable[_Union[DeltaAction, _Mapping]]] = ..., next_policy_mode: _Optional[_Union[Mode, str]] = ..., inference_time_ms: _Optional[float] = ...) -> None: ...

class PolicyInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class PolicyInfo(_message.Message):
    __slots__ = ("keypose_checkpoint", "dense_checkpoint", "keypose_preset", "dense_preset", "conditioned", "num_points", "cameras", "image_height", "image_width", "chunk_execute_steps", "control")
    KEYPOSE_CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    DENSE_CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    KEYPOSE_PRESET_FIELD_NUMBER: _ClassVar[int]
    DENSE_PRESET_FIELD_NUMBER: _ClassVar[int]
    CONDITIONED_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    IMAGE_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    IMAGE_WIDTH_FIELD_NUMBER: _ClassVar[int]
    CHUNK_EXECUTE_STEPS_FIELD_NUMBER: _ClassVar[int]
    CONTROL_FIELD_NUMBER: _ClassVar[int]
    keypose_checkpoint: str
    dense_checkpoint: str
    keypose_preset: str
    dense_preset: str
    conditioned: bool
    num_points: int
    cameras: _containers.RepeatedScalarFieldContainer[str]
    image_height: int
    image_width: int
    chunk_execute_steps: int
    control: ControlForm
    def __init__(self, keypose_checkpoint: _Optional[str] = ..., dense_checkpoint: _Optional[str] = ..., keypose_preset: _Optional[str] = ..., dense_preset: _Optional[str] = ..., conditioned: _Optional[bool] = ..., num_points: _Optional[int] = ..., cameras: _Optional[_Iterable[str]] = ..., image_height: _Optional[int] = ..., image_width: _Optional[int] = ..., chunk_execute_steps: _Optional[int] = ..., control: _Optional[_Union[ControlForm, str]] = ...) -> None: ...
