"""What produced a result: the CPU, package versions, the source commit, torch's thread count.

Evaluation numbers move with the physics engine, the solver and torch's kernels, so ``homer eval``
and ``homer benchmark`` store this next to every result.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import subprocess
import sys
from pathlib import Path

PACKAGES: tuple[str, ...] = ("homer", "mujoco", "mink", "daqp", "numpy", "torch", "grpcio", "pillow")
SOURCE_ROOT = Path(__file__).resolve().parents[1]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what ``platform`` knows where there is none."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def cpu_cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def git_commit(root: Path = SOURCE_ROOT) -> str | None:
    """``HEAD`` of the source tree, with ``+dirty`` if tracked files differ from it; None outside git."""
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        changed = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if changed else "")


def software_versions() -> dict[str, str | int | None]:
    """Python, platform, ``PACKAGES``' installed versions (None if absent), the source commit and,
    where torch is already imported, its intra-op thread count (nothing is imported here)."""
    record: dict[str, str | int | None] = {"python": platform.python_version(), "platform": platform.platform()}
    for package in PACKAGES:
        try:
            record[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            record[package] = None
    record["git_commit"] = git_commit()
    torch = sys.modules.get("torch")
    record["torch_threads"] = int(torch.get_num_threads()) if torch is not None else None
    return record
