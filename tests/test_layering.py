"""The layering rules of the project, stated as data and checked on every import of every .py file.

Each ``import`` and ``from ... import`` statement (module level and inside functions; relative
imports resolved) is read from the source with :mod:`ast`, so nothing is executed. A file's
module name is the one it installs as: ``clients/x.py`` is ``homer.clients.x``,
``services/x.py`` is ``homer.services.x``, ``packages/homer-client/src/homer_client/x.py`` is
``homer_client.x``; tests and scripts keep their path (``tests.test_wire``).
"""

from __future__ import annotations

import ast
import os
import pathlib
import sys
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
# Source folder -> the package it installs as (pyproject.toml's package-dir and homer-client's src layout).
SOURCE_ROOTS: dict[str, str] = {
    "homer": "homer",
    "clients": "homer.clients",
    "services": "homer.services",
    "homer_policy": "homer_policy",
    "homer_wbc": "homer_wbc",
    "homer_robot": "homer_robot",
    "homer_keypoints": "homer_keypoints",
    "packages/homer-client/src/homer_client": "homer_client",
}
# The root project's packages (pyproject.toml's [tool.setuptools] packages); homer_client is its own distribution.
ROOT_PROJECT_PACKAGES = (
    "homer",
    "homer.clients",
    "homer.services",
    "homer_policy",
    "homer_wbc",
    "homer_robot",
    "homer_keypoints",
)
SKIP_DIRS = {".git", ".venv", "venv", "build", "dist", "__pycache__", ".pytest_cache", ".ruff_cache", "node_modules"}
SKIP_TOP_LEVEL = {"data", "runs", "out", "logs", "models"}  # local state (.gitignore), never source

# --------------------------------------------------------------------------- the rules

SERVERS = "homer.services"
SERVERS_NEVER_IMPORT = ("homer.clients", "homer_client.wbc", "homer_client.keypoints", "homer_client.policy")
"""A server is the other end of these clients; the shared pieces (wire, channel, v1, geometry,
vocabulary) are what both sides import."""

CLIENT = "homer_client"
CLIENT_MAY_IMPORT = ("numpy", "grpc", "google.protobuf", "homer_client")
"""Besides the standard library; pillow only inside a function (the ``images`` extra)."""
CLIENT_OPTIONAL = ("PIL",)

LIBRARIES = ("homer_policy", "homer_wbc", "homer_robot", "homer_keypoints")
LIBRARIES_NEVER_IMPORT = ("homer.clients", "homer.services")
LIBRARY_CLIENT_PARTS: dict[str, tuple[str, ...]] = {
    "homer_policy": ("homer_client.vocabulary", "homer_client.geometry"),
    "homer_wbc": ("homer_client.vocabulary", "homer_client.geometry"),
    "homer_robot": ("homer_client.vocabulary", "homer_client.geometry"),
    # The pointing pipeline decodes and checks the wire's camera frames (wire) and answers a
    # LocateRequest (v1.keypoint_pb2), so it shares those with the keypoint server.
    "homer_keypoints": ("homer_client.vocabulary", "homer_client.geometry", "homer_client.wire", "homer_client.v1"),
}
"""Of the robot-side client, the libraries import only the shared vocabulary and geometry."""

OLD_NAMES = ("clients", "services", "homer.v1", "homer.wire", "homer.channel", "homer.geometry")
"""Names from before clients/ and services/ installed as homer.clients / homer.services and the
contracts, wire, channel and geometry moved to homer_client."""

# Why an import may wait inside a function: ``homer/cli.py`` imports every command's module to
# build the parser, so whatever such a module imports at the top, every ``homer`` command pays for.
TORCH = "torch, the policy extra: `homer --help`, the light commands and a --remote evaluation run without it"
TORCH_CARRIER = "imports torch at module level (the policy extra); loaded where the command runs, as torch"
TORCH_FREE_CONFIG = "torch, the policy extra: homer_policy.config imports this module and stays torch-free"
SIMULATOR = "the simulator (MuJoCo rendering, mink): loaded where episodes run, not by every `homer` command"
MATPLOTLIB = "matplotlib: only the plot needs it (about 0.3 s to import)"
MOLMO = "the molmo extra (torch, transformers, huggingface_hub): imported when the backend is built"
ROBOT_EXTRA = "cv2, the robot extra: every `homer` command imports the calibrate command to build the parser"
PILLOW = "pillow, homer-client's optional images extra: raw images need nothing more"
REALSENSE = "pyrealsense2, the realsense extra: only a robot with RealSense cameras installs it; a clear error names it"
VISER = "viser, the annotate extra: every `homer` command imports the annotate command to build the parser"
TELEOP = "the teleop extra (python-socketio, aiohttp) and the simulator: loaded where the command runs"
RAY = "ray, the ray extra: only `homer eval --ray` and `homer bench evaluation` need it; a clear error names it"

DEFERRED_IMPORTS: dict[tuple[str, str], str] = {
    # (importing module, imported module or package): why the import waits inside a function.
    ("homer_client.wire", "PIL"): PILLOW,
    ("homer_keypoints.backends.molmo", "huggingface_hub"): MOLMO,
    ("homer_keypoints.backends.molmo", "torch"): MOLMO,
    ("homer_keypoints.backends.molmo", "transformers"): MOLMO,
    ("homer_policy.bench", "torch"): TORCH,
    ("homer_policy.bench", "homer_policy.dense.policy"): TORCH_CARRIER,
    ("homer_policy.bench", "homer_policy.dense.synthetic"): TORCH_CARRIER,
    ("homer_policy.bench", "homer_policy.dense.training"): TORCH_CARRIER,
    ("homer_policy.bench", "homer_policy.keypose.policy"): TORCH_CARRIER,
    ("homer_policy.bench", "homer_policy.keypose.synthetic"): TORCH_CARRIER,
    ("homer_policy.bench", "homer_policy.keypose.training"): TORCH_CARRIER,
    ("homer_policy.checkpoint", "safetensors.torch"): TORCH,
    # The policy modules import this module too: each is imported where it is needed.
    ("homer_policy.checkpoint", "homer_policy.dense.policy"): TORCH_CARRIER,
    ("homer_policy.checkpoint", "homer_policy.keypose.policy"): TORCH_CARRIER,
    ("homer_policy.train.cli", "homer_policy.train.loop"): TORCH_CARRIER,
    ("homer_policy.train.cli", "homer_policy.dense.training"): TORCH_CARRIER,
    ("homer_policy.train.cli", "homer_policy.keypose.training"): TORCH_CARRIER,
    ("homer_policy.train.precision", "torch"): TORCH_FREE_CONFIG,
    ("homer.services.keypoints.cli", "torch"): TORCH,
    ("homer.services.policy.cli", "torch"): TORCH,
    ("homer.services.policy.cli", "homer.services.policy.server"): TORCH_CARRIER,
    ("homer.clients.evaluation.runner", "homer.clients.sim.env"): SIMULATOR,
    ("homer.clients.evaluation.workers", "torch"): TORCH,
    ("homer.clients.evaluation.on_ray", "ray"): RAY,
    ("homer.clients.bench.evaluation", "torch"): TORCH,
    ("homer.clients.annotate.cli", "homer.clients.annotate.gui"): VISER,
    ("homer.clients.teleop.cli", "homer.clients.teleop.app"): TELEOP,
    ("homer.clients.teleop.bench", "homer.clients.teleop.latency"): TELEOP,
    ("homer.clients.bench.serve", "homer.clients.sim.env"): SIMULATOR,
    ("homer.clients.bench.serve", "torch"): TORCH,
    ("homer.clients.bench.serve", "homer_policy.tiny"): TORCH_CARRIER,
    ("homer.clients.bench.serve", "homer.clients.bench.loadtest"): TORCH_CARRIER,
    ("homer.clients.benchmark.generalization", "torch"): TORCH,
    ("homer.clients.benchmark.training", "homer_policy.train.loop"): TORCH_CARRIER,
    ("homer.clients.keypoints.bench", "homer.clients.sim.env"): SIMULATOR,
    # Also after the cores are pinned: llvmpipe reads LP_NUM_THREADS at its first GL context.
    ("homer.clients.sim.bench", "homer.clients.sim.env"): SIMULATOR,
    ("homer.clients.sim.collect", "homer.clients.sim.env"): SIMULATOR,
    ("homer.clients.breakdown", "matplotlib"): MATPLOTLIB,
    ("homer.clients.robot.calibrate", "homer_robot.calibration"): ROBOT_EXTRA,
    ("homer.clients.robot.standin_sim", "cv2"): ROBOT_EXTRA,
    ("homer.clients.robot.standin_sim", "homer_robot.calibration"): ROBOT_EXTRA,
    ("homer_robot.cameras.realsense", "pyrealsense2"): REALSENSE,
    ("homer_robot.cameras.rtsp", "cv2"): ROBOT_EXTRA,
    ("homer.clients.benchmark.report", "matplotlib"): MATPLOTLIB,
}
"""The imports that may sit inside a function in the shipped code (everything but tests/): an
optional heavy extra that a light command or the robot side must not load (torch, transformers,
MuJoCo rendering, pillow, accelerate, matplotlib). Every other import sits at module level."""


# --------------------------------------------------------------------------- the scan


@dataclass(frozen=True)
class Import:
    path: str  # the file, relative to the repository
    line: int
    module: str  # the importing module, as installed
    imported: str  # the imported module (``from a import b`` names ``a.b`` when that is a module)
    deferred: bool  # inside a function


def within(name: str, prefixes: tuple[str, ...] | str) -> bool:
    """Whether ``name`` is one of ``prefixes`` or a submodule of one."""
    prefixes = (prefixes,) if isinstance(prefixes, str) else prefixes
    return any(name == prefix or name.startswith(prefix + ".") for prefix in prefixes)


def module_name(relative: pathlib.PurePosixPath) -> str:
    """The dotted name the file at ``relative`` (to the repository) installs or runs as."""
    parts = list(relative.with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    for folder, package in SOURCE_ROOTS.items():
        root = folder.split("/")
        if parts[: len(root)] == root:
            return ".".join([package, *parts[len(root) :]])
    return ".".join(parts)


def python_files() -> Iterator[pathlib.Path]:
    for directory, subdirs, files in os.walk(REPO):
        here = pathlib.Path(directory)
        subdirs[:] = sorted(
            d
            for d in subdirs
            if d not in SKIP_DIRS and not d.endswith(".egg-info") and not (here == REPO and d in SKIP_TOP_LEVEL)
        )
        yield from (here / name for name in sorted(files) if name.endswith(".py"))


@cache
def modules() -> dict[str, pathlib.PurePosixPath]:
    """Every module of the repository by its installed name."""
    out = {}
    for path in python_files():
        relative = pathlib.PurePosixPath(path.relative_to(REPO).as_posix())
        out[module_name(relative)] = relative
    return out


def _resolve(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    package = module.split(".") if is_package else module.split(".")[:-1]
    base = package[: len(package) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def _imports_of(relative: pathlib.PurePosixPath) -> Iterator[Import]:
    module = module_name(relative)
    known = modules()
    tree = ast.parse((REPO / relative).read_text(encoding="utf-8"), filename=str(relative))

    def visit(node: ast.AST, deferred: bool) -> Iterator[Import]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                for alias in child.names:
                    yield Import(str(relative), child.lineno, module, alias.name, deferred)
            elif isinstance(child, ast.ImportFrom):
                source = _resolve(child, module, relative.name == "__init__.py")
                names = {f"{source}.{alias.name}" for alias in child.names}
                for imported in sorted({name if name in known else source for name in names}):
                    yield Import(str(relative), child.lineno, module, imported, deferred)
            yield from visit(child, deferred or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    yield from visit(tree, False)


@cache
def all_imports() -> tuple[Import, ...]:
    return tuple(imp for relative in modules().values() for imp in _imports_of(relative))


def shipped(imp: Import) -> bool:
    """Code that installs (not tests, not scripts such as protos/generate.py)."""
    return within(imp.module, tuple(SOURCE_ROOTS.values()))


def check(bad: list[Import], rule: str) -> None:
    """Fail with one line per import that breaks ``rule``."""
    if bad:
        lines = "\n".join(f"  {i.path}:{i.line}: {i.module} imports {i.imported}" for i in bad)
        pytest.fail(f"{rule}:\n{lines}", pytrace=False)


def is_standard_library(name: str) -> bool:
    return name.split(".")[0] in sys.stdlib_module_names


# --------------------------------------------------------------------------- the tests


def test_the_scan_sees_every_part_of_the_project() -> None:
    seen = {imp.module for imp in all_imports()}
    for package in (*SOURCE_ROOTS.values(), "tests"):
        assert any(within(module, package) for module in seen), f"no imports found in {package}"
    assert "homer_client.v1.policy_pb2_grpc" in modules()  # generated code is checked too
    assert any(imp.deferred for imp in all_imports())  # function-level imports are seen


def test_no_server_imports_a_client() -> None:
    bad = [i for i in all_imports() if within(i.module, SERVERS) and within(i.imported, SERVERS_NEVER_IMPORT)]
    check(bad, f"{SERVERS} imports one of {SERVERS_NEVER_IMPORT}")


def test_the_robot_side_client_imports_only_numpy_grpc_protobuf_and_the_standard_library() -> None:
    def allowed(i: Import) -> bool:
        if within(i.imported, CLIENT_MAY_IMPORT) or is_standard_library(i.imported):
            return True
        return i.deferred and within(i.imported, CLIENT_OPTIONAL)

    bad = [i for i in all_imports() if within(i.module, CLIENT) and not allowed(i)]
    check(bad, f"{CLIENT} imports more than {CLIENT_MAY_IMPORT}, the standard library and (lazily) {CLIENT_OPTIONAL}")


def test_the_policy_wbc_and_keypoint_libraries_import_no_service_or_client() -> None:
    bad = [
        i
        for i in all_imports()
        for library in LIBRARIES
        if within(i.module, library)
        and (
            within(i.imported, LIBRARIES_NEVER_IMPORT)
            or (within(i.imported, CLIENT) and not within(i.imported, LIBRARY_CLIENT_PARTS[library]))
        )
    ]
    check(bad, f"a library imports {LIBRARIES_NEVER_IMPORT} or more of {CLIENT} than its parts")


def test_nothing_imports_the_old_top_level_names() -> None:
    bad = [i for i in all_imports() if within(i.imported, OLD_NAMES)]
    check(bad, f"imports of the old names {OLD_NAMES}")


def test_the_package_list_names_every_package_folder_and_nothing_else() -> None:
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {
        module_name(pathlib.PurePosixPath(path.relative_to(REPO).as_posix()))
        for path in python_files()
        if path.name == "__init__.py"
    }
    expected = {name for name in folders if within(name, ROOT_PROJECT_PACKAGES)}
    assert sorted(setuptools["packages"]) == sorted(expected)
    assert setuptools["package-dir"] == {"": ".", "homer.clients": "clients", "homer.services": "services"}


def test_imports_sit_at_module_level_except_optional_heavy_extras() -> None:
    def allowed(i: Import) -> bool:
        return any(i.module == module and within(i.imported, imported) for module, imported in DEFERRED_IMPORTS)

    bad = [i for i in all_imports() if shipped(i) and i.deferred and not allowed(i)]
    check(bad, "imports inside functions that DEFERRED_IMPORTS does not name")


def test_every_allowed_function_level_import_is_still_there() -> None:
    deferred = [i for i in all_imports() if i.deferred]
    stale = [
        (module, imported)
        for module, imported in DEFERRED_IMPORTS
        if not any(i.module == module and within(i.imported, imported) for i in deferred)
    ]
    assert not stale, f"DEFERRED_IMPORTS names imports that no function makes any more: {stale}"
