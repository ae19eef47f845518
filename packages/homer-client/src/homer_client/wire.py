"""Conversions between numpy arrays and the ``homer_client.v1`` wire messages, with validation.

The formats are those of ``protos/homer/v1/common.proto`` (a ``Tensor`` is dtype, shape and
little-endian row-major bytes, never pickle; a pose is metres and a w x y z quaternion). Every
conversion raises ``ValueError`` naming the wrong field (servers answer ``INVALID_ARGUMENT``). The
``homer.v1`` enums of ``PolicyMode`` and ``ControlMode`` are mapped here and nowhere else. numpy and
protobuf only; png and jpeg images need pillow (homer-client's ``images`` extra).
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from homer_client.geometry import quat_norm
from homer_client.v1 import common_pb2, policy_pb2, wbc_pb2
from homer_client.vocabulary import MAX_NAME_CHARS, MAX_PROMPT_CHARS, ControlForm, ControlMode, PolicyMode

# Plain numeric dtypes that may travel in a Tensor, by numpy name.
TENSOR_DTYPES: frozenset[str] = frozenset(
    {
        "bool",
        "int8",
        "int16",
        "int32",
        "int64",
        "uint8",
        "uint16",
        "uint32",
        "uint64",
        "float16",
        "float32",
        "float64",
        "complex64",
        "complex128",
    }
)
IMAGE_FORMATS: tuple[str, ...] = ("png", "jpeg", "raw")
# The size limits of a request's strings (MAX_NAME_CHARS, MAX_PROMPT_CHARS) are the vocabulary's,
# checked before anything else reads them.
PREVIEW_CHARS = 40  # how much of a bad string an error message quotes
# A quaternion whose norm is below this (or not finite) has no direction to normalise to.
_MIN_QUATERNION_NORM = 1e-9


# --------------------------------------------------------------------------- strings


def preview(text: str, limit: int = PREVIEW_CHARS) -> str:
    """``repr`` of ``text``, or of its first ``limit`` characters and how long it was.

    Error messages quote what they were given through this, so a 100 KB string never makes
    a reply too large to deliver.
    """
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text)} characters)"


def check_text(value: str, field: str, max_chars: int = MAX_NAME_CHARS) -> str:
    """``value`` if it has at most ``max_chars`` characters, else a ``ValueError`` naming ``field``."""
    if len(value) > max_chars:
        raise ValueError(f"{field}: at most {max_chars} characters, got {len(value)} ({preview(value)})")
    return value


def check_prompt(value: str, field: str = "prompt") -> str:
    """``value`` if it has at most ``MAX_PROMPT_CHARS`` characters, else a ``ValueError`` naming ``field``."""
    return check_text(value, field, MAX_PROMPT_CHARS)


def check_choice(value: str, choices: Sequence[str], field: str) -> str:
    """``value`` if it is one of ``choices``, else a ``ValueError`` quoting at most a short prefix."""
    if value not in choices:
        raise ValueError(f"{field}: expected one of {list(choices)}, got {preview(value)}")
    return value


# --------------------------------------------------------------------------- tensors


def tensor_to_numpy(tensor: common_pb2.Tensor, field: str = "tensor") -> np.ndarray:
    """The array a ``Tensor`` message holds (a writable copy in native byte order).

    ``field`` names the message in error messages (for example ``"frames[0].depth"``).
    """
    if tensor.dtype not in TENSOR_DTYPES:
        raise ValueError(f"{field}.dtype: expected one of {sorted(TENSOR_DTYPES)}, got {preview(tensor.dtype)}")
    shape = tuple(int(d) for d in tensor.shape)
    negative = [d for d in shape if d < 0]
    if negative:
        raise ValueError(f"{field}.shape: dimensions must be >= 0, got {list(shape)}")
    dtype = np.dtype(tensor.dtype)
    expected_bytes = math.prod(shape) * dtype.itemsize
    if len(tensor.data) != expected_bytes:
        raise ValueError(
            f"{field}.data: shape {list(shape)} of {tensor.dtype} needs {expected_bytes} bytes, got {len(tensor.data)}"
        )
    wire = np.frombuffer(tensor.data, dtype=dtype.newbyteorder("<")).reshape(shape)
    return wire.astype(dtype.newbyteorder("="), copy=True)


def numpy_to_tensor(array: ArrayLike, field: str = "tensor") -> common_pb2.Tensor:
    """A ``Tensor`` message holding ``array`` (any byte order or memory layout)."""
    array = np.asarray(array)
    name = array.dtype.name
    if array.dtype.kind not in "biufc" or name not in TENSOR_DTYPES:
        raise ValueError(
            f"{field}: dtype {array.dtype!s} cannot travel in a Tensor; expected one of {sorted(TENSOR_DTYPES)}"
        )
    little = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return common_pb2.Tensor(dtype=name, shape=list(array.shape), data=little.tobytes())


# --------------------------------------------------------------------------- images

MAX_IMAGE_PIXELS = 4096 * 4096  # a camera frame; far above any the policies or MolMo take


def _pillow() -> Any:
    """``PIL.Image``, imported on first use: pillow is the optional ``images`` extra of homer-client."""
    try:
        from PIL import Image as PILImage  # optional extra: only png and jpeg images need it
    except ImportError as exc:
        raise ImportError(
            "png and jpeg images need pillow: pip install 'homer-client[images]' (or send images as 'raw')"
        ) from exc
    return PILImage


def image_to_numpy(image: common_pb2.Image, field: str = "image") -> NDArray[np.uint8]:
    """The uint8 RGB array (height x width x 3) an ``Image`` message holds.

    ``width`` and ``height`` must match the decoded image (for ``"raw"`` they define it), and
    an image may hold at most ``MAX_IMAGE_PIXELS``: the sizes are checked before any pixel is
    decoded, so a small file that claims a huge image costs nothing.
    """
    if image.format not in IMAGE_FORMATS:
        raise ValueError(f"{field}.format: expected one of {list(IMAGE_FORMATS)}, got {preview(image.format)}")
    if image.width <= 0 or image.height <= 0:
        raise ValueError(f"{field}: width and height must be positive, got width={image.width} height={image.height}")
    if image.width * image.height > MAX_IMAGE_PIXELS:
        raise ValueError(
            f"{field}: {image.height}x{image.width} is more than the {MAX_IMAGE_PIXELS} pixels an image may hold"
        )
    if image.format == "raw":
        expected_bytes = image.width * image.height * 3
        if len(image.data) != expected_bytes:
            raise ValueError(
                f"{field}.data: raw RGB {image.height}x{image.width}x3 needs {expected_bytes} bytes, "
                f"got {len(image.data)}"
            )
        return np.frombuffer(image.data, dtype=np.uint8).reshape(image.height, image.width, 3).copy()

    PILImage = _pillow()
    try:
        with PILImage.open(io.BytesIO(image.data)) as decoded:  # reads the header only
            actual_format = (decoded.format or "").lower()
            if actual_format != image.format:
                raise ValueError(
                    f"{field}: format says {image.format!r} but the data is {actual_format or 'unknown'!r}"
                )
            # Compare sizes before decoding the pixels: a small file may claim a huge image.
            if decoded.size != (image.width, image.height):
                raise ValueError(
                    f"{field}: header says {image.height}x{image.width} (height x width), "
                    f"the encoded image is {decoded.size[1]}x{decoded.size[0]}"
                )
            rgb = np.array(decoded.convert("RGB"), dtype=np.uint8)  # a writable copy
    except (PILImage.UnidentifiedImageError, OSError, SyntaxError, PILImage.DecompressionBombError) as exc:
        raise ValueError(f"{field}.data: cannot decode as {image.format}: {exc}") from None
    return rgb


def numpy_to_image(
    rgb: ArrayLike, format: str = "png", jpeg_quality: int = 90, field: str = "image"
) -> common_pb2.Image:
    """An ``Image`` message of a uint8 RGB array (height x width x 3).

    ``"png"`` and ``"raw"`` are lossless; ``"jpeg"`` is lossy (``jpeg_quality`` in 1..95).
    """
    if format not in IMAGE_FORMATS:
        raise ValueError(f"{field}: format must be one of {list(IMAGE_FORMATS)}, got {format!r}")
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        raise ValueError(f"{field}: expected a uint8 array, got dtype {rgb.dtype}")
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] == 0 or rgb.shape[1] == 0:
        raise ValueError(f"{field}: expected shape (height, width, 3) with height, width > 0, got {rgb.shape}")
    height, width = rgb.shape[:2]
    if format == "raw":
        data = np.ascontiguousarray(rgb).tobytes()
    else:
        PILImage = _pillow()
        buffer = io.BytesIO()
        pil = PILImage.fromarray(np.ascontiguousarray(rgb), mode="RGB")
        if format == "jpeg":
            if not 1 <= jpeg_quality <= 95:
                raise ValueError(f"{field}: jpeg_quality must be in 1..95, got {jpeg_quality}")
            pil.save(buffer, format="JPEG", quality=jpeg_quality)
        else:
            pil.save(buffer, format="PNG", compress_level=1)
        data = buffer.getvalue()
    return common_pb2.Image(format=format, width=width, height=height, data=data)


# --------------------------------------------------------------------------- poses


def _finite_vector(values: ArrayLike, length: int, field: str) -> NDArray[np.float64]:
    try:
        vector = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{field}: expected {length} numbers, got {values!r} ({exc})") from None
    if vector.shape != (length,):
        raise ValueError(f"{field}: expected {length} values, got {vector.size} (shape {vector.shape})")
    bad = np.flatnonzero(~np.isfinite(vector))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{field}[{i}] must be finite, got {vector[i]}")
    return vector


def _normalized_quaternion(values: ArrayLike, field: str) -> NDArray[np.float64]:
    """``q / |q|`` for a (w, x, y, z) quaternion; refuses zero, tiny and overflowing norms."""
    q = _finite_vector(values, 4, field)
    norm = quat_norm(q)  # scaled first, so that huge values do not overflow
    if not math.isfinite(norm) or norm < _MIN_QUATERNION_NORM:
        raise ValueError(
            f"{field}: a (w, x, y, z) quaternion needs a norm >= {_MIN_QUATERNION_NORM:g} to be "
            f"normalised, got norm {norm:g} for {q.tolist()}"
        )
    return q / norm


def pose_from_proto(
    pose: common_pb2.Pose, field: str = "pose", normalize: bool = True
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(position (3,), unit quaternion (4,) w x y z)`` of a ``Pose`` message.

    With ``normalize=False`` the quaternion is checked the same way but returned as sent: for
    measured poses (proprioception) that must reach a policy bit for bit as they would in-process.
    """
    position = _finite_vector(list(pose.position), 3, f"{field}.position")
    quaternion = _normalized_quaternion(list(pose.quaternion), f"{field}.quaternion")
    if not normalize:
        quaternion = np.asarray(list(pose.quaternion), dtype=np.float64)
    return position, quaternion


def pose_to_proto(
    position: ArrayLike, quaternion: ArrayLike, field: str = "pose", normalize: bool = True
) -> common_pb2.Pose:
    """A ``Pose`` message; the quaternion (w, x, y, z) is normalised on the way (checked only, with
    ``normalize=False``)."""
    position = _finite_vector(position, 3, f"{field}.position")
    checked = _normalized_quaternion(quaternion, f"{field}.quaternion")
    quaternion = checked if normalize else np.asarray(quaternion, dtype=np.float64)
    return common_pb2.Pose(position=position.tolist(), quaternion=quaternion.tolist())


# --------------------------------------------------------------------------- camera frames


def _check_transform(world_from_camera: np.ndarray, field: str) -> np.ndarray:
    if world_from_camera.shape != (4, 4):
        raise ValueError(f"{field}: expected a 4x4 transform, got shape {world_from_camera.shape}")
    if not np.all(np.isfinite(world_from_camera)):
        raise ValueError(f"{field}: must be finite")
    if not np.allclose(world_from_camera[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError(f"{field}: last row must be [0, 0, 0, 1], got {world_from_camera[3].tolist()}")
    rotation = world_from_camera[:3, :3]
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-4) or np.linalg.det(rotation) < 0:
        raise ValueError(f"{field}: the upper-left 3x3 block is not a rotation matrix")
    return world_from_camera.astype(np.float64)


def _check_intrinsics(intrinsics: np.ndarray, field: str) -> np.ndarray:
    if intrinsics.shape != (3, 3):
        raise ValueError(f"{field}: expected a 3x3 pinhole matrix K, got shape {intrinsics.shape}")
    if not np.all(np.isfinite(intrinsics)):
        raise ValueError(f"{field}: must be finite")
    if intrinsics[0, 0] <= 0 or intrinsics[1, 1] <= 0:
        raise ValueError(
            f"{field}: focal lengths K[0,0] and K[1,1] must be positive, got {intrinsics[0, 0]} and {intrinsics[1, 1]}"
        )
    return intrinsics.astype(np.float64)


def _check_depth(depth: np.ndarray, rgb_shape: tuple[int, ...], field: str) -> np.ndarray:
    if depth.dtype.kind != "f":
        raise ValueError(f"{field}: expected float32 metres, got dtype {depth.dtype}")
    if depth.shape != rgb_shape[:2]:
        raise ValueError(f"{field}: expected the rgb image's height x width {rgb_shape[:2]}, got shape {depth.shape}")
    return depth.astype(np.float32)


def camera_frame_to_dict(frame: common_pb2.CameraFrame, field: str = "frame") -> dict[str, Any]:
    """The arrays of a ``CameraFrame``.

    Returns ``{"name": str, "rgb": uint8 HxWx3, "depth": float32 HxW | None,
    "intrinsics": float64 3x3 | None, "world_from_camera": float64 4x4 | None}``; a field the
    message does not carry is ``None``. Depth of 0 or non-finite means missing, as on the wire.
    """
    if not frame.name:
        raise ValueError(f"{field}.name: must not be empty")
    check_text(frame.name, f"{field}.name")
    if not frame.HasField("rgb"):
        raise ValueError(f"{field}.rgb: missing")
    rgb = image_to_numpy(frame.rgb, f"{field}.rgb")
    depth = intrinsics = world_from_camera = None
    if frame.HasField("depth"):
        depth = _check_depth(tensor_to_numpy(frame.depth, f"{field}.depth"), rgb.shape, f"{field}.depth")
    if frame.HasField("intrinsics"):
        intrinsics = _check_intrinsics(tensor_to_numpy(frame.intrinsics, f"{field}.intrinsics"), f"{field}.intrinsics")
    if frame.HasField("world_from_camera"):
        world_from_camera = _check_transform(
            tensor_to_numpy(frame.world_from_camera, f"{field}.world_from_camera"), f"{field}.world_from_camera"
        )
    return {
        "name": frame.name,
        "rgb": rgb,
        "depth": depth,
        "intrinsics": intrinsics,
        "world_from_camera": world_from_camera,
    }


def camera_frame_from_arrays(
    name: str,
    rgb: ArrayLike,
    depth: ArrayLike | None = None,
    intrinsics: ArrayLike | None = None,
    world_from_camera: ArrayLike | None = None,
    image_format: str = "png",
    field: str = "frame",
) -> common_pb2.CameraFrame:
    """A ``CameraFrame`` message; depth travels as float32, intrinsics and pose as float64."""
    if not name:
        raise ValueError(f"{field}.name: must not be empty")
    rgb = np.asarray(rgb)
    frame = common_pb2.CameraFrame(name=name, rgb=numpy_to_image(rgb, image_format, field=f"{field}.rgb"))
    if depth is not None:
        frame.depth.CopyFrom(numpy_to_tensor(_check_depth(np.asarray(depth), rgb.shape, f"{field}.depth")))
    if intrinsics is not None:
        checked = _check_intrinsics(np.asarray(intrinsics, dtype=np.float64), f"{field}.intrinsics")
        frame.intrinsics.CopyFrom(numpy_to_tensor(checked))
    if world_from_camera is not None:
        checked = _check_transform(np.asarray(world_from_camera, dtype=np.float64), f"{field}.world_from_camera")
        frame.world_from_camera.CopyFrom(numpy_to_tensor(checked))
    return frame


# --------------------------------------------------------------------------- modes

_POLICY_MODE_TO_PROTO: dict[PolicyMode, int] = {
    PolicyMode.KEYPOSE: policy_pb2.MODE_KEYPOSE,
    PolicyMode.DENSE: policy_pb2.MODE_DENSE,
    PolicyMode.TERMINATE: policy_pb2.MODE_TERMINATE,
    PolicyMode.BASE_KEYPOSE: policy_pb2.MODE_BASE_KEYPOSE,
}
_POLICY_MODE_FROM_PROTO: dict[int, PolicyMode] = {number: mode for mode, number in _POLICY_MODE_TO_PROTO.items()}
_CONTROL_MODE_TO_PROTO: dict[ControlMode, int] = {
    ControlMode.WHOLE_BODY: wbc_pb2.CONTROL_MODE_WHOLE_BODY,
    ControlMode.ARM_ONLY: wbc_pb2.CONTROL_MODE_ARM_ONLY,
}
_CONTROL_MODE_FROM_PROTO: dict[int, ControlMode] = {number: mode for mode, number in _CONTROL_MODE_TO_PROTO.items()}
_CONTROL_FORM_TO_PROTO: dict[ControlForm, int] = {
    ControlForm.WHOLE_BODY: policy_pb2.CONTROL_FORM_WHOLE_BODY,
    ControlForm.BASE_ARM: policy_pb2.CONTROL_FORM_BASE_ARM,
}
_CONTROL_FORM_FROM_PROTO: dict[int, ControlForm] = {number: form for form, number in _CONTROL_FORM_TO_PROTO.items()}


def policy_mode_to_proto(mode: PolicyMode | str) -> int:
    """The ``homer.v1.Mode`` number of a policy mode (or of its name)."""
    return _POLICY_MODE_TO_PROTO[PolicyMode.parse(mode)]


def policy_mode_from_proto(number: int, field: str = "policy_mode") -> PolicyMode:
    """The policy mode of a ``homer.v1.Mode`` number; ``ValueError`` naming ``field`` for
    ``MODE_UNSPECIFIED`` (the field was not set) or a number this version does not know."""
    if number == policy_pb2.MODE_UNSPECIFIED:
        raise ValueError(
            f"{field} is required: {' or '.join(policy_pb2.Mode.Name(n) for n in _POLICY_MODE_FROM_PROTO)} "
            f"(got MODE_UNSPECIFIED; a peer older than homer-client 0.2.0 sends the mode as the string field 'mode', "
            f"which is no longer read)"
        )
    if number not in _POLICY_MODE_FROM_PROTO:
        raise ValueError(f"{field}: unknown homer.v1.Mode value {number}")
    return _POLICY_MODE_FROM_PROTO[number]


def control_mode_to_proto(mode: ControlMode | str) -> int:
    """The ``homer.v1.ControlMode`` number of a control mode (or of its name)."""
    return _CONTROL_MODE_TO_PROTO[ControlMode.parse(mode)]


def control_mode_from_proto(number: int, field: str = "control_mode") -> ControlMode:
    """The control mode of a ``homer.v1.ControlMode`` number; ``ValueError`` naming ``field`` for
    ``CONTROL_MODE_UNSPECIFIED`` (the field was not set) or an unknown number."""
    if number == wbc_pb2.CONTROL_MODE_UNSPECIFIED:
        raise ValueError(
            f"{field} is required: {' or '.join(wbc_pb2.ControlMode.Name(n) for n in _CONTROL_MODE_FROM_PROTO)} "
            f"(got CONTROL_MODE_UNSPECIFIED; a peer older than homer-client 0.2.0 sends the mode as the string field "
            f"'mode', which is no longer read)"
        )
    if number not in _CONTROL_MODE_FROM_PROTO:
        raise ValueError(f"{field}: unknown homer.v1.ControlMode value {number}")
    return _CONTROL_MODE_FROM_PROTO[number]


def control_form_to_proto(form: ControlForm | str) -> int:
    """The ``homer.v1.ControlForm`` number of a policy's control form (or of its name)."""
    return _CONTROL_FORM_TO_PROTO[ControlForm.parse(form)]


def control_form_from_proto(number: int, field: str = "control") -> ControlForm:
    """The control form of a ``homer.v1.ControlForm`` number: ``CONTROL_FORM_UNSPECIFIED`` (a server
    older than homer-client 0.3.0, which serves whole-body policies only) reads as whole-body; an
    unknown number is a ``ValueError`` naming ``field``."""
    if number == policy_pb2.CONTROL_FORM_UNSPECIFIED:
        return ControlForm.WHOLE_BODY
    if number not in _CONTROL_FORM_FROM_PROTO:
        raise ValueError(f"{field}: unknown homer.v1.ControlForm value {number}")
    return _CONTROL_FORM_FROM_PROTO[number]
