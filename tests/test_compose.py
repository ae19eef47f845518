"""docker-compose.yml and compose.gpu.yaml are valid Compose and run commands the homer CLI really has.

The files are validated against the Compose Specification's JSON schema
(tests/fixtures/compose-spec.json, from the compose-spec project) after Compose-style variable
interpolation, alone and merged as ``docker compose -f docker-compose.yml -f compose.gpu.yaml``
merges them; each service's command is parsed by the real ``homer`` argument parser. No Docker
engine is needed: ``make compose-check`` (services/docker/compose_check.sh) runs the stack for real.
"""

from __future__ import annotations

import copy
import json
import pathlib
import re
import tomllib

import jsonschema
import pytest
import yaml

ROOT = pathlib.Path(__file__).resolve().parents[1]
INTERPOLATION = re.compile(r"\$\{([A-Z_][A-Z0-9_]*)(?::?-([^}]*))?\}")
SERVERS = ("wbc", "keypoints", "policy")


def interpolate(value, env: dict[str, str] | None = None):
    """Compose's ``${VAR:-default}`` interpolation with ``env`` (default: an empty environment)."""
    env = env or {}
    if isinstance(value, str):
        return INTERPOLATION.sub(lambda m: env.get(m.group(1)) or m.group(2) or "", value)
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    return value


def load(name: str, env: dict[str, str] | None = None) -> dict:
    return interpolate(yaml.safe_load((ROOT / name).read_text()), env)


def merge(base, override):
    """Compose's merge of an override file: mappings merge key by key, ``command`` and other
    sequences are replaced, except ``ports``/``volumes``/``environment`` which add up."""
    if isinstance(base, dict) and isinstance(override, dict):
        out = dict(base)
        for key, value in override.items():
            if key in out and key in ("ports", "volumes", "environment", "extra_hosts"):
                out[key] = out[key] + [v for v in value if v not in out[key]]
            elif key in out:
                out[key] = merge(out[key], value)
            else:
                out[key] = copy.deepcopy(value)
        return out
    return copy.deepcopy(override)


@pytest.fixture(scope="module")
def schema() -> dict:
    return json.loads((ROOT / "tests" / "fixtures" / "compose-spec.json").read_text())


@pytest.fixture(scope="module")
def compose() -> dict:
    return load("docker-compose.yml")


@pytest.fixture(scope="module")
def gpu_override() -> dict:
    return load("compose.gpu.yaml")


@pytest.fixture(scope="module")
def gpu(compose: dict, gpu_override: dict) -> dict:
    return merge(compose, gpu_override)


def test_valid_against_the_compose_specification(schema: dict, compose: dict, gpu_override: dict, gpu: dict) -> None:
    for document in (compose, gpu_override, gpu):
        jsonschema.validate(document, schema)  # raises with the offending path on any violation
    bad = dict(compose, services={"wbc": dict(compose["services"]["wbc"], ports=[{"bogus": 1}])})
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


def test_services_ports_health_and_restart(compose: dict, gpu: dict) -> None:
    for document in (compose, gpu):
        services = document["services"]
        assert {"wbc", "keypoints", "policy", "eval"} <= set(services)
        for name in SERVERS:
            service = services[name]
            assert service["healthcheck"]["test"][:3] == ["CMD", "python", "-m"]
            assert service["restart"] == "unless-stopped", name
            for port in service["ports"]:
                assert port.startswith("127.0.0.1:"), f"{name} publishes {port} beyond the host's loopback"
            command = service["command"]
            assert command[command.index("--host") + 1] == "0.0.0.0", f"{name} unreachable from the other containers"
            assert (ROOT / service["build"]["dockerfile"]).is_file()
        assert set(services["eval"]["depends_on"]) == set(SERVERS)
        assert all(dep["condition"] == "service_healthy" for dep in services["eval"]["depends_on"].values())
        assert "restart" not in services["eval"]


def test_default_file_runs_on_cpu_and_the_gpu_file_reserves_gpus(compose: dict, gpu: dict) -> None:
    text = (ROOT / "docker-compose.yml").read_text()
    assert "nvidia" not in text and "deploy" not in text, "the default stack must not need a GPU"
    for service in compose["services"].values():
        assert service["build"]["dockerfile"] == "services/docker/cpu.Dockerfile"
        assert service["image"] == "homer-cpu:latest"
    keypoints = compose["services"]["keypoints"]["command"]
    assert keypoints[keypoints.index("--backend") + 1] == "color" and "--preload" in keypoints

    for name in ("keypoints", "policy"):
        service = gpu["services"][name]
        devices = service["deploy"]["resources"]["reservations"]["devices"]
        assert devices[0]["driver"] == "nvidia" and devices[0]["capabilities"] == ["gpu"]
        assert service["build"]["dockerfile"] == "services/docker/gpu.Dockerfile"
        assert service["image"] == "homer-gpu:latest"
        assert service["command"][service["command"].index("--device") + 1] == "cuda"
    keypoints = gpu["services"]["keypoints"]
    command = keypoints["command"]
    assert command[command.index("--backend") + 1] == "molmo" and "--preload" in command
    model = command[command.index("--model") + 1]
    assert any(volume.endswith(":/models:ro") for volume in keypoints["volumes"])
    assert model.startswith("/models/"), model
    for name in ("wbc", "eval"):
        assert "deploy" not in gpu["services"][name]


def test_commands_parse_with_the_homer_cli(compose: dict, gpu: dict) -> None:
    from homer.cli import build_parser

    parser = build_parser()
    for document in (compose, gpu):
        for name, service in document["services"].items():
            command = service["command"]
            assert command[0] == "homer", name
            args = parser.parse_args(command[1:])  # SystemExit (argparse error) fails the test
            assert callable(args.func), name


def test_eval_needs_no_local_checkpoint_and_writes_as_the_host_user(compose: dict) -> None:
    from homer.cli import build_parser

    service = compose["services"]["eval"]
    assert service["profiles"] == ["eval"]
    # root only in the entry point, which hands ./out to HOMER_UID:HOMER_GID and drops to them
    assert service["user"] == "root"
    assert service["entrypoint"] == ["sh", "/app/services/docker/as_host_user.sh"]
    assert (ROOT / "services" / "docker" / "as_host_user.sh").is_file()
    assert {"HOMER_UID=1000", "HOMER_GID=1000"} <= set(service["environment"])
    assert service["volumes"] == ["./out:/out"]
    command = service["command"]
    for flag in ("--policy", "--keypose", "--dense"):
        assert flag not in command, f"the eval service must use the policy server, not {flag}"
    args = build_parser().parse_args(command[1:])
    assert args.remote and str(args.out) == "/out" and args.episodes == 20
    assert (args.wbc, args.policy_server, args.keypoints) == ("wbc:50051", "policy:50053", "keypoints:50052")
    assert not args.prompt, "an empty prompt means the task's own"

    env = {"HOMER_EPISODES": "2", "HOMER_TASK": "cube", "HOMER_UID": "1234", "HOMER_GID": "99", "HOMER_OUT": "/tmp/o"}
    service = load("docker-compose.yml", env)["services"]["eval"]
    args = build_parser().parse_args(service["command"][1:])
    assert (args.episodes, args.task) == (2, "cube")
    assert {"HOMER_UID=1234", "HOMER_GID=99"} <= set(service["environment"])
    assert service["volumes"] == ["/tmp/o:/out"]


def _policy_dirs(service: dict) -> list[str]:
    command = service["command"]
    return [command[command.index(flag) + 1] for flag in ("--keypose", "--dense")]


def test_the_images_run_commands_outside_the_source_folder(compose: dict) -> None:
    # In /app the source folder homer/ would shadow the installed package, which alone maps
    # clients/ and services/ to homer.clients and homer.services (python -m homer.services.healthcheck).
    for name in ("cpu.Dockerfile", "gpu.Dockerfile"):
        workdirs = [
            line.split()[1]
            for line in (ROOT / "services" / "docker" / name).read_text().splitlines()
            if line.startswith("WORKDIR ")
        ]
        assert workdirs[0] == "/app" and workdirs[-1] != "/app", (name, workdirs)
    assert all(service.get("working_dir") != "/app" for service in compose["services"].values())


def test_default_policy_is_the_shipped_one_and_runs_override_it(compose: dict, gpu: dict) -> None:
    dockerfiles = {
        name: (ROOT / "services" / "docker" / name).read_text() for name in ("cpu.Dockerfile", "gpu.Dockerfile")
    }
    for text in dockerfiles.values():
        assert "WORKDIR /app" in text and "COPY homer_policy ./homer_policy" in text
    for document in (compose, gpu):
        policy = document["services"]["policy"]
        assert policy["working_dir"] == "/checkpoints"
        assert "./runs:/checkpoints:ro" in policy["volumes"]
        for path, kind in zip(_policy_dirs(policy), ("keypose", "dense")):
            assert path == f"/app/homer_policy/pretrained/cube_cond_cpu/{kind}"
            local = ROOT / path.removeprefix("/app/")
            assert (local / "model.safetensors").is_file() and (local / "config.json").is_file(), local

    env = {"HOMER_KEYPOSE_RUN": "cube/keypose-cond", "HOMER_DENSE_RUN": "cube/dense"}
    for name in ("docker-compose.yml", "compose.gpu.yaml"):
        policy = load(name, env)["services"]["policy"]
        # relative, so resolved in working_dir: /checkpoints/cube/keypose-cond, /checkpoints/cube/dense
        assert _policy_dirs(policy) == ["cube/keypose-cond", "cube/dense"]


def test_dockerignore_keeps_the_build_context_small() -> None:
    patterns = {
        line.strip().rstrip("/")
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    }
    for heavy in (".git", ".venv", "data", "runs", "models", "out", "**/__pycache__", "*.egg-info"):
        assert heavy in patterns, f".dockerignore does not exclude {heavy}"
    assert not any(pattern.startswith("!") for pattern in patterns)
    for needed in (
        "homer",
        "homer_wbc",
        "homer_policy",
        "services",
        "clients",
        "protos",
        "pyproject.toml",
        "README.md",
    ):
        assert needed not in patterns


def test_images_pin_one_torch_without_fallbacks() -> None:
    cpu = (ROOT / "services" / "docker" / "cpu.Dockerfile").read_text()
    gpu = (ROOT / "services" / "docker" / "gpu.Dockerfile").read_text()
    for text in (cpu, gpu):
        assert text.count("\nFROM ") + text.startswith("FROM ") == 1 and "FROM python:3.11-slim" in text
        assert "||" not in text, "a failed install must fail the build"
    assert "ARG TORCH_VERSION=2.13.0+cpu" in cpu and "ARG TORCH_VERSION=2.13.0\n" in gpu
    assert "nvidia-" in cpu  # the build refuses CUDA wheels


def test_eval_entry_point_runs_the_command_when_out_is_writable(tmp_path: pathlib.Path) -> None:
    import os
    import subprocess

    script = ROOT / "services" / "docker" / "as_host_user.sh"
    env = dict(os.environ, HOMER_UID=str(os.getuid()), HOMER_GID=str(os.getgid()), HOMER_OUT_DIR=str(tmp_path))
    done = subprocess.run(
        ["sh", str(script), "sh", "-c", 'touch "$0"/results.json; exit 3', str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 3, done.stderr  # the command's own exit status
    assert (tmp_path / "results.json").stat().st_uid == os.getuid()


def test_the_images_copy_the_source_folder_of_every_installed_package() -> None:
    """``pip install .`` in the image fails on a package folder the Dockerfile did not copy."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {package.split(".")[0] for package in project["packages"]} | set(project["package-dir"].values())
    folders.discard(".")
    for name in ("cpu.Dockerfile", "gpu.Dockerfile"):
        copied = set(re.findall(r"^COPY (\S+) \./\S*$", (ROOT / "services" / "docker" / name).read_text(), re.M))
        assert folders <= copied, (name, sorted(folders - copied))
