"""Data-parallel training: two real processes (torchrun, gloo on CPU) against one.

On GPUs ``accelerate launch`` starts the processes; here ``ACCELERATE_USE_CPU=1 torchrun``
does, and the loop, the DDP wrapping and the checkpointing are the same code."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from homer_policy.checkpoint import load_policy, load_tensors, read_config
from homer_policy.dense.policy import DensePolicy
from homer_policy.keypose.policy import KeyposePolicy
from tests.test_training import write_tiny_store

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _env(**extra: str) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
    }
    return env | {"OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)} | extra


def _torchrun(*args: str, processes: int = 2, cpu: bool = True) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}", *args]
    env = _env(ACCELERATE_USE_CPU="1") if cpu else _env()
    return subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def test_two_processes_end_where_one_process_with_the_whole_batch_does(tmp_path: Path) -> None:
    script = str(ROOT / "tests" / "data_parallel_linear.py")
    one = subprocess.run(
        [sys.executable, script, str(tmp_path / "one")],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert one.returncode == 0, one.stderr
    two = _torchrun(script, str(tmp_path / "two"))
    assert two.returncode == 0, two.stderr[-3000:]

    a, b = load_tensors(tmp_path / "one" / "model.safetensors"), load_tensors(tmp_path / "two" / "model.safetensors")
    start = load_tensors(tmp_path / "one" / "checkpoints" / "step_0000003" / "model.safetensors")
    assert any(float((a[k] - start[k]).abs().max()) > 1e-3 for k in a)  # the weights did move
    for name in a:
        np.testing.assert_allclose(b[name].numpy(), a[name].numpy(), atol=1e-6)
    assert read_config(tmp_path / "two")["num_processes"] == 2 and read_config(tmp_path / "one")["num_processes"] == 1
    # process 0 alone writes: one metrics line per step, the newest checkpoints kept once
    steps = [json.loads(line)["step"] for line in (tmp_path / "two" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]
    assert sorted(p.name for p in (tmp_path / "two" / "checkpoints").iterdir()) == ["step_0000003", "step_0000006"]


def test_processes_that_accelerate_does_not_see_are_refused(tmp_path: Path) -> None:
    """Two processes without ACCELERATE_USE_CPU on a machine without GPUs: Accelerate would run
    each alone, both training the whole run into one directory; the loop stops them instead."""
    run = _torchrun(str(ROOT / "tests" / "data_parallel_linear.py"), str(tmp_path / "run"), cpu=False)
    assert run.returncode != 0
    assert "ACCELERATE_USE_CPU=1" in run.stderr
    assert not (tmp_path / "run" / "model.safetensors").exists()


def test_homer_train_runs_data_parallel_for_both_policies(tmp_path: Path) -> None:
    """The real command and models under two processes: DDP needs every parameter to take part
    in each step's loss (HoMeR-Cond's masked supervision included)."""
    store = tmp_path / "store"
    write_tiny_store(store)
    common = [
        "--data",
        str(store),
        "--preset",
        "cpu",
        "--batch-size",
        "4",
        "--threads",
        "1",
        "--no-progress",
        "--steps",
        "2",
    ]
    keypose = _torchrun(
        "-m",
        "homer.cli",
        "train",
        "keypose",
        *common,
        "--out",
        str(tmp_path / "kp"),
        "--cond",
        "--num-points",
        "64",
        "--no-prompted-points",
    )
    assert keypose.returncode == 0, keypose.stderr[-3000:]
    assert isinstance(load_policy(tmp_path / "kp"), KeyposePolicy)
    dense = _torchrun("-m", "homer.cli", "train", "dense", *common, "--out", str(tmp_path / "dense"))
    assert dense.returncode == 0, dense.stderr[-3000:]
    assert isinstance(load_policy(tmp_path / "dense"), DensePolicy)
    for run in ("kp", "dense"):
        meta = read_config(tmp_path / run)
        assert meta["num_processes"] == 2 and meta["step"] == 2
