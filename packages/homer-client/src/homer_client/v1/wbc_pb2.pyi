from homer_client.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ControlMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CONTROL_MODE_UNSPECIFIED: _ClassVar[ControlMode]
    CONTROL_MODE_WHOLE_BODY: _ClassVar[ControlMode]
    CONTROL_MODE_ARM_ONLY: _ClassVar[ControlMode]
CONTROL_MODE_UNSPECIFIED: ControlMode
CONTROL_MODE_WHOLE_BODY: ControlMode
CONTROL_MODE_ARM_ONLY: ControlMode

class SolveRequest(_message.Message):
    __slots__ = ("q", "target", "control_mode")
    Q_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    CONTROL_MODE_FIELD_NUMBER: _ClassVar[int]
    q: _containers.RepeatedScalarFieldContainer[float]
    target: _common_pb2.Pose
    control_mode: ControlMode
    def __init__(self, q: _Optional[_Iterable[float]] = ..., target: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., control_mode: _Optional[_Union[ControlMode, str]] = ...) -> None: ...

class SolveResponse(_message.Message):
    __slots__ = ("q_command", "converged", "position_error_m", "orientation_error_rad", "iterations", "solve_time_ms")
    Q_COMMAND_FIELD_NUMBER: _ClassVar[int]
    CONVERGED_FIELD_NUMBER: _ClassVar[int]
    POSITION_ERROR_M_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_ERROR_RAD_FIELD_NUMBER: _ClassVar[int]
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    SOLVE_TIME_MS_FIELD_NUMBER: _ClassVar[int]
    q_command: _containers.RepeatedScalarFieldContainer[float]
    converged: bool
    position_error_m: float
    orientation_error_rad: float
    iterations: int
    solve_time_ms: float
    def __init__(self, q_command: _Optional[_Iterable[float]] = ..., converged: _Optional[bool] = ..., position_error_m: _Optional[float] = ..., orientation_error_rad: _Optional[float] = ..., iterations: _Optional[int] = ..., solve_time_ms: _Optional[float] = ...) -> None: ...

class GetInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class RobotInfo(_message.Message):
    __slots__ = ("joint_names", "lower", "upper", "retract_q", "ee_site", "velocity_limit", "dt")
    JOINT_NAMES_FIELD_NUMBER: _ClassVar[int]
    LOWER_FIELD_NUMBER: _ClassVar[int]
    UPPER_FIELD_NUMBER: _ClassVar[int]
    RETRACT_Q_FIELD_NUMBER: _ClassVar[int]
    EE_SITE_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_LIMIT_FIELD_NUMBER: _ClassVar[int]
    DT_FIELD_NUMBER: _ClassVar[int]
    joint_names: _containers.RepeatedScalarFieldContainer[str]
    lower: _containers.RepeatedScalarFieldContainer[float]
    upper: _containers.RepeatedScalarFieldContainer[float]
    retract_q: _containers.RepeatedScalarFieldContainer[float]
    ee_site: str
    velocity_limit: _containers.RepeatedScalarFieldContainer[float]
    dt: float
    def __init__(self, joint_names: _Optional[_Iterable[str]] = ..., lower: _Optional[_Iterable[float]] = ..., upper: _Optional[_Iterable[float]] = ..., retract_q: _Optional[_Iterable[float]] = ..., ee_site: _Optional[str] = ..., velocity_limit: _Optional[_Iterable[float]] = ..., dt: _Optional[float] = ...) -> None: ...

class RobotState(_message.Message):
    __slots__ = ("base_pose_odom", "arm_q", "gripper")
    BASE_POSE_ODOM_FIELD_NUMBER: _ClassVar[int]
    ARM_Q_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_FIELD_NUMBER: _ClassVar[int]
    base_pose_odom: _containers.RepeatedScalarFieldContainer[float]
    arm_q: _containers.RepeatedScalarFieldContainer[float]
    gripper: float
    def __init__(self, base_pose_odom: _Optional[_Iterable[float]] = ..., arm_q: _Optional[_Iterable[float]] = ..., gripper: _Optional[float] = ...) -> None: ...

class StartEpisodeRequest(_message.Message):
    __slots__ = ("episode_id", "reset")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    RESET_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    reset: bool
    def __init__(self, episode_id: _Optional[str] = ..., reset: _Optional[bool] = ...) -> None: ...

class StartEpisodeResponse(_message.Message):
    __slots__ = ("measured",)
    MEASURED_FIELD_NUMBER: _ClassVar[int]
    measured: RobotState
    def __init__(self, measured: _Optional[_Union[RobotState, _Mapping]] = ...) -> None: ...

class TrackRequest(_message.Message):
    __slots__ = ("episode_id", "target", "gripper", "control_mode", "base_target_world")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_FIELD_NUMBER: _ClassVar[int]
    CONTROL_MODE_FIELD_NUMBER: _ClassVar[int]
    BASE_TARGET_WORLD_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    target: _common_pb2.Pose
    gripper: float
    control_mode: ControlMode
    base_target_world: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, episode_id: _Optional[str] = ..., target: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., gripper: _Optional[float] = ..., control_mode: _Optional[_Union[ControlMode, str]] = ..., base_target_world: _Optional[_Iterable[float]] = ...) -> None: ...

class TrackResponse(_message.Message):
    __slots__ = ("base_pose_odom_command", "arm_q_command", "gripper_command", "measured", "converged", "position_error_m", "orientation_error_rad", "solve_time_ms")
    BASE_POSE_ODOM_COMMAND_FIELD_NUMBER: _ClassVar[int]
    ARM_Q_COMMAND_FIELD_NUMBER: _ClassVar[int]
    GRIPPER_COMMAND_FIELD_NUMBER: _ClassVar[int]
    MEASURED_FIELD_NUMBER: _ClassVar[int]
    CONVERGED_FIELD_NUMBER: _ClassVar[int]
    POSITION_ERROR_M_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_ERROR_RAD_FIELD_NUMBER: _ClassVar[int]
    SOLVE_TIME_MS_FIELD_NUMBER: _ClassVar[int]
    base_pose_odom_command: _containers.RepeatedScalarFieldContainer[float]
    arm_q_command: _containers.RepeatedScalarFieldContainer[float]
    gripper_command: float
    measured: RobotState
    converged: bool
    position_error_m: float
    orientation_error_rad: float
    solve_time_ms: float
    def __init__(self, base_pose_odom_command: _Optional[_Iterable[float]] = ..., arm_q_command: _Optional[_Iterable[float]] = ..., gripper_command: _Optional[float] = ..., measured: _Optional[_Union[RobotState, _Mapping]] = ..., converged: _Optional[bool] = ..., position_error_m: _Optional[float] = ..., orientation_error_rad: _Optional[float] = ..., solve_time_ms: _Optional[float] = ...) -> None: ...

class StopRequest(_message.Message):
    __slots__ = ("reason",)
    REASON_FIELD_NUMBER: _ClassVar[int]
    reason: str
    def __init__(self, reason: _Optional[str] = ...) -> None: ...

class StopResponse(_message.Message):
    __slots__ = ("measured",)
    MEASURED_FIELD_NUMBER: _ClassVar[int]
    measured: RobotState
    def __init__(self, measured: _Optional[_Union[RobotState, _Mapping]] = ...) -> None: ...

class MeasureRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class MeasureResponse(_message.Message):
    __slots__ = ("measured",)
    MEASURED_FIELD_NUMBER: _ClassVar[int]
    measured: RobotState
    def __init__(self, measured: _Optional[_Union[RobotState, _Mapping]] = ...) -> None: ...
