"""The 10 Hz teleoperation loop: messages in, targets to the sink, episodes to the dataset.

:meth:`TeleopSession.receive` runs on the server's event loop for every message: malformed ones
(:class:`~homer.clients.teleop.messages.MessageError`) and stale ones (a timestamp older than the
last accepted from the same device, or among the buttons) are dropped and counted, never reaching
the mapping; device messages move the mapping's targets at once; buttons wait for the next step.
:meth:`TeleopSession.tick`, every ``period_s``: apply the buttons in order, lift every finger if
no message came for ``silence_s`` (the robot holds its targets; the next touch starts afresh),
record the observation with the targets about to be sent, send them to the sink. ``latencies_s``
holds, for each message that moved a target, the time from its arrival to that step.

Recording: ``episode_started`` opens an episode in the ``DatasetWriter`` (task, scene seed, attrs
``{source: "teleop", annotated: False, control, prompt}``); every step until ``episode_ended`` is
recorded as mode ``dense``, segment 0, no keyposes; ``episode_ended`` commits it. ``reset_env``
(or :meth:`close`) while recording discards the episode through the writer's context manager,
then ``reset_env`` resets the scene with the next seed.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, Protocol

from homer.clients.teleop.mapping import PhoneMapping, Targets
from homer.clients.teleop.messages import MessageError, StateMessage, parse_message
from homer_client.vocabulary import Observation, ObsKey

from homer_policy.data.store import DatasetError, DatasetWriter, EpisodeRecorder

LOG = logging.getLogger(__name__)
STATE_DEVICE = ""  # the staleness key of the buttons (device ids are non-empty)
MAX_LOGGED_ERRORS = 100
LATENCY_SAMPLES = 10_000


class Sink(Protocol):
    """What the session drives: the simulator (``SimulatorSink``) or the robot (``RobotSink``)."""

    success: bool
    task_name: str
    prompt: str
    control: str

    def reset(self, seed: int) -> Observation: ...

    def observe(self) -> Observation: ...

    def step(self, targets: Targets) -> None: ...

    def close(self) -> None: ...


class EpisodeDiscarded(Exception):
    """Thrown into the writer's episode block to drop an unfinished episode."""


@dataclass(frozen=True)
class SessionConfig:
    period_s: float = 0.1
    silence_s: float = 0.25
    seed_start: int = 0


@dataclass
class SessionCounts:
    """What happened to the messages and control periods so far."""

    accepted: int = 0
    stale: int = 0
    malformed: int = 0
    silences: int = 0
    steps: int = 0
    missed_periods: int = 0
    episodes_recorded: int = 0
    recorded_steps: int = 0
    episodes_discarded: int = 0


class TeleopSession:
    """Connects the phone mapping (target source) to a sink and a dataset writer."""

    def __init__(
        self,
        sink: Sink,
        writer: DatasetWriter,
        config: SessionConfig = SessionConfig(),
        mapping: PhoneMapping | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.sink, self.writer, self.config = sink, writer, config
        self.mapping = mapping if mapping is not None else PhoneMapping()
        self.clock = clock
        self.counts = SessionCounts()
        self.latencies_s: collections.deque[float] = collections.deque(maxlen=LATENCY_SAMPLES)
        self.seed = config.seed_start
        self._lock = threading.Lock()
        self._last_timestamp_ms: dict[str, float] = {}
        self._logged_errors: set[str] = set()
        self._states: list[str] = []
        self._last_message_s = -float("inf")
        self._pending_arrivals_s: list[float] = []  # target-moving messages since the last step
        self._episode: AbstractContextManager[EpisodeRecorder] | None = None
        self._recorder: EpisodeRecorder | None = None
        self._obs: Observation | None = None  # the scene is built by the first tick, on the loop's thread
        self.ready = threading.Event()

    # Messages (the server's event loop) ------------------------------------------------------

    def receive(self, data: Any) -> None:
        """One Socket.IO ``message`` payload; never raises on bad input."""
        arrival_s = self.clock()
        try:
            message = parse_message(data)
        except MessageError as exc:
            with self._lock:
                self.counts.malformed += 1
                first = str(exc) not in self._logged_errors and len(self._logged_errors) < MAX_LOGGED_ERRORS
                self._logged_errors.add(str(exc))
            if first:
                LOG.warning("dropped a malformed teleop message (later ones like it are counted, not logged): %s", exc)
            return
        key = STATE_DEVICE if isinstance(message, StateMessage) else message.device_id
        with self._lock:
            if message.timestamp_ms < self._last_timestamp_ms.get(key, -float("inf")):
                self.counts.stale += 1
                return
            self._last_timestamp_ms[key] = message.timestamp_ms
            self.counts.accepted += 1
            if isinstance(message, StateMessage):
                self._states.append(message.state_update)
                return
            self._last_message_s = arrival_s
            if not self.mapping.initialized:
                return
            before = self.mapping.targets()
            self.mapping.process(message)
            if _moved(before, self.mapping.targets()):
                self._pending_arrivals_s.append(arrival_s)

    # Control (the loop's thread) -------------------------------------------------------------

    def tick(self) -> Targets:
        """One control period; returns the targets sent to the sink. The first builds the scene:
        the simulator's GL context belongs to the thread that ticks."""
        if self._obs is None:
            self._obs = self._reset_scene(self.seed)
            self.ready.set()
        else:
            self._obs = self.sink.observe()
        with self._lock:
            states, self._states = self._states, []
        for state in states:
            self._apply_state(state)
        with self._lock:
            now = self.clock()
            if self.mapping.primary is not None and now - self._last_message_s > self.config.silence_s:
                self.mapping.release()
                self.counts.silences += 1
            self.mapping.observe(self._obs[ObsKey.BASE_POSE])
            targets = self.mapping.targets()
            self.latencies_s.extend(now - arrival_s for arrival_s in self._pending_arrivals_s)
            self._pending_arrivals_s.clear()
        if self._recorder is not None:
            self._recorder.add_step(
                self._obs,
                {"ee_target_world": targets.ee_target_world, "gripper": targets.gripper, "mode": "dense", "segment": 0},
            )
        self.sink.step(targets)
        self.counts.steps += 1
        return targets

    def run(self, stop: threading.Event) -> None:
        """Tick every ``period_s`` until ``stop`` is set; a period that a step overran is counted as missed."""
        period = self.config.period_s
        deadline = self.clock()
        while not stop.is_set():
            self.tick()
            deadline += period
            now = self.clock()
            if now > deadline:
                missed = int((now - deadline) // period) + 1
                self.counts.missed_periods += missed
                deadline += missed * period
            stop.wait(max(0.0, deadline - self.clock()))

    @property
    def recording(self) -> bool:
        return self._recorder is not None

    def status(self) -> dict[str, Any]:
        """What the page shows: recording or not, the scene's seed, episodes recorded so far."""
        return {
            "recording": self._recorder is not None,
            "seed": self.seed,
            "episodes_recorded": self.counts.episodes_recorded,
            "task": self.sink.task_name,
        }

    @property
    def observation(self) -> Observation:
        """The latest observation (after the last step or reset)."""
        if self._obs is None:
            raise RuntimeError("the session has not ticked yet")
        return self._obs

    def targets(self) -> Targets:
        """The mapping's current targets (what the next step sends unless a message moves them)."""
        with self._lock:
            return self.mapping.targets()

    def _apply_state(self, state: str) -> None:
        if state == "episode_started" and self._recorder is None:
            attrs = {"source": "teleop", "annotated": False, "control": self.sink.control, "prompt": self.sink.prompt}
            self._episode = self.writer.episode(task=self.sink.task_name, seed=self.seed, attrs=attrs)
            self._recorder = self._episode.__enter__()
            LOG.info("episode started (%s, seed %d)", self.sink.task_name, self.seed)
        elif state == "episode_ended" and self._recorder is not None:
            self._finish_episode()
        elif state == "reset_env":
            self._discard_episode("the scene was reset before episode_ended")
            self._obs = self._reset_scene(self.seed + 1)

    def _finish_episode(self) -> None:
        assert self._episode is not None and self._recorder is not None
        episode, recorder = self._episode, self._recorder
        self._episode = self._recorder = None
        recorder.set_success(self.sink.success)
        try:
            episode.__exit__(None, None, None)  # commits
        except DatasetError as exc:
            self.counts.episodes_discarded += 1
            LOG.warning("episode not recorded: %s", exc)
            return
        self.counts.episodes_recorded += 1
        self.counts.recorded_steps += recorder.num_steps
        LOG.info("episode recorded: %d steps, success %s", recorder.num_steps, self.sink.success)

    def _discard_episode(self, reason: str) -> None:
        if self._episode is None:
            return
        episode = self._episode
        self._episode = self._recorder = None
        error = EpisodeDiscarded(reason)
        episode.__exit__(EpisodeDiscarded, error, error.__traceback__)  # the writer deletes it
        self.counts.episodes_discarded += 1
        LOG.info("episode discarded: %s", reason)

    def _reset_scene(self, seed: int) -> Observation:
        obs = self.sink.reset(seed)
        self.seed = seed
        with self._lock:
            self.mapping.reset(obs[ObsKey.EE_POSE_WORLD], obs[ObsKey.BASE_POSE], float(obs[ObsKey.GRIPPER_OPENING]))
            self._pending_arrivals_s.clear()
        return obs

    def close(self) -> None:
        """Discard an unfinished episode and close the sink."""
        self._discard_episode("teleop stopped before episode_ended")
        self.sink.close()


def _moved(before: Targets, after: Targets) -> bool:
    return bool(
        (before.ee_target_world != after.ee_target_world).any()
        or (before.base_target_world != after.base_target_world).any()
        or before.gripper != after.gripper
    )
