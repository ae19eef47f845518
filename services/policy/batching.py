"""Micro-batching of concurrent inference requests of one kind (keypose or dense).

Handler threads :meth:`Batcher.submit` one request each and block; one worker thread takes a window
of waiting requests and runs each group of equal ``key`` (what must agree to stack them: a cloud's
used points, a frame size) as one ``run_batch`` call, so a group of ``B`` costs one forward pass.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any

# Up to 8 robots' requests share a forward pass. A batch rounds differently from a lone
# request in the last bits, so with max_batch > 1 concurrent sessions' answers equal their
# answers alone only to float rounding; max_batch = 1 makes them equal bit for bit.
DEFAULT_MAX_BATCH = 8
# Answered clients take a while to send their next requests (the slowest of 8 closed-loop robots
# 10-20 ms on a 2-core server), and a shorter wait splits their batches. The wait ends as soon as
# every recently active session has a request queued, so it costs latency only while one is missing.
DEFAULT_BATCH_WAIT_MS = 10.0
ACTIVE_S = 1.0  # a source counts as active (its next request expected) this long after it was seen
_LOGGER = logging.getLogger(__name__)


@dataclass
class BatchResult:
    """What :meth:`Batcher.submit` returns: the item's result and how its group ran."""

    value: Any
    batch_size: int  # requests in the group it ran with (1 = alone)
    compute_s: float  # the group's run_batch time


class RecentSources:
    """The sources (e.g. session ids) :meth:`touch`-ed within the last ``window_s`` seconds."""

    def __init__(self, window_s: float = ACTIVE_S) -> None:
        self.window_s = float(window_s)
        self._seen: OrderedDict[Hashable, float] = OrderedDict()  # oldest touch first
        self._lock = threading.Lock()

    def touch(self, source: Hashable) -> None:
        with self._lock:
            self._seen[source] = time.monotonic()
            self._seen.move_to_end(source)
            self._prune()

    def active(self) -> set[Hashable]:
        with self._lock:
            self._prune()
            return set(self._seen)

    def _prune(self) -> None:
        horizon = time.monotonic() - self.window_s
        while self._seen and next(iter(self._seen.values())) < horizon:
            self._seen.popitem(last=False)


@dataclass
class _Pending:
    item: Any
    key: Hashable
    source: Hashable
    arrived: float
    done: threading.Event = field(default_factory=threading.Event)
    result: BatchResult | None = None
    error: BaseException | None = None


class Batcher:
    """Runs submitted items in batches on a worker thread; ``batch_sizes`` counts the groups run.

    A window closes at the first of: ``max_batch`` requests waiting; ``wait_s`` after the oldest
    arrived or, if it queued during the previous forward pass, after that pass (the clients just
    answered are about to send again, so B closed-loop robots keep batches of B); every source of
    ``expected()`` (e.g. the sessions active in the last ``ACTIVE_S``) has a request waiting, so a
    lone robot never waits. ``max_batch = 1`` runs requests one at a time, in arrival order. A
    ``run_batch`` exception fails its group: alone, the request re-raises it; in a larger group
    each gets a ``RuntimeError`` naming the batch size and the exception's type (logged).
    """

    def __init__(
        self,
        name: str,
        run_batch: Callable[[Sequence[Any]], Sequence[Any]],
        max_batch: int = DEFAULT_MAX_BATCH,
        wait_s: float = DEFAULT_BATCH_WAIT_MS / 1e3,
        expected: Callable[[], set[Hashable]] | None = None,
    ) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if not wait_s >= 0:
            raise ValueError(f"wait_s must be >= 0, got {wait_s}")
        self.name = name
        self.max_batch = int(max_batch)
        self.wait_s = float(wait_s)
        self._run_batch = run_batch
        self._expected = expected
        self._queue: deque[_Pending] = deque()
        self._ready = threading.Condition()
        self._closed = False
        self._sizes: Counter[int] = Counter()
        self._worker = threading.Thread(target=self._work, name=f"homer-batch-{name}", daemon=True)
        self._worker.start()

    def submit(self, item: Any, key: Hashable = None, source: Hashable = None) -> BatchResult:
        """Run ``item`` in the next batch of its ``key``; blocks until its result is ready.
        ``source`` says who sent it (matched against ``expected``)."""
        pending = _Pending(item, key, source, time.monotonic())
        with self._ready:
            if self._closed:
                raise RuntimeError(f"the {self.name} batcher is closed")
            self._queue.append(pending)
            self._ready.notify()
        pending.done.wait()
        if pending.error is not None:
            raise pending.error
        assert pending.result is not None
        return pending.result

    def batch_sizes(self) -> dict[int, int]:
        """``{group size: groups run}`` so far."""
        with self._ready:
            return dict(self._sizes)

    def close(self) -> None:
        """Stop the worker once the queue is empty; later submissions raise."""
        with self._ready:
            self._closed = True
            self._ready.notify_all()
        self._worker.join(timeout=10)

    # -- the worker ------------------------------------------------------------------------------
    def _next_window(self) -> list[_Pending] | None:
        free = time.monotonic()
        with self._ready:
            while not self._queue and not self._closed:
                self._ready.wait()
            if not self._queue:
                return None
            # from when the oldest request arrived or, if it queued during the previous forward
            # pass, from now: the clients just answered are about to send their next requests
            deadline = max(self._queue[0].arrived, free) + self.wait_s
            while len(self._queue) < self.max_batch and not self._closed:
                if self._expected is not None and not self._expected() - {p.source for p in self._queue}:
                    break  # everyone expected is here already
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._ready.wait(remaining)
            return [self._queue.popleft() for _ in range(min(self.max_batch, len(self._queue)))]

    def _work(self) -> None:
        while self._run_next_window():
            pass

    def _run_next_window(self) -> bool:
        """Run the next window's groups; False once closed. (Its requests are not referenced
        after it returns, so an idle worker holds no request's inputs.)"""
        window = self._next_window()
        if window is None:
            return False
        groups: dict[Hashable, list[_Pending]] = {}
        for pending in window:
            groups.setdefault(pending.key, []).append(pending)
        for group in groups.values():
            self._run_group(group)
        return True

    def _run_group(self, group: list[_Pending]) -> None:
        started = time.perf_counter()
        try:
            values = list(self._run_batch([pending.item for pending in group]))
            if len(values) != len(group):
                raise RuntimeError(f"{self.name}: run_batch returned {len(values)} results for {len(group)} items")
        except BaseException as exc:  # every waiter must wake up, whatever went wrong
            if len(group) > 1:
                _LOGGER.exception("%s inference failed on a batch of %d", self.name, len(group))
            for pending in group:
                pending.error = (
                    exc
                    if len(group) == 1
                    else RuntimeError(f"{self.name} inference failed on a batch of {len(group)}: {type(exc).__name__}")
                )
                pending.done.set()
            with self._ready:
                self._sizes[len(group)] += 1
            return
        compute_s = time.perf_counter() - started
        with self._ready:
            self._sizes[len(group)] += 1
        for pending, value in zip(group, values):
            pending.result = BatchResult(value, len(group), compute_s)
            pending.done.set()
