"""The robot-side distribution ``homer-client`` installs alone and talks to the real servers.

A fresh virtual environment (no system site packages) gets ``pip install packages/homer-client``
and nothing else; importing the clients there pulls in no torch, MuJoCo, transformers, mink,
scipy or zarr, and a script run by that environment's python calls Solve, Locate and
Reset + Act on servers the main environment started, and runs the package README's example.
The hand-written health-check messages are compared with grpc_health's generated ones, and the
dependency floors with the versions the generated code checks at import.
"""

from __future__ import annotations

import fnmatch
import json
import math
import os
import pathlib
import re
import shlex
import shutil
import socket
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from grpc_health.v1 import health_pb2
from homer.services.launcher import launch_services
from homer_client import health, wire
from homer_client.channel import TOKEN_ENV
from homer_client.vocabulary import POLICY_MODE_NAMES

from tests.tiny_policies import save_tiny_policies

REPO = pathlib.Path(__file__).resolve().parents[1]
CLIENT = REPO / "packages" / "homer-client"
GENERATED = CLIENT / "src" / "homer_client" / "v1"
TOKEN = "distribution-token"
# Modules the robot side must never load (the servers' and the simulator's dependencies).
HEAVY = ("torch", "mujoco", "transformers", "mink", "scipy", "zarr")
# Nor anything of the server side, grpcio-health-checking or (without the images extra) pillow.
NOT_INSTALLED = ("homer", "homer_policy", "homer_wbc", "homer_keypoints", "grpc_health", "PIL")
PIP_TIMEOUT_S = 600

# --------------------------------------------------------------------------- health messages

SERVICE_NAMES = ("", "homer.v1.WholeBodyController", "grpc.health.v1.Health", "dépôt", "x" * 300)


@pytest.mark.parametrize("service", SERVICE_NAMES, ids=["empty", "wbc", "health", "non-ascii", "long"])
def test_the_health_request_is_byte_for_byte_grpc_healths(service: str) -> None:
    ours = health.encode_request(service)
    assert ours == health_pb2.HealthCheckRequest(service=service).SerializeToString()
    assert health_pb2.HealthCheckRequest.FromString(ours).service == service


def test_the_health_status_names_are_grpc_healths() -> None:
    enum = health_pb2.HealthCheckResponse.ServingStatus
    assert {s.name: s.value for s in health.ServingStatus} == {name: enum.Value(name) for name in enum.keys()}


@pytest.mark.parametrize("status", [0, 1, 2, 3])
def test_the_health_reply_decoder_reads_grpc_healths_replies(status: int) -> None:
    data = health_pb2.HealthCheckResponse(status=status).SerializeToString()
    assert health.decode_response(data) == status
    # Fields a newer health.proto might add are skipped: varint, fixed64, length-delimited, fixed32.
    unknown = bytes([2 << 3 | 0, 0x96, 0x01]) + bytes([3 << 3 | 1]) + b"\0" * 8
    unknown += bytes([4 << 3 | 2, 3]) + b"abc" + bytes([5 << 3 | 5]) + b"\0" * 4
    assert health.decode_response(unknown + data + unknown) == status
    assert health.status_name(status) == health_pb2.HealthCheckResponse.ServingStatus.Name(status)


def test_the_health_reply_decoder_refuses_broken_messages() -> None:
    assert health.decode_response(b"") == health.ServingStatus.UNKNOWN  # proto3: the default is left out
    for broken in (b"\x08", b"\x08\x81", bytes([4 << 3 | 2, 5]) + b"ab", bytes([6 << 3 | 3])):
        with pytest.raises(ValueError, match="health reply"):
            health.decode_response(broken)
    assert health.status_name(7) == "status 7"


# --------------------------------------------------------------------------- dependencies


def _requirement(spec: str) -> tuple[str, str]:
    """``("grpcio", "1.86.0")`` of ``"grpcio>=1.86.0"``."""
    name, floor = re.fullmatch(r"([A-Za-z0-9_.-]+)>=([0-9.]+)", spec).groups()
    return name.lower(), floor


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in text.split("."))


def test_the_client_depends_on_numpy_grpcio_and_protobuf_with_pillow_an_extra() -> None:
    project = tomllib.loads((CLIENT / "pyproject.toml").read_text())["project"]
    assert {_requirement(spec)[0] for spec in project["dependencies"]} == {"numpy", "grpcio", "protobuf"}
    assert {
        extra: [_requirement(s)[0] for s in specs] for extra, specs in project["optional-dependencies"].items()
    } == {"images": ["pillow"]}
    assert (CLIENT / project["readme"]).is_file()


def test_the_dependency_floors_are_what_the_generated_code_checks() -> None:
    floors = dict(
        _requirement(spec) for spec in tomllib.loads((CLIENT / "pyproject.toml").read_text())["project"]["dependencies"]
    )
    grpc_versions = {
        re.search(r"GRPC_GENERATED_VERSION = '([0-9.]+)'", path.read_text()).group(1)
        for path in GENERATED.glob("*_pb2_grpc.py")
    }
    protobuf_versions = {
        ".".join(re.search(r"Domain\.PUBLIC,\s*(\d+),\s*(\d+),\s*(\d+),", path.read_text()).groups())
        for path in GENERATED.glob("*_pb2.py")
    }
    assert grpc_versions and protobuf_versions
    assert _version(floors["grpcio"]) == max(map(_version, grpc_versions))
    assert _version(floors["protobuf"]) == max(map(_version, protobuf_versions))


def test_a_png_without_pillow_names_the_images_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    png = wire.numpy_to_image(rgb, "png")
    monkeypatch.setitem(sys.modules, "PIL", None)  # import PIL now raises ImportError
    for encode in (lambda: wire.numpy_to_image(rgb, "png"), lambda: wire.numpy_to_image(rgb, "jpeg")):
        with pytest.raises(ImportError, match=re.escape("homer-client[images]")):
            encode()
    with pytest.raises(ImportError, match=re.escape("homer-client[images]")):
        wire.image_to_numpy(png)
    np.testing.assert_array_equal(wire.image_to_numpy(wire.numpy_to_image(rgb, "raw")), rgb)


# --------------------------------------------------------------------------- the docker images

DOCKERFILES = ("cpu.Dockerfile", "gpu.Dockerfile")


def _dockerignored(path: str, patterns: list[str]) -> bool:
    """Whether ``.dockerignore``'s ``patterns`` leave ``path`` (or a folder above it) out of the build context."""
    parts = path.split("/")
    prefixes = ["/".join(parts[: n + 1]) for n in range(len(parts))]
    return any(fnmatch.fnmatchcase(prefix, pattern) for prefix in prefixes for pattern in patterns)


@pytest.mark.parametrize("dockerfile", DOCKERFILES)
def test_the_images_install_the_clients_dependencies_and_the_client_from_packages(dockerfile: str, tmp_path) -> None:
    text = (REPO / "services" / "docker" / dockerfile).read_text().replace("\\\n", "")
    lines = text.splitlines()
    (index,) = [i for i, line in enumerate(lines) if line.startswith("RUN ") and "tomllib" in line]
    command = lines[index].removeprefix("RUN ").split(" > /tmp/requirements.txt")[0]
    assert command.startswith("python -c ")
    # The requirements step sees only what was copied before it, as in the image.
    for line in lines[:index]:
        if line.startswith("COPY "):
            source = line.split()[1]
            (tmp_path / source).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(REPO / source, tmp_path / source)
    listed = subprocess.run(
        ["sh", "-c", shlex.quote(sys.executable) + command.removeprefix("python")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    client = tomllib.loads((CLIENT / "pyproject.toml").read_text())["project"]["dependencies"]
    root = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert set(client) <= set(listed), f"{dockerfile} does not install homer-client's dependencies {client}"
    assert {d for d in root if not d.startswith("homer-client")} <= set(listed)
    assert not [d for d in listed if d.startswith("homer-client")], "homer-client is not on PyPI"
    assert "pip install --no-cache-dir --no-deps ./packages/homer-client ." in text
    assert "COPY packages ./packages" in text


def test_the_build_context_keeps_the_client_distribution() -> None:
    patterns = [
        line.strip().rstrip("/")
        for line in (REPO / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    needed = [
        path.relative_to(REPO).as_posix()
        for path in CLIENT.rglob("*")
        if path.is_file() and not {"build", "dist", "__pycache__"} & set(path.parts) and ".egg-info" not in str(path)
    ]
    assert "packages/homer-client/pyproject.toml" in needed and "packages/homer-client/README.md" in needed
    left_out = [path for path in needed if _dockerignored(path, patterns)]
    assert not left_out, f".dockerignore leaves out {left_out}"


# --------------------------------------------------------------------------- the fresh environment

IMPORT_CHECK = """
import importlib.metadata, json, sys
import homer_client, homer_client.keypoints, homer_client.policy, homer_client.wbc
print(json.dumps({
    "file": homer_client.__file__,
    "loaded": sorted({name.split(".")[0] for name in sys.modules}),
    "requires": importlib.metadata.requires("homer-client"),
    "installed": sorted(d.metadata["Name"].lower() for d in importlib.metadata.distributions()),
}))
"""

ROBOT = '''
"""One call of each service from the fresh environment; the answers as JSON on stdout."""
import json, pathlib, re, sys

import numpy as np
from homer_client import wire
from homer_client.channel import open_channel, token_or_env, wait_for_health
from homer_client.keypoints import KeypointClient
from homer_client.policy import PolicyClient
from homer_client.wbc import WbcClient

WBC, KEYPOINTS, POLICY, readme = sys.argv[1:5]
TOKEN = token_or_env(None)  # $HOMER_TOKEN
out = {}
for address in (WBC, KEYPOINTS, POLICY):
    with open_channel(address, token=TOKEN) as channel:
        wait_for_health(channel, timeout_s=30.0)
try:
    wire.numpy_to_image(np.zeros((2, 2, 3), np.uint8), "png")
    out["png_error"] = None
except ImportError as exc:
    out["png_error"] = str(exc)

# A 48 x 64 grey frame with a red square, 1 m in front of a camera at the world origin.
rgb = np.full((48, 64, 3), 128, np.uint8)
rgb[16:32, 24:40] = (255, 0, 0)
depth_m = np.ones((48, 64), np.float32)
K = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]])
T = np.eye(4)
frame = {"name": "base1", "rgb": rgb, "depth": depth_m, "intrinsics": K, "world_from_camera": T}
ee_pose_world = np.array([0.5, 0.0, 0.4, 1.0, 0.0, 0.0, 0.0])
rng = np.random.default_rng(0)
cloud_xyzrgb = np.concatenate([rng.uniform(0.2, 0.8, (64, 3)), rng.uniform(0.0, 1.0, (64, 3))], axis=1).astype(np.float32)

with WbcClient(WBC, token=TOKEN) as wbc:
    info = wbc.info()
    step = wbc.solve(info.retract_q, [0.5, 0.0, 0.6], [0.0, 1.0, 0.0, 0.0])
    out["wbc"] = {"joint_names": list(info.joint_names), "lower": info.lower.tolist(), "upper": info.upper.tolist(),
                  "q_command": step.q_command.tolist()}

with KeypointClient(KEYPOINTS, token=TOKEN) as keypoints:
    def located(prompt):
        result = keypoints.locate(prompt, [frame], image_format="raw")
        return {"points": [{"camera": p.camera, "u": p.u, "v": p.v,
                            "point_world": None if p.point_world is None else p.point_world.tolist()}
                           for p in result.points], "raw_answer": result.raw_answer}
    out["red"] = located("the red cube")
    out["blue"] = located("the blue cube")  # nothing blue in the frame

with PolicyClient(POLICY, token=TOKEN, image_format="raw") as policy:
    info = policy.info()
    session = policy.reset(prompt="pick up the red cube", seed=0)
    obs = {"ee_pose_world": ee_pose_world, "gripper_opening": 0.0, "point_cloud": cloud_xyzrgb}
    keypose = policy.act(obs, mode="keypose", salient_point=[0.5, 0.0, 0.1])
    images = {camera: np.full((*info.image_hw, 3), 100, np.uint8) for camera in info.cameras}
    chunk = policy.act({**obs, "rgb": images}, mode="dense")
    out["policy"] = {
        "session": session, "chunk_execute_steps": info.chunk_execute_steps,
        "keypose": {"mode": keypose.mode, "next_mode": keypose.next_mode, "position": keypose.position.tolist(),
                    "quaternion": keypose.quaternion.tolist(), "gripper": keypose.gripper},
        "dense": {"mode": chunk.mode, "next_mode": chunk.next_mode, "actions": chunk.actions.tolist(),
                  "modes": chunk.modes.tolist()},
    }

# The package README's example, with the inputs defined above.
(example,) = re.findall(r"```python\\n(.*?)```", pathlib.Path(readme).read_text(), re.S)
scope = dict(globals())
exec(compile(example, "README.md", "exec"), scope)
out["readme"] = {"q_command": len(scope["step"].q_command), "mode": scope["action"].mode,
                 "next_mode": scope["action"].next_mode}
print(json.dumps(out))
'''


def _pypi_reachable(timeout_s: float = 5.0) -> bool:
    try:
        with socket.create_connection(("pypi.org", 443), timeout=timeout_s):
            return True
    except OSError:
        return False


def _clean_env() -> dict[str, str]:
    """This environment without what would point a python at the main venv or the checkout."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env[TOKEN_ENV] = TOKEN  # the robot script reads it through token_or_env
    return env


def _run(python: pathlib.Path, *args: str, cwd: pathlib.Path, timeout_s: float = 120) -> dict:
    result = subprocess.run(
        [str(python), *args], cwd=cwd, env=_clean_env(), capture_output=True, text=True, timeout=timeout_s
    )
    assert result.returncode == 0, f"{args[0]} failed in the fresh environment:\n{result.stderr[-4000:]}"
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def client_python(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """The python of a fresh venv holding ``packages/homer-client`` and its dependencies only."""
    root = tmp_path_factory.mktemp("client-venv")
    subprocess.run([sys.executable, "-m", "venv", str(root / "venv")], check=True, timeout=120)
    python = root / "venv" / "bin" / "python"
    # A copy of the source: pip builds in the folder it installs from, and the checkout stays clean.
    source = root / "homer-client"
    shutil.copytree(CLIENT, source, ignore=shutil.ignore_patterns("build", "dist", "*.egg-info", "__pycache__"))
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "--disable-pip-version-check", str(source)],
        env=_clean_env(),
        capture_output=True,
        text=True,
        timeout=PIP_TIMEOUT_S,
    )
    if install.returncode != 0:
        if not _pypi_reachable():
            pytest.skip(
                "pip could not install numpy, grpcio and protobuf for homer-client: PyPI is unreachable and "
                f"the pip cache does not have them ({install.stderr.strip().splitlines()[-1:]})"
            )
        pytest.fail(f"pip install packages/homer-client failed:\n{install.stdout[-2000:]}\n{install.stderr[-4000:]}")
    return python


@pytest.mark.slow
def test_the_client_installs_alone_and_imports_nothing_heavy(client_python: pathlib.Path, tmp_path) -> None:
    report = _run(client_python, "-c", IMPORT_CHECK, cwd=tmp_path)
    assert pathlib.Path(report["file"]).is_relative_to(client_python.parents[1]), report["file"]
    assert sorted(_requirement(r.split(";")[0].strip())[0] for r in report["requires"]) == [
        "grpcio",
        "numpy",
        "pillow",  # only with the images extra
        "protobuf",
    ]
    assert [r for r in report["requires"] if "pillow" in r.lower()][0].endswith('extra == "images"')
    loaded = set(report["loaded"])
    assert not loaded & set(HEAVY), f"importing homer_client loads {sorted(loaded & set(HEAVY))}"
    assert not loaded & set(NOT_INSTALLED), f"importing homer_client loads {sorted(loaded & set(NOT_INSTALLED))}"
    installed = set(report["installed"])
    assert not installed & {name.lower() for name in HEAVY + NOT_INSTALLED + ("pillow",)}, sorted(installed)


@pytest.mark.slow
def test_the_installed_client_calls_solve_locate_reset_and_act_on_real_servers(
    client_python: pathlib.Path, tmp_path
) -> None:
    run = save_tiny_policies(tmp_path / "run")
    script = tmp_path / "robot.py"
    script.write_text(ROBOT)
    with launch_services(["--policy", str(run), "--threads", "1"], token=TOKEN) as services:
        answers = _run(
            client_python,
            str(script),
            services.address("wbc"),
            services.address("keypoints"),
            services.address("policy"),
            str(CLIENT / "README.md"),
            cwd=tmp_path,
        )
    assert "homer-client[images]" in answers["png_error"]  # no pillow in the fresh environment

    wbc = answers["wbc"]
    q_command = np.array(wbc["q_command"])
    assert q_command.shape == (len(wbc["joint_names"]),) and len(wbc["joint_names"]) > 0
    assert np.all(np.isfinite(q_command))
    assert np.all(q_command >= np.array(wbc["lower"]) - 1e-9) and np.all(q_command <= np.array(wbc["upper"]) + 1e-9)

    (best, *_) = answers["red"]["points"]
    assert best["camera"] == "base1" and 0 <= best["u"] < 64 and 0 <= best["v"] < 48
    point_world = np.array(best["point_world"])
    assert point_world.shape == (3,) and math.isclose(point_world[2], 1.0, abs_tol=1e-4)  # on the 1 m depth plane
    assert answers["blue"]["points"] == [] and answers["blue"]["raw_answer"]  # an explicit "no point"

    policy = answers["policy"]
    assert policy["session"]
    keypose = policy["keypose"]
    assert keypose["mode"] == "keypose" and keypose["next_mode"] in POLICY_MODE_NAMES
    assert np.all(np.isfinite(keypose["position"])) and len(keypose["position"]) == 3
    assert math.isclose(np.linalg.norm(keypose["quaternion"]), 1.0, abs_tol=1e-9)
    assert 0.0 <= keypose["gripper"] <= 1.0
    dense = policy["dense"]
    actions = np.array(dense["actions"])
    assert dense["mode"] == "dense" and dense["next_mode"] in POLICY_MODE_NAMES
    assert actions.shape == (policy["chunk_execute_steps"], 7) and np.all(np.isfinite(actions))
    assert len(dense["modes"]) == len(actions) and set(dense["modes"]) <= set(range(len(POLICY_MODE_NAMES)))

    assert answers["readme"]["q_command"] == len(wbc["joint_names"])
    assert answers["readme"]["mode"] == "keypose" and answers["readme"]["next_mode"] in POLICY_MODE_NAMES
