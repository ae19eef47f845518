"""Back-projection and the color / oracle / molmo backends, on synthetic cameras, procedural
photos, real renders of the project's MuJoCo scenes and the MolMo stand-in model."""

from __future__ import annotations

import io
import os
import pathlib

import numpy as np
import pytest
from homer_client.geometry import invert_transform, pose_to_matrix, quat_from_rotvec, transform_points

from homer_keypoints.backends import BackendOptions, BackendRegistry, BackendUnavailableError, Frame
from homer_keypoints.backproject import (
    NoValidDepthError,
    backproject_pixel,
    check_intrinsics,
    pixels_to_world,
)
from homer_keypoints.locate import locate
from homer_keypoints.parsing import parse_answer

os.environ.setdefault("MUJOCO_GL", "egl")
STUB_DIR = pathlib.Path(__file__).resolve().parent / "fixtures" / "molmo_stub"
H, W = 96, 128
K = np.array([[100.0, 0.0, (W - 1) / 2], [0.0, 100.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
WORLD_FROM_CAMERA = pose_to_matrix([0.3, -0.2, 1.1], quat_from_rotvec([2.2, 0.1, -0.4]))


def _plane(depth_m: float = 1.5) -> np.ndarray:
    return np.full((H, W), depth_m, dtype=np.float32)


# --------------------------------------------------------------------------- back-projection


def test_plane_at_known_depth_lands_where_the_pinhole_model_says() -> None:
    depth = 1.5
    for u, v in [(0.0, 0.0), (63.5, 47.5), (100.0, 20.0), (127.0, 95.0)]:
        result = backproject_pixel(u, v, _plane(depth), K, WORLD_FROM_CAMERA)
        expected_camera = np.array([(u - K[0, 2]) * depth / K[0, 0], (v - K[1, 2]) * depth / K[1, 1], depth])
        np.testing.assert_allclose(result.point_world, transform_points(WORLD_FROM_CAMERA, expected_camera[None])[0])
        # and back: the world point projects to the pixel it came from
        camera = transform_points(invert_transform(WORLD_FROM_CAMERA), result.point_world[None])[0]
        np.testing.assert_allclose(K @ (camera / camera[2]), [u, v, 1.0], atol=1e-9)
        assert result.depth_m == pytest.approx(depth)


def test_nearest_pixel_depth_not_a_blend() -> None:
    depth = _plane(2.0)
    depth[:, 64:] = 1.0  # a step edge between columns 63 and 64
    assert backproject_pixel(63.4, 10, depth, K, np.eye(4)).depth_m == pytest.approx(2.0)
    assert backproject_pixel(63.6, 10, depth, K, np.eye(4)).depth_m == pytest.approx(1.0)


def test_missing_depth_uses_the_nearest_valid_pixel_in_the_window() -> None:
    depth = _plane(1.5)
    depth[40:45, 60:65] = 0.0  # a 5x5 hole centred on (62, 42)
    depth[42, 62] = np.nan
    depth[44, 65] = 1.2  # distance sqrt(2^2+3^2) from the centre
    depth[42, 59] = 1.4  # distance 3: the nearest valid pixel
    result = backproject_pixel(62.0, 42.0, depth, K, np.eye(4))
    assert result.depth_pixel == (42, 59) and result.depth_m == pytest.approx(1.4)
    # the point stays on the ray through the requested pixel
    np.testing.assert_allclose(result.point_world, pixels_to_world([62.0], [42.0], [1.4], K, np.eye(4))[0])
    # ties in distance go to the nearer surface
    depth = _plane(np.inf)
    depth[10, 12], depth[10, 8] = 3.0, 2.0
    assert backproject_pixel(10.0, 10.0, depth, K, np.eye(4)).depth_m == pytest.approx(2.0)


@pytest.mark.parametrize("bad", [0.0, np.nan, np.inf, -1.0, 25.0])
def test_no_valid_depth_in_the_window_is_an_explicit_error(bad: float) -> None:
    depth = _plane(1.5)
    depth[37:44, 57:64] = bad  # exactly the 7x7 window around (60, 40)
    with pytest.raises(
        NoValidDepthError, match=r"no valid depth within 7x7 px of \(u=60.0, v=40.0\) in camera 'base2'"
    ):
        backproject_pixel(60.0, 40.0, depth, K, np.eye(4), camera="base2")
    # one valid pixel at the window's corner is enough
    depth[37, 57] = 1.5
    assert backproject_pixel(60.0, 40.0, depth, K, np.eye(4)).depth_pixel == (37, 57)


def test_pixel_outside_the_image_and_bad_intrinsics_are_refused() -> None:
    with pytest.raises(ValueError, match="outside"):
        backproject_pixel(W + 3.0, 10.0, _plane(), K, np.eye(4))
    with pytest.raises(ValueError, match="bottom row"):
        check_intrinsics([[100, 0, 50], [0, 100, 50], [0, 1, 1]])
    with pytest.raises(ValueError, match="upper triangular"):
        check_intrinsics([[100, 0, 50], [3, 100, 50], [0, 0, 1]])


# --------------------------------------------------------------------------- color backend


def _color_backend():
    return BackendRegistry(["color"]).get("color")


def _shade(mask: np.ndarray, rgb: tuple[int, int, int], image: np.ndarray, gradient: np.ndarray) -> None:
    image[mask] = np.clip(np.array(rgb)[None, :] * gradient[mask][:, None], 0, 255)


def _sim_like_scene() -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A grey floor with the cube_distractor objects: green cube, blue and magenta discs, small red cube."""
    rows, columns = np.mgrid[0:H, 0:W]
    image = np.full((H, W, 3), 150, np.uint8)
    image[..., 2] = 160
    gradient = 0.55 + 0.45 * columns / W  # a light from the right: shading across each object
    masks = {
        "green_cube": (abs(rows - 30) <= 7) & (abs(columns - 30) <= 7),
        "blue_cylinder": ((rows - 60) / 5.0) ** 2 + ((columns - 40) / 9.0) ** 2 <= 1,
        "magenta_cylinder": ((rows - 60) / 5.0) ** 2 + ((columns - 95) / 9.0) ** 2 <= 1,
        "small_red_cube": (abs(rows - 25) <= 3) & (abs(columns - 90) <= 3),
    }
    colours = {
        "green_cube": (25, 190, 38),
        "blue_cylinder": (25, 64, 230),
        "magenta_cylinder": (217, 25, 204),
        "small_red_cube": (217, 25, 25),
    }
    for name, mask in masks.items():
        _shade(mask, colours[name], image, gradient)
    return image, masks


def _photo_like_scene(seed: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Textured wooden-ish table, vignetting, a shaded red ball, a blue box, a green can, a
    yellow block; sensor noise; then a JPEG round trip at quality 60."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    h, w = 240, 320
    rows, columns = np.mgrid[0:h, 0:w]
    grain = np.sin(columns / 7.0 + 3 * np.sin(rows / 23.0)) * 0.5 + 0.5
    base = np.stack([150 + 40 * grain, 120 + 30 * grain, 95 + 20 * grain], axis=-1)  # low-saturation wood
    vignette = 1.0 - 0.35 * (((rows - h / 2) / h) ** 2 + ((columns - w / 2) / w) ** 2) * 4
    image = base * vignette[..., None]
    masks = {
        "red ball": ((rows - 80) ** 2 + (columns - 70) ** 2) <= 28**2,
        "blue box": (abs(rows - 170) <= 30) & (abs(columns - 120) <= 40),
        "green can": (abs(rows - 90) <= 45) & (abs(columns - 230) <= 20),
        "yellow block": (abs(rows - 200) <= 15) & (abs(columns - 270) <= 25),
    }
    colours = {
        "red ball": (200, 30, 35),
        "blue box": (40, 70, 190),
        "green can": (40, 150, 60),
        "yellow block": (225, 200, 40),
    }
    for name, mask in masks.items():
        if name == "red ball":  # spherical shading with a specular highlight
            r2 = ((rows - 80) ** 2 + (columns - 70) ** 2) / 28.0**2
            light = np.clip(0.35 + 0.75 * np.sqrt(np.clip(1 - r2, 0, 1)), 0, 1.1)
        else:
            light = 0.5 + 0.5 * (columns - columns[mask].min()) / max(np.ptp(columns[mask]), 1)
        image[mask] = np.array(colours[name])[None, :] * light[mask][:, None]
    highlight = ((rows - 70) ** 2 + (columns - 60) ** 2) <= 4**2
    image[highlight] = 250
    image = np.clip(image + rng.normal(0, 6, image.shape), 0, 255).astype(np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=60)
    return np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB")), masks


def _pointed_pixel(backend, prompt: str, frame: Frame) -> tuple[int, int] | None:
    result = locate(backend, prompt, [frame])
    if not result.points:
        return None
    return int(round(result.points[0].v)), int(round(result.points[0].u))


def test_color_backend_on_a_sim_like_scene() -> None:
    image, masks = _sim_like_scene()
    frame = Frame("base1", image)
    backend = _color_backend()
    for prompt, target in [
        ("green cube", "green_cube"),
        ("point to the blue cylinder", "blue_cylinder"),
        ("the magenta cylinder", "magenta_cylinder"),
        ("pink can", "magenta_cylinder"),
        ("red cube", "small_red_cube"),
    ]:
        pixel = _pointed_pixel(backend, prompt, frame)
        assert pixel is not None and masks[target][pixel], (prompt, pixel)
    assert _pointed_pixel(backend, "yellow cube", frame) is None


def test_color_backend_on_a_photo_like_image() -> None:
    image, masks = _photo_like_scene()
    frame = Frame("photo", image)
    backend = _color_backend()
    for prompt, target in [
        ("red ball", "red ball"),
        ("blue box", "blue box"),
        ("green can", "green can"),
        ("yellow block", "yellow block"),
    ]:
        pixel = _pointed_pixel(backend, prompt, frame)
        assert pixel is not None and masks[target][pixel], (prompt, pixel)
    assert _pointed_pixel(backend, "magenta cup", frame) is None  # nothing magenta on the table


def test_color_backend_unknown_colour_explains() -> None:
    result = locate(_color_backend(), "the shiny thing", [Frame("base1", _sim_like_scene()[0])])
    assert result.points == ()
    assert "names no colour" in result.raw_answer and "red" in result.raw_answer


def test_shape_words_break_ties_between_blobs_of_one_colour() -> None:
    rows, columns = np.mgrid[0:H, 0:W]
    image = np.full((H, W, 3), 140, np.uint8)
    square = (abs(rows - 30) <= 4) & (abs(columns - 30) <= 4)  # 9x9 = 81 px, aspect 1
    disc = (abs(rows - 70) <= 2) & (abs(columns - 80) <= 9)  # 5x19 = 95 px, aspect 0.26 (a flat cylinder)
    image[square | disc] = (210, 30, 30)
    frame = Frame("base1", image)
    backend = _color_backend()
    assert square[_pointed_pixel(backend, "red cube", frame)]
    assert disc[_pointed_pixel(backend, "red cylinder", frame)]
    assert disc[_pointed_pixel(backend, "red", frame)]  # no shape word: the largest blob


def test_every_frame_answers_and_the_best_ranks_first() -> None:
    image, masks = _sim_like_scene()
    small = np.full_like(image, 150)
    small[5:8, 5:8] = (25, 190, 38)  # a far, tiny green patch in the second camera
    result = locate(_color_backend(), "green cube", [Frame("base2", small), Frame("base1", image)])
    assert [p.camera for p in result.points] == ["base1", "base2"]
    assert result.raw_answer.splitlines()[0].startswith("[base1] <point")


# --------------------------------------------------------------------------- oracle backend


def test_oracle_points_at_the_named_segment_nearest_its_3d_centroid() -> None:
    image, masks = _sim_like_scene()
    segmentation = np.zeros((H, W), np.int32)
    names = {0: "background", 1: "green_cube", 2: "blue_cylinder", 3: "magenta_cylinder", 4: "small_red_cube"}
    for segment_id, name in names.items():
        if segment_id:
            segmentation[masks[name]] = segment_id
    frame = Frame("base1", image, _plane(1.0), K, WORLD_FROM_CAMERA, segmentation)
    backend = BackendRegistry(["oracle"]).get("oracle")
    result = locate(backend, "point to the small red cube", [frame], names)
    (point,) = result.points
    assert masks["small_red_cube"][int(point.v), int(point.u)]
    assert point.u == pytest.approx(90.0, abs=0.1) and point.v == pytest.approx(25.0, abs=0.1)  # the centre
    assert "small_red_cube" in result.raw_answer
    assert locate(backend, "blue can", [frame], names).points[0].camera == "base1"
    missing = locate(backend, "cabinet handle", [frame], names)
    assert missing.points == () and "matches no segment name" in missing.raw_answer
    with pytest.raises(ValueError, match="needs one int32"):
        locate(backend, "green cube", [Frame("base1", image)], names)


# --------------------------------------------------------------------------- real MuJoCo renders


def _sim_env():
    from homer.clients.sim.env import EnvConfig, HomerEnv

    return HomerEnv, EnvConfig


@pytest.mark.parametrize(
    ("task", "options", "prompt", "target_body"),
    [
        ("cube_distractor", {}, "green cube", "green_cube"),
        ("cube_specified", {"target": "red"}, "red cube", "red_cube"),
        ("cube_specified", {}, "green cube", "green_cube"),
    ],
)
def test_color_and_oracle_on_real_renders_land_on_the_target_cube(task, options, prompt, target_body) -> None:
    HomerEnv, EnvConfig = _sim_env()
    cameras = ("base1", "base2", "wrist")
    env = HomerEnv(task, EnvConfig(cameras=cameras, segmentation=True, point_cloud=False), **options)
    registry = BackendRegistry(["color", "oracle"])
    try:
        for seed in (0, 1):
            obs = env.reset(seed)
            centre = env.task.target_point_world(env.model, env.data)
            cube_from_world = invert_transform(
                pose_to_matrix(env.data.body(target_body).xpos, env.data.body(target_body).xquat)
            )
            half = env.model.geom(f"{target_body}_geom").size.copy()
            frames = [
                Frame(
                    c,
                    obs["rgb"][c],
                    obs["depth"][c],
                    obs["intrinsics"][c],
                    obs["world_from_camera"][c],
                    obs["segmentation"][c],
                )
                for c in cameras
            ]
            for name in ("color", "oracle"):
                result = locate(registry.get(name), prompt, frames, obs["segment_names"])
                assert len(result.points) >= 2, (name, seed, result.raw_answer)
                for point in result.points:
                    # A visible-surface point of the target cube: inside its box (+1 cm for depth
                    # quantisation) and no farther from its centre than a corner (3.5 cm for 4 cm).
                    local = transform_points(cube_from_world, point.point_world[None])[0]
                    assert np.all(np.abs(local) <= half + 0.01), (name, seed, point, local)
                    assert np.linalg.norm(point.point_world - centre) <= 0.035
    finally:
        env.close()


# --------------------------------------------------------------------------- molmo backend (stand-in)


def _stub_backend():
    pytest.importorskip("transformers", reason="the molmo extra is not installed (pip install -e '.[molmo]')")
    return BackendRegistry(["molmo"], BackendOptions(molmo_model=str(STUB_DIR), device="cpu")).get("molmo")


def test_molmo_stand_in_loads_through_transformers_remote_code() -> None:
    backend = _stub_backend()
    # the classes came from the fixture's files through auto_map, not from this test
    assert type(backend.model).__module__.startswith("transformers_modules.")
    assert type(backend.model).__name__ == "StubMolmoForCausalLM"
    assert type(backend.processor).__name__ == "StubMolmoProcessor"
    # its one weight was read from model.safetensors (the initial value is zeros)
    np.testing.assert_allclose(backend.model.color_weights.detach().numpy(), [1.0, -0.5, -0.5])


def test_molmo_stand_in_end_to_end_pixel_to_3d() -> None:
    backend = _stub_backend()
    image = np.full((H, W, 3), 90, np.uint8)
    image[60, 100] = (250, 10, 10)  # the reddest pixel
    frames = [Frame("base1", image, _plane(0.8), K, WORLD_FROM_CAMERA), Frame("wrist", image)]
    result = locate(backend, "red cube", frames)  # base camera only by default
    (point,) = result.points
    assert point.camera == "base1"
    assert result.raw_answer == ' <point x="78.5" y="63.0" alt="red cube">red cube</point>'
    assert (point.u, point.v) == pytest.approx((100.0, 60.0), abs=0.1)
    expected = pixels_to_world([100.0], [60.0], [0.8], K, WORLD_FROM_CAMERA)[0]
    np.testing.assert_allclose(point.point_world, expected, atol=0.002)
    nothing = locate(backend, "red cube", [Frame("base1", np.full((H, W, 3), 90, np.uint8))])
    assert nothing.points == () and nothing.raw_answer.strip() == "There are none."


def test_molmo_frame_selection_and_unavailability() -> None:
    from homer_keypoints.backends.molmo import select_frames

    frames = [Frame(n, np.zeros((4, 4, 3), np.uint8)) for n in ("wrist", "base1", "base2")]
    assert [f.name for f in select_frames(frames, "base")] == ["base1", "base2"]
    assert [f.name for f in select_frames(frames[:1], "base")] == ["wrist"]
    assert [f.name for f in select_frames(frames, "all")] == ["wrist", "base1", "base2"]
    with pytest.raises(ValueError, match="asks camera 'top'"):
        select_frames(frames, "top")
    pytest.importorskip("transformers")
    registry = BackendRegistry(["molmo"], BackendOptions(molmo_model="/nonexistent/Molmo-7B-D-0924", device="cpu"))
    for _ in range(2):  # the failure is remembered, and says how to fix it
        with pytest.raises(BackendUnavailableError, match="cannot load MolMo.*--model"):
            registry.get("molmo")
    import torch

    if not torch.cuda.is_available():
        gpu = BackendRegistry(["molmo"], BackendOptions(molmo_model=str(STUB_DIR), device="cuda"))
        with pytest.raises(BackendUnavailableError, match="no usable CUDA GPU"):
            gpu.get("molmo")


def test_registry_refuses_unknown_and_disabled_backends() -> None:
    with pytest.raises(ValueError, match="unknown backend"):
        BackendRegistry(["color", "sam"])
    with pytest.raises(ValueError, match="available: color"):
        BackendRegistry(["color"]).get("oracle")
    assert parse_answer(_color_backend().answer("red", [Frame("a", np.zeros((4, 4, 3), np.uint8))], {})[0].text) == []
