"""``HomerEnv``: TidyBot++ in MuJoCo, controlled at 10 Hz through the whole-body controller.

A step solves the IK from the *commanded* joints ``q_cmd`` (10,) (the actuators' targets, so that
tracking lag does not feed back into the IK), sends ``q_command`` and the gripper (0 open ... 1
closed) to the position actuators, runs 50 physics steps of 2 ms and observes. The world has z up,
the robot starts at the origin facing +x; poses are (7,) ``[x y z qw qx qy qz]``, cameras OpenCV.
``reset(seed)`` draws the scene from ``np.random.default_rng(seed)``, so the same seed and actions
give the same episode, bit for bit.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

# Offscreen rendering needs EGL on headless machines; MuJoCo reads this when it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np
from homer.clients.sim.cameras import CameraFrame, CameraRenderer, SegmentLabeler
from homer.clients.sim.pointcloud import WorkspaceCrop, fuse_frames, sample_point_cloud
from homer.clients.sim.tasks import make_task
from homer.clients.sim.tasks.base import Task
from homer_client.geometry import invert_transform, matrix_to_quat, pose_from_planar_frame, pose_to_matrix
from homer_client.vocabulary import ControlMode, Observation, ObsKey

from homer_wbc.config import WbcConfig
from homer_wbc.controller import SolveResult, WholeBodyController
from homer_wbc.interpolation import base_step_toward
from homer_wbc.robot_model import (
    CAMERAS,
    EE_SITE,
    GRIPPER_ACTUATOR,
    RETRACT_Q,
    build_robot_spec,
    controlled_actuator_indices,
    controlled_qpos_indices,
    gripper_opening,
)

POINT_CLOUD_CAMERAS: tuple[str, ...] = ("base1", "base2")
_WHOLE_BODY_KEYS = frozenset({"ee_target_world", "gripper", "wbc_mode"})
_DECOUPLED_KEYS = frozenset({"base_target", "ee_target_world", "ee_target_base", "gripper"})


@dataclass(frozen=True)
class EnvConfig:
    """Everything about an environment except the task.

    ``image_size`` is (H, W) pixels for every camera; ``cameras`` are rendered each step (colour,
    plus depth if ``depth``, plus segmentation if ``segmentation`` — ground truth for evaluation
    only). The point cloud fuses ``POINT_CLOUD_CAMERAS`` (which must be rendered with depth),
    keeps points with world ``z`` in ``[min_point_height_m, max_point_height_m]`` and base-frame
    ``x, y`` in the workspace ranges, closer than ``max_depth_m`` to the camera, and samples
    ``num_points`` by farthest-point sampling after a voxel pre-filter to ``fps_max_candidates``
    (``homer.clients.sim.pointcloud``). ``render=False`` skips cameras and point cloud (physics-only runs).
    ``wbc`` configures the whole-body controller; its ``dt`` must be ``1 / control_hz``.
    """

    image_size: tuple[int, int] = (128, 128)
    cameras: tuple[str, ...] = CAMERAS
    render: bool = True
    depth: bool = True
    segmentation: bool = False
    point_cloud: bool = True
    num_points: int = 1024
    min_point_height_m: float = 0.02
    max_point_height_m: float = 2.0
    workspace_x_range_m: tuple[float, float] = (-0.6, 2.5)
    workspace_y_range_m: tuple[float, float] = (-1.5, 1.5)
    max_depth_m: float = 5.0
    fps_max_candidates: int = 4096
    voxel_size_m: float = 0.005
    wbc: WbcConfig = field(default_factory=WbcConfig)
    control_hz: float = 10.0
    physics_dt: float = 0.002

    def __post_init__(self) -> None:
        if len(self.image_size) != 2 or not all(int(s) == s and s >= 1 for s in self.image_size):
            raise ValueError(f"EnvConfig.image_size must be (height, width) positive integers, got {self.image_size!r}")
        unknown = [cam for cam in self.cameras if cam not in CAMERAS]
        if unknown or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"EnvConfig.cameras must be distinct names from {CAMERAS}, got {self.cameras!r}")
        if self.render and self.point_cloud:
            missing = [cam for cam in POINT_CLOUD_CAMERAS if cam not in self.cameras]
            if missing or not self.depth:
                raise ValueError(
                    f"the point cloud needs depth from {POINT_CLOUD_CAMERAS}; set depth=True and render them"
                )
        if self.num_points < 1 or self.fps_max_candidates < self.num_points:
            raise ValueError(
                f"EnvConfig needs 1 <= num_points <= fps_max_candidates, got {self.num_points}, {self.fps_max_candidates}"
            )
        if not (self.control_hz > 0 and self.physics_dt > 0):
            raise ValueError("EnvConfig.control_hz and physics_dt must be positive")
        substeps = 1.0 / (self.control_hz * self.physics_dt)
        if abs(substeps - round(substeps)) > 1e-9 or round(substeps) < 1:
            raise ValueError(f"1 / (control_hz * physics_dt) must be a whole number of physics steps, got {substeps}")
        if not math.isclose(self.wbc.dt, 1.0 / self.control_hz, rel_tol=1e-9):
            raise ValueError(f"EnvConfig.wbc.dt ({self.wbc.dt}) must equal 1 / control_hz ({1.0 / self.control_hz})")
        self.crop()  # validates the workspace bounds

    @property
    def physics_steps_per_control(self) -> int:
        return int(round(1.0 / (self.control_hz * self.physics_dt)))

    def crop(self) -> WorkspaceCrop:
        return WorkspaceCrop(
            x_range_m=tuple(self.workspace_x_range_m),  # type: ignore[arg-type]
            y_range_m=tuple(self.workspace_y_range_m),  # type: ignore[arg-type]
            min_height_m=self.min_point_height_m,
            max_height_m=self.max_point_height_m,
            max_depth_m=self.max_depth_m,
        )


def _resolve_task(task: str | Task, options: dict[str, Any]) -> Task:
    if isinstance(task, Task):
        if options:
            raise ValueError(f"task options {sorted(options)} only apply when the task is given by name")
        return task
    if isinstance(task, str):
        return make_task(task, **options)
    raise TypeError(f"task must be a task name or a Task, got {type(task).__name__}")


def _pose_array(transform: np.ndarray) -> np.ndarray:
    return np.concatenate([transform[:3, 3], matrix_to_quat(transform[:3, :3])])


def _check_pose(name: str, value: object) -> np.ndarray:
    pose = np.asarray(value, dtype=np.float64)
    if pose.shape != (7,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"action[{name!r}] must be 7 finite numbers [x y z qw qx qy qz], got {value!r}")
    if np.linalg.norm(pose[3:]) < 1e-9:
        raise ValueError(f"action[{name!r}] has a zero quaternion")
    return pose


class HomerEnv:
    """Gymnasium-style environment; ``reset(seed)`` before the first ``step``."""

    def __init__(
        self,
        task: str | Task,
        config: EnvConfig | None = None,
        wbc_factory: Callable[[mujoco.MjModel, WbcConfig], Any] | None = None,
        **task_options: Any,
    ) -> None:
        """``wbc_factory(model, wbc_config)`` builds the controller for each compiled scene; the
        default is the in-process :class:`WholeBodyController`. Anything with the same ``solve``
        (for example a client of the WBC service) can stand in, as ``homer eval --remote`` does.
        A controller with an ``after_physics(ee_pose_world)`` method has it called in each
        ``step`` once the physics has stepped, before the cameras render, with the end
        effector's pose exactly as the step's observation reports it (the remote controller
        sends the next keypose step's ``Solve`` then)."""
        self.task: Task = _resolve_task(task, task_options)
        self.config = config if config is not None else EnvConfig()
        self._wbc_factory = wbc_factory or WholeBodyController
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.wbc: WholeBodyController | None = None
        self.step_count = 0
        self.seed: int | None = None
        self._renderer: CameraRenderer | None = None
        self._labeler: SegmentLabeler | None = None
        self._crop = self.config.crop()
        self._q_command = RETRACT_Q.copy()
        self._last_point_count = 0
        self._qpos_index = np.zeros(0, dtype=np.int64)  # set per compiled model in reset()
        self._actuator_index = np.zeros(0, dtype=np.int64)
        self._gripper_actuator = -1

    # Episode ---------------------------------------------------------------------------------

    def reset(self, seed: int) -> Observation:
        """Rebuild the scene from ``seed``, put the robot in ``RETRACT_Q`` (gripper open), observe."""
        if int(seed) != seed:
            raise ValueError(f"seed must be an integer, got {seed!r}")
        self.close()
        rng = np.random.default_rng(int(seed))
        spec = build_robot_spec(floor=True, keyframes=False)
        spec.option.timestep = self.config.physics_dt
        self.task.build_scene(spec, rng)
        model = spec.compile()
        data = mujoco.MjData(model)
        self._qpos_index = controlled_qpos_indices(model)
        self._actuator_index = controlled_actuator_indices(model)
        self._gripper_actuator = model.actuator(GRIPPER_ACTUATOR).id
        data.qpos[self._qpos_index] = RETRACT_Q
        data.ctrl[self._actuator_index] = RETRACT_Q
        data.ctrl[self._gripper_actuator] = 0.0
        mujoco.mj_forward(model, data)
        self.task.initialize(model, data, rng)
        mujoco.mj_forward(model, data)
        self.model, self.data, self.seed = model, data, int(seed)
        self.wbc = self._wbc_factory(model, self.config.wbc)
        self._labeler = SegmentLabeler(model, self.task.segment_names())
        self._renderer = CameraRenderer(model, self._labeler)
        self._q_command = RETRACT_Q.copy()
        self.step_count = 0
        return self.observe()

    def step(self, action: dict[str, Any]) -> tuple[Observation, bool, bool, dict[str, Any]]:
        """One control step; returns ``(obs, success, done, info)``.

        ``action``: ``{ee_target_world (7,), gripper[, wbc_mode]}`` (``whole_body``, the default, or
        ``arm_only``), or the decoupled ``{base_target (x, y, theta), ee_target_world | ee_target_base,
        gripper}``: the base command first moves toward ``base_target`` by at most its velocity limit
        per control period (theta the shorter way round), then the arm solves ``arm_only`` around it.
        ``ee_target_base`` is the target in the base frame of that stepped base command
        (:meth:`decoupled_target_world`), so an arm held at one ``ee_target_base`` rides the base.
        """
        model, data = self._require_reset()
        start = time.perf_counter()
        ee_target, gripper, mode, base_target = self._parse_action(action)
        q_start = self._q_command.copy()
        if base_target is not None:
            q_start[:3] = self._base_step_toward(q_start[:3], base_target)
            if "ee_target_base" in action:
                ee_target = pose_from_planar_frame(q_start[:3], ee_target)
        result: SolveResult = self.wbc.solve(q_start, (ee_target[:3], ee_target[3:]), mode=mode)  # type: ignore[union-attr]
        self._q_command = result.q_command.copy()
        data.ctrl[self._actuator_index] = self._q_command
        data.ctrl[self._gripper_actuator] = gripper
        after_wbc = time.perf_counter()
        for _ in range(self.config.physics_steps_per_control):
            mujoco.mj_step(model, data)
        # mj_step leaves positions/cameras at the state before its last integration; refresh them
        # so the observation (poses, images) is of the final qpos. The state itself is unchanged.
        mujoco.mj_forward(model, data)
        self.step_count += 1
        after_physics = time.perf_counter()
        after_physics_hook = getattr(self.wbc, "after_physics", None)
        if after_physics_hook is not None:
            after_physics_hook(_pose_array(self._world_from_ee()))
        success = bool(self.task.success(model, data))
        done = success or self.step_count >= self.task.max_steps
        obs, observe_timing = self._observe_timed()
        end = time.perf_counter()
        info = {
            "wbc": {
                "mode": mode,
                "converged": result.converged,
                "position_error_m": result.position_error_m,
                "orientation_error_rad": result.orientation_error_rad,
                "iterations": result.iterations,
            },
            "q_command": self._q_command.copy(),
            "target_point_world": np.asarray(self.task.target_point_world(model, data), dtype=np.float64),
            "object_poses": self.object_poses(),
            "point_cloud_size": self._last_point_count,
            "success": success,
            "timing": {
                "wbc_s": after_wbc - start,
                "physics_s": after_physics - after_wbc,
                **observe_timing,
                "step_s": end - start,
            },
        }
        return obs, success, done, info

    def _parse_action(self, action: dict[str, Any]) -> tuple[np.ndarray, float, str, np.ndarray | None]:
        if not isinstance(action, dict):
            raise TypeError(f"action must be a dict, got {type(action).__name__}")
        keys = set(action)
        decoupled = "base_target" in keys
        allowed = _DECOUPLED_KEYS if decoupled else _WHOLE_BODY_KEYS
        targets = keys & {"ee_target_world", "ee_target_base"}
        if keys - allowed or len(targets) != 1 or "gripper" not in keys:
            form = (
                "decoupled {base_target, ee_target_world or ee_target_base, gripper}"
                if decoupled
                else "{ee_target_world, gripper[, wbc_mode]}"
            )
            raise ValueError(f"action keys {sorted(keys)} do not match the {form} form")
        (target_key,) = targets
        ee_target = _check_pose(target_key, action[target_key])
        gripper = float(action["gripper"])
        if not 0.0 <= gripper <= 1.0:
            raise ValueError(f"action['gripper'] must be in [0, 1] (0 open, 1 closed), got {action['gripper']!r}")
        base_target = None
        mode = ControlMode.ARM_ONLY.value
        if decoupled:
            base_target = np.asarray(action["base_target"], dtype=np.float64)
            if base_target.shape != (3,) or not np.all(np.isfinite(base_target)):
                raise ValueError(
                    f"action['base_target'] must be 3 finite numbers (x, y, theta), got {action['base_target']!r}"
                )
        else:
            mode = action.get("wbc_mode", ControlMode.WHOLE_BODY.value)
            ControlMode.parse(mode, "action['wbc_mode']")
        return ee_target, gripper, mode, base_target

    def decoupled_target_world(self, base_target: np.ndarray, ee_target_base: np.ndarray) -> np.ndarray:
        """The world-frame target (7,) a decoupled step with ``ee_target_base`` solves for:
        ``world_from_base' @ ee_target_base``, with ``base'`` the base command after this step."""
        base_next = self._base_step_toward(self._q_command[:3], np.asarray(base_target, np.float64))
        return pose_from_planar_frame(base_next, ee_target_base)

    def _base_step_toward(self, base_now: np.ndarray, base_target: np.ndarray) -> np.ndarray:
        """Base command one control period later: toward the target, each axis within ``v_max / control_hz``."""
        return base_step_toward(
            base_now, base_target, np.asarray(self.config.wbc.base_velocity_limit) / self.config.control_hz
        )

    # Observation -----------------------------------------------------------------------------

    def observe(self) -> Observation:
        """The observation of the current state: end-effector poses (world, base), gripper opening,
        base pose, joints ``q`` and step; when rendering, each camera's images and calibration and
        the fused point cloud (docs/simulation.md)."""
        return self._observe_timed()[0]

    def _observe_timed(self) -> tuple[Observation, dict[str, float]]:
        model, data = self._require_reset()
        cfg = self.config
        q = data.qpos[self._qpos_index].copy()
        world_from_base = self.world_from_base()
        world_from_ee = self._world_from_ee()
        obs: Observation = {
            ObsKey.EE_POSE_WORLD: _pose_array(world_from_ee),
            ObsKey.EE_POSE_BASE: _pose_array(invert_transform(world_from_base) @ world_from_ee),
            ObsKey.GRIPPER_OPENING: gripper_opening(model, data),
            ObsKey.BASE_POSE: q[:3].copy(),
            ObsKey.Q: q,
            ObsKey.STEP: self.step_count,
        }
        timing = {"render_s": 0.0, "point_cloud_s": 0.0}
        if not cfg.render:
            return obs, timing
        start = time.perf_counter()
        height, width = cfg.image_size
        frames: dict[str, CameraFrame] = {
            cam: self._renderer.capture(data, cam, height, width, depth=cfg.depth, segmentation=cfg.segmentation)  # type: ignore[union-attr]
            for cam in cfg.cameras
        }
        after_render = time.perf_counter()
        obs[ObsKey.RGB] = {cam: frame.rgb for cam, frame in frames.items()}
        if cfg.depth:
            obs[ObsKey.DEPTH] = {cam: frame.depth_m for cam, frame in frames.items()}
        obs[ObsKey.INTRINSICS] = {cam: frame.intrinsics for cam, frame in frames.items()}
        obs[ObsKey.WORLD_FROM_CAMERA] = {cam: frame.world_from_camera for cam, frame in frames.items()}
        if cfg.segmentation:
            obs[ObsKey.SEGMENTATION] = {cam: frame.segmentation for cam, frame in frames.items()}
            obs[ObsKey.SEGMENT_NAMES] = dict(self._labeler.id_to_name)  # type: ignore[union-attr]
        if cfg.point_cloud:
            obs[ObsKey.POINT_CLOUD] = self._point_cloud([frames[cam] for cam in POINT_CLOUD_CAMERAS], world_from_base)
        timing["render_s"] = after_render - start
        timing["point_cloud_s"] = time.perf_counter() - after_render
        return obs, timing

    def _point_cloud(self, frames: list[CameraFrame], world_from_base: np.ndarray) -> np.ndarray:
        """(N, 6) float32 world xyz + rgb; all zeros when nothing is left after the crop (see ``info``)."""
        cfg = self.config
        points, colours = fuse_frames(frames, self._crop, world_from_base)
        self._last_point_count = len(points)
        if len(points) == 0:
            return np.zeros((cfg.num_points, 6), dtype=np.float32)
        return sample_point_cloud(
            points, colours, cfg.num_points, max_candidates=cfg.fps_max_candidates, voxel_size_m=cfg.voxel_size_m
        )

    # State queries ---------------------------------------------------------------------------

    def _world_from_ee(self) -> np.ndarray:
        _, data = self._require_reset()
        site = data.site(EE_SITE)
        transform = np.eye(4)
        transform[:3, :3] = site.xmat.reshape(3, 3)
        transform[:3, 3] = site.xpos
        return transform

    def ee_pose_world(self) -> np.ndarray:
        """Measured (7,) pose of ``pinch_site`` in the world."""
        return _pose_array(self._world_from_ee())

    def world_from_base(self) -> np.ndarray:
        """Measured (4, 4) pose of ``base_link`` (on the floor under the base centre, x forward) in the world."""
        _, data = self._require_reset()
        body = data.body("base_link")
        return pose_to_matrix(body.xpos, body.xquat)

    @property
    def q_command(self) -> np.ndarray:
        """The commanded joint positions (10,) the next IK solve starts from."""
        return self._q_command.copy()

    def object_poses(self) -> dict[str, np.ndarray]:
        """(7,) world pose of every body the task names in ``segment_names()``."""
        _, data = self._require_reset()
        return {
            body: np.concatenate([data.body(body).xpos, data.body(body).xquat]) for body in self.task.segment_names()
        }

    def render_frame(self, camera: str, size: tuple[int, int] | None = None) -> np.ndarray:
        """(H, W, 3) uint8 colour image of ``camera`` at ``size`` (H, W; default the config's), e.g. for videos."""
        _, data = self._require_reset()
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; the cameras are {CAMERAS}")
        height, width = size if size is not None else self.config.image_size
        return self._renderer.render_rgb(data, camera, int(height), int(width))  # type: ignore[union-attr]

    def _require_reset(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        if self.model is None or self.data is None:
            raise RuntimeError("call reset(seed) before stepping or observing the environment")
        return self.model, self.data

    def close(self) -> None:
        """Frees the renderers (GL contexts) and the scene; ``reset`` starts a new one."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.model = self.data = self.wbc = None

    def __enter__(self) -> HomerEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
