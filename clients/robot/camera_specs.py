"""Cameras named on the command line: ``NAME=KIND:ARG[,NAME=KIND:ARG...]``.

Kinds: ``realsense:SERIAL`` (a D435 by serial number), ``rtsp:URL`` (or ``rtsp:ARM_IP``, the Kinova
wrist stream ``rtsp://ARM_IP/color``), ``recorded:PATH`` (camera NAME of a HoMeR dataset's first
episode, or a PNG + .npy frame folder; ``homer_robot.cameras.recorded``) and ``standin:PORT`` (the
stand-in robot's rendered views, ``clients/robot/standin_cameras.py``). A base camera's extrinsics
come from ``CALIBRATION_DIR/NAME_extrinsics.json`` (``homer calibrate`` writes them) where that file exists.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from homer.clients.robot.standin_cameras import StandinCamera

from homer_robot.cameras.base import Camera, CameraError, load_base_from_camera
from homer_robot.cameras.realsense import RealSenseCamera
from homer_robot.cameras.recorded import RecordedCamera
from homer_robot.cameras.rtsp import RtspCamera, kinova_color_url

CAMERA_KINDS: tuple[str, ...] = ("realsense", "rtsp", "recorded", "standin")


@dataclass(frozen=True)
class CameraSpec:
    """One camera of ``--cameras``: its name in the observation, its kind and the kind's argument."""

    name: str
    kind: str
    argument: str


def parse_camera_specs(text: str) -> tuple[CameraSpec, ...]:
    """``NAME=KIND:ARG`` items separated by commas; ``ValueError`` naming the bad item."""
    specs: list[CameraSpec] = []
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        name, equals, rest = item.partition("=")
        kind, colon, argument = rest.partition(":")
        if not equals or not colon or not name or not argument or kind not in CAMERA_KINDS:
            raise ValueError(f"camera {item!r}: expected NAME=KIND:ARG with KIND one of {', '.join(CAMERA_KINDS)}")
        if any(spec.name == name for spec in specs):
            raise ValueError(f"camera {name!r} is named twice")
        specs.append(CameraSpec(name.strip(), kind, argument.strip()))
    if not specs:
        raise ValueError("no cameras: give --cameras NAME=KIND:ARG[,...] (e.g. base1=realsense:SERIAL)")
    return tuple(specs)


def open_camera(spec: CameraSpec, calibration_dir: Path | None = None) -> Camera:
    """The camera ``spec`` names, with ``calibration_dir/<name>_extrinsics.json`` (what ``homer calibrate``
    writes) as its extrinsics where that file exists."""
    calibration = None if calibration_dir is None else Path(calibration_dir) / f"{spec.name}_extrinsics.json"
    base_from_camera = load_base_from_camera(calibration) if calibration is not None and calibration.exists() else None
    if spec.kind == "realsense":
        return RealSenseCamera(spec.argument, spec.name, base_from_camera)
    if spec.kind == "rtsp":
        url = spec.argument if "://" in spec.argument or "!" in spec.argument else kinova_color_url(spec.argument)
        return RtspCamera(url, name=spec.name, base_from_camera=base_from_camera)
    if spec.kind == "recorded":
        path = Path(spec.argument)
        if (path / "zarr.json").exists():
            return RecordedCamera.from_dataset(path, spec.name)
        return RecordedCamera.from_folder(path)
    if spec.kind == "standin":
        return StandinCamera(spec.argument, spec.name)
    raise CameraError(f"unknown camera kind {spec.kind!r}")  # pragma: no cover (parse_camera_specs checks)


def open_cameras(specs: tuple[CameraSpec, ...], calibration_dir: Path | None = None) -> dict[str, Camera]:
    """Every camera of ``specs`` by name; those opened so far are closed if one fails."""
    cameras: dict[str, Camera] = {}
    try:
        for spec in specs:
            cameras[spec.name] = open_camera(spec, calibration_dir)
    except BaseException:
        for camera in cameras.values():
            camera.close()
        raise
    return cameras
