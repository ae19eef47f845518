"""``homer robot standin``: tidybot2's base and arm servers, backed by the project's MuJoCo TidyBot++.

Two ``BaseManager`` servers on 127.0.0.1 (only: the protocol is pickle) with tidybot2's exact
registration (``Base``, ``Arm``; their methods and dict keys, ``homer_robot.tidybot``) and the
authkey from ``HOMER_RPC_AUTHKEY``, so that the real robot's client path runs unchanged against
a simulation (``clients/robot/standin_sim.py``); with a camera server for its rendered views on
``--camera-port`` (50002; 0: none, ``clients/robot/standin_cameras.py``). ``Arm.inject_fault`` and
``Arm.task_success`` exist on the stand-in only.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from homer.clients.robot.standin_cameras import DEFAULT_CAMERA_PORT, StandinCameraServer
from homer.clients.robot.standin_sim import SimRobot
from homer.clients.sim.tasks import TASK_NAMES

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_robot import frames, tidybot

TaskName = Literal[TASK_NAMES]  # type: ignore[valid-type]
FaultKind = Literal["once", "until_reset"]
FAULT_KINDS: tuple[str, ...] = ("once", "until_reset")


@dataclass(frozen=True)
class StandinConfig:
    """What ``homer robot standin`` serves, and where (always 127.0.0.1; the authkey from HOMER_RPC_AUTHKEY)."""

    base_port: int = tidybot.DEFAULT_BASE_PORT
    """TCP port of the base server"""
    arm_port: int = tidybot.DEFAULT_ARM_PORT
    """TCP port of the arm server"""
    task: TaskName = "cube"
    """the simulated scene the robot stands in"""
    seed: int = 0
    """scene seed"""
    control_hz: float = 100.0
    """rate of the stand-in's controllers; physics steps of 2 ms in between, in real time"""
    camera_port: int = DEFAULT_CAMERA_PORT
    """TCP port of the camera server (--cameras NAME=standin:PORT); 0: no cameras"""
    image_size: int = field(default=128, metadata=option(metavar="PX"))
    """rendered image side, pixels"""
    fps: float = 15.0
    """camera frames rendered per second"""
    marker: bool = False
    """the gripper holds homer calibrate's ArUco marker (id 0, DICT_4X4_50, 50 mm)"""


class Base:
    """tidybot2's ``Base``: ``reset``, ``execute_action({'base_pose'})``, ``get_state``, ``close``."""

    def __init__(
        self, robot: SimRobot, max_vel=tidybot.BASE_MAX_VEL, max_accel=tidybot.BASE_SERVER_DEFAULT_MAX_ACCEL
    ) -> None:
        self._robot = robot
        self.max_vel, self.max_accel = tuple(max_vel), tuple(max_accel)

    def reset(self) -> None:
        self._robot.reset_base(self.max_vel, self.max_accel)

    def execute_action(self, action: Mapping[str, np.ndarray]) -> None:
        self._robot.set_base_target(tidybot.base_action(action[tidybot.BASE_POSE])[tidybot.BASE_POSE])

    def get_state(self) -> dict[str, np.ndarray]:
        return {tidybot.BASE_POSE: self._robot.base_pose_odom()}

    def close(self) -> None:
        pass  # the stand-in's physics runs on; the real base stops its control loop


class Arm:
    """HoMeR's ``Arm``: ``reset``, ``execute_action({'arm_qpos', 'gripper_pos'})``, ``get_qpos``, ``get_state``,
    ``close``; and, on the stand-in only, ``inject_fault(kind)``."""

    def __init__(self, robot: SimRobot, faults: dict[str, str | None]) -> None:
        self._robot = robot
        self._faults = faults  # shared by every Arm of the server: one physical arm

    def reset(self) -> None:
        self._faults["kind"] = None  # tidybot2's reset clears the arm's faults first
        self._robot.reset_arm()

    def execute_action(self, action: Mapping[str, np.ndarray]) -> None:
        kind = self._faults["kind"]
        if kind is not None:
            if kind == "once":
                self._faults["kind"] = None
            raise RuntimeError(f"stand-in arm fault ({kind}): injected by inject_fault; Arm.reset() clears it")
        checked = tidybot.arm_action(action[tidybot.ARM_QPOS], np.asarray(action[tidybot.GRIPPER_POS]).item())
        self._robot.set_arm_target(checked[tidybot.ARM_QPOS], float(checked[tidybot.GRIPPER_POS][0]))

    def get_qpos(self) -> np.ndarray:
        return frames.wrap_to_pi(self._robot.arm_q())  # [-pi, pi), as HoMeR's arm server

    def get_state(self) -> dict[str, np.ndarray]:
        position, quat_wxyz, gripper = self._robot.arm_state()
        return {
            tidybot.ARM_POS: position,
            tidybot.ARM_QUAT: tidybot.wxyz_to_arm_quat(quat_wxyz),  # (x y z w), w >= 0: tidybot2's order
            tidybot.GRIPPER_POS: np.array([gripper]),
        }

    def close(self) -> None:
        pass

    def inject_fault(self, kind: FaultKind = "once") -> None:
        """Stand-in only: the next ``execute_action`` raises (``once``), or every one until ``reset`` (``until_reset``)."""
        if kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {FAULT_KINDS}, got {kind!r}")
        self._faults["kind"] = kind

    def task_success(self) -> bool:
        """Stand-in only: whether the simulated task succeeds now (the simulator's success test)."""
        return self._robot.task_success()


class StandinServers:
    """Both servers in this process, each serving in a thread; ``close()`` stops them and the physics."""

    def __init__(self, config: StandinConfig, authkey: bytes) -> None:
        self.robot = SimRobot(config.task, config.seed, config.control_hz, config.marker)
        faults: dict[str, str | None] = {"kind": None}
        host = tidybot.DEFAULT_HOST

        def make_base(max_vel=tidybot.BASE_MAX_VEL, max_accel=tidybot.BASE_SERVER_DEFAULT_MAX_ACCEL) -> Base:
            return Base(self.robot, max_vel, max_accel)

        def make_arm() -> Arm:
            return Arm(self.robot, faults)

        # Subclasses of this instance's own: register() edits the class's registry, which its server reads.
        base_manager = type("StandinBaseManager", (tidybot.BaseManager,), {})
        arm_manager = type("StandinArmManager", (tidybot.ArmManager,), {})
        base_manager.register(tidybot.BASE_TYPE, make_base)
        arm_manager.register(tidybot.ARM_TYPE, make_arm)
        self._servers = [
            tidybot.stoppable_server(base_manager(address=(host, config.base_port), authkey=authkey)),
            tidybot.stoppable_server(arm_manager(address=(host, config.arm_port), authkey=authkey)),
        ]
        self.addresses = [tuple(server.address) for server in self._servers]
        self._threads = [
            threading.Thread(target=_serve_forever, args=(server,), name=f"standin-{name}", daemon=True)
            for server, name in zip(self._servers, ("base", "arm"))
        ]
        for thread in self._threads:
            thread.start()

    def serving(self) -> bool:
        """Whether either server's thread still runs."""
        return any(thread.is_alive() for thread in self._threads)

    def close(self) -> None:
        for server in self._servers:
            server.stop()
        for thread in self._threads:
            thread.join(timeout=3.0)
        self.robot.close()


def _serve_forever(server: tidybot.StoppableServer) -> None:
    server.serve_forever()


def serve(config: StandinConfig) -> int:
    """Serve until interrupted; 2 when the authkey is missing or a port is taken."""
    try:
        authkey = tidybot.authkey_from_env()
        servers = StandinServers(config, authkey)
    except (RuntimeError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cameras = None
    if config.camera_port:
        try:
            size = (config.image_size, config.image_size)
            cameras = StandinCameraServer(servers.robot, config.camera_port, authkey, image_hw=size, fps=config.fps)
        except OSError as exc:
            servers.close()
            print(f"error: camera server: {exc}", file=sys.stderr)
            return 2
    (bh, bp), (ah, ap) = servers.addresses
    served = "" if cameras is None else f", cameras {cameras.address[0]}:{cameras.address[1]}"
    print(f"stand-in robot ({config.task}, seed {config.seed}): base server {bh}:{bp}, arm server {ah}:{ap}{served}")
    sys.stdout.flush()
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        if cameras is not None:
            cameras.close()
        servers.close()
    return 0


def add_subcommands(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "standin",
        help="tidybot2's base and arm servers and the cameras on 127.0.0.1, backed by the MuJoCo robot",
        description="Serve tidybot2's Base (port 50000) and Arm (50001) managers and the rendered cameras "
        "(50002) on 127.0.0.1 with the authkey from HOMER_RPC_AUTHKEY, backed by the project's MuJoCo "
        "TidyBot++ in real time.",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, StandinConfig)
    parser.set_defaults(func=lambda args: serve(config_from_args(StandinConfig, args)))
