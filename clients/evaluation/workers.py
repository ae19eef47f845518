"""``homer eval --workers N``: one evaluation's episodes on several worker processes.

Each worker is a ``spawn``-ed process (MuJoCo's EGL contexts and torch are not fork-safe) that
prepares its state once (``setup``: the environment and the agent) and then runs the episodes
it is given (``task``). Torch runs on one thread there: float reductions depend on the thread
count, so the episodes equal those of a serial run at one torch thread. The results come back
in episode order whatever order the workers finish in.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from typing import Any, TypeVar

S = TypeVar("S")
R = TypeVar("R")

WORKER_TORCH_THREADS = 1
"""Torch's intra-op threads in a worker (what a serial run must use to give the same floats)."""
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Set in a worker before torch loads, so that its thread pools start with one thread."""

_state: Any = None
"""What ``setup`` prepared in this worker process (``None`` in the parent)."""


def worker_count(requested: int, episodes: int) -> int:
    """The processes to start for ``episodes`` episodes: ``requested`` (0: the cores this process
    may run on), at most one per episode, at least one."""
    cores = len(os.sched_getaffinity(0)) if requested == 0 else requested
    return max(1, min(cores, episodes))


def limit_torch_threads() -> None:
    """Run torch in this process on ``WORKER_TORCH_THREADS`` threads (its pools too, if not yet started)."""
    for name in THREAD_VARIABLES:
        os.environ[name] = str(WORKER_TORCH_THREADS)
    import torch

    torch.set_num_threads(WORKER_TORCH_THREADS)


def _initialize(setup: Callable[..., Any], setup_args: tuple[Any, ...]) -> None:
    """A worker's start: one torch thread, then ``setup(*setup_args)`` kept for its episodes."""
    global _state
    limit_torch_threads()
    _state = setup(*setup_args)


def _run(task: Callable[[Any, int], R], index: int) -> R:
    """Episode ``index`` on this worker's prepared state."""
    return task(_state, index)


def map_in_workers(
    setup: Callable[..., S],
    setup_args: Sequence[Any],
    task: Callable[[S, int], R],
    count: int,
    workers: int,
    on_result: Callable[[R], None],
) -> list[R]:
    """``[task(state, i) for i in range(count)]`` on ``workers`` processes, each with its own
    ``state = setup(*setup_args)``; ``on_result`` sees each result as it arrives (in the parent).

    ``setup``, ``task`` and their arguments travel by pickle: module-level functions and plain
    data. The first exception a task raises is raised here, after the episodes not yet started
    are cancelled and the running ones have ended.
    """
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        initializer=_initialize,
        initargs=(setup, tuple(setup_args)),
    )
    results: dict[int, R] = {}
    try:
        futures = {pool.submit(_run, task, index): index for index in range(count)}
        for future in as_completed(futures):
            result = future.result()
            results[futures[future]] = result
            on_result(result)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return [results[index] for index in range(count)]
