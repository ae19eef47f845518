"""homer_client.wire: round trips of every dtype, shape, image format and mode, and every rejection."""

from __future__ import annotations

import io
import math
import subprocess
import sys

import numpy as np
import pytest
from homer_client import wire
from homer_client.geometry import pose_to_matrix, quat_from_rotvec
from homer_client.v1 import common_pb2, policy_pb2, wbc_pb2
from homer_client.vocabulary import ControlMode, PolicyMode

RNG = np.random.default_rng(0)
SHAPES = [(), (0,), (1,), (7,), (3, 4), (2, 0, 5), (2, 3, 4, 5)]


def _random_array(dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    kind = np.dtype(dtype).kind
    if kind == "b":
        return RNG.integers(0, 2, size=shape).astype(bool)
    if kind in "iu":
        info = np.iinfo(dtype)
        return RNG.integers(info.min, info.max, size=shape, dtype=dtype, endpoint=True)
    if kind == "c":
        return (RNG.standard_normal(shape) + 1j * RNG.standard_normal(shape)).astype(dtype)
    return RNG.standard_normal(shape).astype(dtype)


@pytest.mark.parametrize("dtype", sorted(wire.TENSOR_DTYPES))
@pytest.mark.parametrize("shape", SHAPES)
def test_tensor_round_trip(dtype: str, shape: tuple[int, ...]) -> None:
    array = _random_array(dtype, shape)
    tensor = wire.numpy_to_tensor(array)
    assert tensor.dtype == dtype
    assert tuple(tensor.shape) == shape
    assert len(tensor.data) == array.size * array.dtype.itemsize
    # survives serialisation, and comes back equal, writable and native-endian
    back = wire.tensor_to_numpy(common_pb2.Tensor.FromString(tensor.SerializeToString()))
    assert back.dtype == array.dtype and back.shape == shape
    np.testing.assert_array_equal(back, array)
    assert back.flags.writeable and back.dtype.isnative


def test_tensor_bytes_are_little_endian_row_major() -> None:
    tensor = wire.numpy_to_tensor(np.array([[1, 2], [3, 4]], dtype=np.int32))
    assert tensor.data == b"\x01\x00\x00\x00\x02\x00\x00\x00\x03\x00\x00\x00\x04\x00\x00\x00"


def test_tensor_from_big_endian_and_non_contiguous_arrays() -> None:
    big = np.arange(6, dtype=">f8").reshape(2, 3)
    np.testing.assert_array_equal(wire.tensor_to_numpy(wire.numpy_to_tensor(big)), big)
    transposed = np.arange(12, dtype=np.float32).reshape(3, 4).T
    np.testing.assert_array_equal(wire.tensor_to_numpy(wire.numpy_to_tensor(transposed)), transposed)
    sliced = np.arange(20, dtype=np.int64)[::3]
    np.testing.assert_array_equal(wire.tensor_to_numpy(wire.numpy_to_tensor(sliced)), sliced)


@pytest.mark.parametrize(
    "array, words",
    [
        (np.array([object(), 1], dtype=object), "dtype object"),
        (np.array(["a", "bc"]), "dtype <U2"),
        (np.array([b"a"]), "dtype |S1"),
        (np.array(["2020-01-01"], dtype="datetime64[D]"), "datetime64"),
        (np.zeros(2, dtype=[("x", "f4"), ("y", "i4")]), "cannot travel"),
        ([1, "two"], "cannot travel"),
    ],
)
def test_numpy_to_tensor_refuses_non_numeric(array: object, words: str) -> None:
    with pytest.raises(ValueError, match="cannot travel in a Tensor") as info:
        wire.numpy_to_tensor(array, field="x")
    assert words in str(info.value) and str(info.value).startswith("x:")


@pytest.mark.parametrize(
    "tensor, words",
    [
        (common_pb2.Tensor(dtype="object", shape=[1], data=b"\0" * 8), "dtype: expected one of"),
        (common_pb2.Tensor(dtype="float128", shape=[1], data=b"\0" * 16), "got 'float128'"),
        (common_pb2.Tensor(dtype="", shape=[1], data=b"\0"), "got ''"),
        (common_pb2.Tensor(dtype="<f4", shape=[1], data=b"\0" * 4), "got '<f4'"),
        (common_pb2.Tensor(dtype="float32", shape=[2, -1], data=b""), "dimensions must be >= 0, got [2, -1]"),
        (common_pb2.Tensor(dtype="float32", shape=[2, 3], data=b"\0" * 23), "needs 24 bytes, got 23"),
        (common_pb2.Tensor(dtype="float64", shape=[2], data=b"\0" * 24), "needs 16 bytes, got 24"),
        (common_pb2.Tensor(dtype="uint8", shape=[], data=b""), "needs 1 bytes, got 0"),
    ],
)
def test_tensor_to_numpy_refuses(tensor: common_pb2.Tensor, words: str) -> None:
    with pytest.raises(ValueError) as info:
        wire.tensor_to_numpy(tensor, field="frames[0].depth")
    message = str(info.value)
    assert words in message and message.startswith("frames[0].depth")


# --------------------------------------------------------------------------- images


def _test_image(height: int = 24, width: int = 32) -> np.ndarray:
    ys, xs = np.mgrid[0:height, 0:width]
    return np.stack([xs * 7 % 256, ys * 11 % 256, (xs + ys) * 3 % 256], axis=-1).astype(np.uint8)


@pytest.mark.parametrize("fmt", ["png", "raw"])
def test_lossless_image_round_trip(fmt: str) -> None:
    rgb = _test_image()
    image = wire.numpy_to_image(rgb, fmt)
    assert (image.format, image.width, image.height) == (fmt, 32, 24)
    back = wire.image_to_numpy(common_pb2.Image.FromString(image.SerializeToString()))
    assert back.dtype == np.uint8 and back.flags.writeable
    np.testing.assert_array_equal(back, rgb)


def test_jpeg_round_trip_is_close() -> None:
    rgb = np.full((40, 48, 3), (200, 30, 90), dtype=np.uint8)
    image = wire.numpy_to_image(rgb, "jpeg", jpeg_quality=95)
    back = wire.image_to_numpy(image)
    assert back.shape == rgb.shape
    assert np.abs(back.astype(int) - rgb).max() <= 8


def test_png_grayscale_and_rgba_come_back_as_rgb() -> None:
    from PIL import Image as PILImage

    for mode, shape in (("L", (5, 6)), ("RGBA", (5, 6, 4))):
        buffer = io.BytesIO()
        PILImage.fromarray(np.full(shape, 100, dtype=np.uint8), mode=mode).save(buffer, format="PNG")
        back = wire.image_to_numpy(common_pb2.Image(format="png", width=6, height=5, data=buffer.getvalue()))
        assert back.shape == (5, 6, 3) and np.all(back == 100)


@pytest.mark.parametrize(
    "image, words",
    [
        (common_pb2.Image(format="bmp", width=1, height=1, data=b"\0" * 3), "format: expected one of"),
        (common_pb2.Image(format="raw", width=0, height=1, data=b""), "width=0 height=1"),
        (common_pb2.Image(format="raw", width=2, height=-1, data=b""), "must be positive"),
        (common_pb2.Image(format="raw", width=2, height=2, data=b"\0" * 11), "needs 12 bytes, got 11"),
        (common_pb2.Image(format="png", width=2, height=2, data=b"not a png"), "cannot decode as png"),
        (common_pb2.Image(format="png", width=5000, height=4000, data=b"\x89PNG"), "more than the 16777216 pixels"),
    ],
)
def test_image_to_numpy_refuses(image: common_pb2.Image, words: str) -> None:
    with pytest.raises(ValueError, match="^rgb") as info:
        wire.image_to_numpy(image, field="rgb")
    assert words in str(info.value)


def test_image_header_must_match_data() -> None:
    png = wire.numpy_to_image(_test_image(24, 32), "png")
    wrong_size = common_pb2.Image(format="png", width=31, height=24, data=png.data)
    with pytest.raises(ValueError, match=r"header says 24x31 .* encoded image is 24x32"):
        wire.image_to_numpy(wrong_size)
    labelled_jpeg = common_pb2.Image(format="jpeg", width=32, height=24, data=png.data)
    with pytest.raises(ValueError, match="format says 'jpeg' but the data is 'png'"):
        wire.image_to_numpy(labelled_jpeg)


@pytest.mark.parametrize(
    "array, kwargs, words",
    [
        (np.zeros((4, 4, 3), dtype=np.float32), {}, "expected a uint8 array, got dtype float32"),
        (np.zeros((4, 4), dtype=np.uint8), {}, "got (4, 4)"),
        (np.zeros((4, 4, 4), dtype=np.uint8), {}, "got (4, 4, 4)"),
        (np.zeros((0, 4, 3), dtype=np.uint8), {}, "height, width > 0"),
        (np.zeros((4, 4, 3), dtype=np.uint8), {"format": "gif"}, "format must be one of"),
        (np.zeros((4, 4, 3), dtype=np.uint8), {"format": "jpeg", "jpeg_quality": 0}, "jpeg_quality"),
    ],
)
def test_numpy_to_image_refuses(array: np.ndarray, kwargs: dict, words: str) -> None:
    with pytest.raises(ValueError) as info:
        wire.numpy_to_image(array, **kwargs)
    assert words in str(info.value)


# --------------------------------------------------------------------------- poses


def test_pose_round_trip_normalises() -> None:
    quaternion = quat_from_rotvec([0.3, -0.2, 1.1])
    pose = wire.pose_to_proto([1.0, -2.0, 0.5], 3.0 * quaternion)
    assert math.isclose(np.linalg.norm(pose.quaternion), 1.0)
    position, back = wire.pose_from_proto(common_pb2.Pose.FromString(pose.SerializeToString()))
    np.testing.assert_allclose(position, [1.0, -2.0, 0.5])
    np.testing.assert_allclose(back, quaternion, atol=1e-12)
    # an unnormalised quaternion straight off the wire is normalised as well
    position, back = wire.pose_from_proto(common_pb2.Pose(position=[0, 0, 0], quaternion=[0, 0, 0, 2]))
    np.testing.assert_allclose(back, [0, 0, 0, 1])
    # huge and tiny (but normalisable) values keep their direction
    _, back = wire.pose_from_proto(common_pb2.Pose(position=[0, 0, 0], quaternion=[1e300, 1e300, 0, 0]))
    np.testing.assert_allclose(back, [math.sqrt(0.5), math.sqrt(0.5), 0, 0])
    _, back = wire.pose_from_proto(common_pb2.Pose(position=[0, 0, 0], quaternion=[0, 3e-8, 4e-8, 0]))
    np.testing.assert_allclose(back, [0, 0.6, 0.8, 0])


@pytest.mark.parametrize(
    "position, quaternion, words",
    [
        ([0, 0], [1, 0, 0, 0], "target.position: expected 3 values, got 2"),
        ([0, 0, 0, 0], [1, 0, 0, 0], "target.position: expected 3 values, got 4"),
        ([0, math.nan, 0], [1, 0, 0, 0], "target.position[1] must be finite, got nan"),
        ([0, 0, math.inf], [1, 0, 0, 0], "target.position[2] must be finite, got inf"),
        ([0, 0, 0], [1, 0, 0], "target.quaternion: expected 4 values, got 3"),
        ([0, 0, 0], [], "target.quaternion: expected 4 values, got 0"),
        ([0, 0, 0], [1, 0, 0, -math.inf], "target.quaternion[3] must be finite, got -inf"),
        ([0, 0, 0], [math.nan, 0, 0, 0], "target.quaternion[0] must be finite, got nan"),
        ([0, 0, 0], [0, 0, 0, 0], "to be normalised, got norm 0 for [0.0, 0.0, 0.0, 0.0]"),
        ([0, 0, 0], [1e-12, 0, 0, 0], "got norm 1e-12"),
    ],
)
def test_pose_rejections(position: list, quaternion: list, words: str) -> None:
    message = common_pb2.Pose(position=position, quaternion=quaternion)
    with pytest.raises(ValueError) as info:
        wire.pose_from_proto(message, field="target")
    assert words in str(info.value)
    with pytest.raises(ValueError):
        wire.pose_to_proto(position, quaternion, field="target")


def test_pose_to_proto_refuses_non_numbers() -> None:
    with pytest.raises(ValueError, match="pose.position: expected 3 numbers"):
        wire.pose_to_proto(["a", "b", "c"], [1, 0, 0, 0])


# --------------------------------------------------------------------------- camera frames


def _camera_arrays() -> dict:
    rgb = _test_image(24, 32)
    depth = RNG.uniform(0.3, 3.0, size=(24, 32)).astype(np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan  # missing depth travels as is
    intrinsics = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    world_from_camera = pose_to_matrix([0.2, 0.1, 0.8], quat_from_rotvec([0.1, 2.0, -0.3]))
    return {"rgb": rgb, "depth": depth, "intrinsics": intrinsics, "world_from_camera": world_from_camera}


@pytest.mark.parametrize("fmt", ["png", "raw"])
def test_camera_frame_round_trip(fmt: str) -> None:
    arrays = _camera_arrays()
    frame = wire.camera_frame_from_arrays("wrist", image_format=fmt, **arrays)
    back = wire.camera_frame_to_dict(common_pb2.CameraFrame.FromString(frame.SerializeToString()))
    assert back["name"] == "wrist"
    np.testing.assert_array_equal(back["rgb"], arrays["rgb"])
    assert back["depth"].dtype == np.float32
    np.testing.assert_array_equal(back["depth"], arrays["depth"])
    np.testing.assert_array_equal(back["intrinsics"], arrays["intrinsics"])
    np.testing.assert_allclose(back["world_from_camera"], arrays["world_from_camera"])


def test_camera_frame_rgb_only() -> None:
    frame = wire.camera_frame_from_arrays("base1", _test_image())
    back = wire.camera_frame_to_dict(frame)
    assert back["depth"] is None and back["intrinsics"] is None and back["world_from_camera"] is None


def test_camera_frame_depth_float64_travels_as_float32() -> None:
    arrays = _camera_arrays()
    frame = wire.camera_frame_from_arrays("base1", arrays["rgb"], depth=arrays["depth"].astype(np.float64))
    assert frame.depth.dtype == "float32"


@pytest.mark.parametrize(
    "change, words",
    [
        ({"depth": np.zeros((24, 31), np.float32)}, "frame.depth: expected the rgb image's height x width (24, 32)"),
        ({"depth": np.zeros((24, 32), np.uint16)}, "frame.depth: expected float32 metres, got dtype uint16"),
        ({"intrinsics": np.eye(4)}, "frame.intrinsics: expected a 3x3 pinhole matrix K, got shape (4, 4)"),
        ({"intrinsics": np.diag([0.0, 1.0, 1.0])}, "focal lengths"),
        ({"intrinsics": np.full((3, 3), np.nan)}, "frame.intrinsics: must be finite"),
        ({"world_from_camera": np.eye(3)}, "frame.world_from_camera: expected a 4x4 transform"),
        ({"world_from_camera": np.diag([1.0, 1.0, 1.0, 2.0])}, "last row must be [0, 0, 0, 1]"),
        ({"world_from_camera": np.diag([2.0, 1.0, 1.0, 1.0])}, "not a rotation matrix"),
        ({"world_from_camera": np.diag([-1.0, 1.0, 1.0, 1.0])}, "not a rotation matrix"),
    ],
)
def test_camera_frame_rejections(change: dict, words: str) -> None:
    arrays = _camera_arrays() | change
    with pytest.raises(ValueError) as info:
        wire.camera_frame_from_arrays("wrist", **arrays)
    assert words in str(info.value)
    # the same mistake arriving on the wire is refused by camera_frame_to_dict
    frame = wire.camera_frame_from_arrays("wrist", **_camera_arrays())
    field = next(name for name in change)
    getattr(frame, field).CopyFrom(wire.numpy_to_tensor(change[field]))
    with pytest.raises(ValueError) as info:
        wire.camera_frame_to_dict(frame)
    assert words in str(info.value)


def test_camera_frame_needs_name_and_rgb() -> None:
    with pytest.raises(ValueError, match="frame.name: must not be empty"):
        wire.camera_frame_from_arrays("", _test_image())
    with pytest.raises(ValueError, match="frame.rgb: missing"):
        wire.camera_frame_to_dict(common_pb2.CameraFrame(name="wrist"))
    with pytest.raises(ValueError, match="frame.name: must not be empty"):
        wire.camera_frame_to_dict(common_pb2.CameraFrame(rgb=wire.numpy_to_image(_test_image())))


# --------------------------------------------------------------------------- robot-side import weight


def test_robot_side_modules_stay_light() -> None:
    """The robot imports these; they must not pull in torch, mujoco or transformers."""
    code = (
        "import sys, homer_client.wbc, homer_client.keypoints, homer_client.wire, homer_client.channel\n"
        "heavy = sorted(m for m in ('torch', 'mujoco', 'transformers', 'mink') if m in sys.modules)\n"
        "print(','.join(heavy))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "", f"robot-side imports pulled in {result.stdout.strip()}"


def test_a_small_file_claiming_a_huge_image_is_refused_before_decoding() -> None:
    """A blank 6000 x 5000 PNG compresses to a few tens of kB; its RGB pixels would take 90 MB."""
    from PIL import Image as PILImage

    buffer = io.BytesIO()
    PILImage.new("L", (6000, 5000)).save(buffer, format="png")
    assert len(buffer.getvalue()) < 2_000_000
    small_header = common_pb2.Image(format="png", width=32, height=24, data=buffer.getvalue())
    with pytest.raises(ValueError, match="header says 24x32 .* encoded image is 5000x6000"):
        wire.image_to_numpy(small_header)
    honest_header = common_pb2.Image(format="png", width=6000, height=5000, data=buffer.getvalue())
    with pytest.raises(ValueError, match="more than the"):
        wire.image_to_numpy(honest_header)


# --------------------------------------------------------------------------- modes


def test_modes_map_to_their_enum_values_and_back() -> None:
    assert [wire.policy_mode_to_proto(mode) for mode in PolicyMode] == [
        policy_pb2.MODE_KEYPOSE,
        policy_pb2.MODE_DENSE,
        policy_pb2.MODE_TERMINATE,
        policy_pb2.MODE_BASE_KEYPOSE,
    ]
    for mode in PolicyMode:
        assert wire.policy_mode_from_proto(wire.policy_mode_to_proto(mode.value)) is mode
        # the enum's numbers follow the labels the models' mode heads use, one apart
        assert wire.policy_mode_to_proto(mode) == mode.label + 1
    for mode in ControlMode:
        assert wire.control_mode_from_proto(wire.control_mode_to_proto(mode.value)) is mode
    assert wire.control_mode_to_proto("arm_only") == wbc_pb2.CONTROL_MODE_ARM_ONLY
    with pytest.raises(ValueError, match="unknown mode 'teleport'"):
        wire.policy_mode_to_proto("teleport")
    with pytest.raises(ValueError, match="must be one of"):
        wire.control_mode_to_proto("legs_only")


def test_a_missing_or_unknown_mode_is_refused_naming_the_field() -> None:
    with pytest.raises(ValueError, match="^policy_mode is required: MODE_KEYPOSE or MODE_DENSE or MODE_TERMINATE"):
        wire.policy_mode_from_proto(policy_pb2.MODE_UNSPECIFIED)
    with pytest.raises(ValueError, match="^chunk\\[2\\].next_policy_mode: unknown homer.v1.Mode value 9"):
        wire.policy_mode_from_proto(9, "chunk[2].next_policy_mode")
    with pytest.raises(ValueError, match="^control_mode is required: CONTROL_MODE_WHOLE_BODY or CONTROL_MODE_ARM_ONLY"):
        wire.control_mode_from_proto(wbc_pb2.CONTROL_MODE_UNSPECIFIED)
    with pytest.raises(ValueError, match="^control_mode: unknown homer.v1.ControlMode value 3"):
        wire.control_mode_from_proto(3)


def test_an_old_peers_string_mode_reads_as_unspecified_never_as_a_mode() -> None:
    """Before the enums, field 3 of ActRequest and SolveRequest was the mode as a string; it is
    reserved now, so such a request parses with the enum unset (and is refused), whatever it said."""
    for old_mode in (b"dense", b"keypose", b"terminate"):
        old_act = b"\x0a\x01s" + b"\x1a" + bytes([len(old_mode)]) + old_mode  # session_id = "s", field 3 = mode
        request = policy_pb2.ActRequest.FromString(old_act)
        assert request.session_id == "s" and request.policy_mode == policy_pb2.MODE_UNSPECIFIED
        with pytest.raises(ValueError, match="policy_mode is required"):
            wire.policy_mode_from_proto(request.policy_mode)
    old_solve = b"\x1a\x08arm_only"  # field 3 = "arm_only"
    assert wbc_pb2.SolveRequest.FromString(old_solve).control_mode == wbc_pb2.CONTROL_MODE_UNSPECIFIED
    fields = set(policy_pb2.DESCRIPTOR.message_types_by_name["ActRequest"].fields_by_name)
    assert "mode" not in fields and "policy_mode" in fields
