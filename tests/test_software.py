"""``homer.clients.software``: the record of what produced a result, stored in every results.json."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import mujoco
import numpy as np
from homer.clients.evaluation.results import EpisodeResult, summarize, write_results
from homer.clients.software import SOURCE_ROOT, git_commit, software_versions


def test_versions_are_the_installed_ones() -> None:
    record = software_versions()
    assert record["mujoco"] == mujoco.__version__ and record["numpy"] == np.__version__
    assert record["homer"] is not None and record["python"].count(".") == 2


def test_the_commit_is_the_source_tree_head(tmp_path: Path) -> None:
    head = subprocess.run(["git", "-C", str(SOURCE_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:
        commit = git_commit()
        assert commit is not None and commit.removesuffix("+dirty") == head.stdout.strip()
    assert git_commit(tmp_path) is None  # not a git checkout


def test_results_json_carries_the_record(tmp_path: Path) -> None:
    results = [EpisodeResult(seed=1, success=True, steps=3, terminated_by_policy=False, decisions=1)]
    path = write_results([summarize("cube", "HoMeR", results)], str(tmp_path))
    (summary,) = json.loads(path.read_text())
    assert summary["software"]["mujoco"] == mujoco.__version__
    assert set(summary["software"]) >= {"python", "platform", "git_commit", "torch", "mink", "torch_threads"}
