"""The control loop on the robot's laptop: observe -> ``HybridAgent.act`` -> ``Track``, one period at a time.

Period ``k`` spans ``[t0 + k P, t0 + (k + 1) P)`` and starts with its observation; a period whose
``Track`` went out only in a later period is *missed* (counted, as are the ones in between), and the
next step runs in the period after the one the ``Track`` went out in. A dense chunk that answers
``n`` whole periods after its period began loses its first ``n`` actions (:class:`LateChunkTrimmer`):
they were meant for periods already past. Every end (terminate, the step cap, an operator's stop, an
error such as a stale frame) calls ``Stop``, so the robot holds; the episode is then recorded.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from homer.clients.robot.observe import RobotObserver, TimedObservation
from homer_client.vocabulary import PolicyMode
from homer_client.wbc import RobotState, TrackResult

from homer_policy.agent import DensePredictor, HybridAgent
from homer_policy.data.store import DatasetWriter, EpisodeRecorder

_LOGGER = logging.getLogger(__name__)


class RobotWbc(Protocol):
    """What the loop needs of ``homer_client.wbc.WbcClient``."""

    def start_episode(self, episode_id: str, reset: bool = False, timeout_s: float = 60.0) -> RobotState: ...

    def track(
        self, episode_id: str, position: Any, quaternion: Any, gripper: float, mode: str = ...
    ) -> TrackResult: ...

    def stop(self, reason: str = "") -> RobotState: ...

    def measure(self) -> RobotState: ...


@dataclass(frozen=True)
class TrimmedChunk:
    """A dense chunk less its late actions (the fields the agent reads of ``DenseChunk``)."""

    actions: np.ndarray
    modes: np.ndarray
    delta_quaternions: np.ndarray | None


class LateChunkTrimmer:
    """A ``DensePredictor`` that drops the actions of the periods a chunk arrived too late for.

    The loop sets ``period_start_s`` before each ``act``. An answer ``n = floor((now - period_start_s) /
    period_s)`` periods late keeps actions ``[min(n, E - 1), E)`` of the chunk (``E``: the actions
    executed per chunk), so the agent executes only those still ahead.
    """

    def __init__(self, dense: DensePredictor, period_s: float, execute_steps: int) -> None:
        self.dense, self.period_s, self.execute_steps = dense, period_s, max(int(execute_steps), 1)
        self.period_start_s = time.monotonic()
        self.drops: list[int] = []  # actions dropped from each late chunk

    @property
    def late_chunks(self) -> int:
        return len(self.drops)

    @property
    def trimmed_actions(self) -> int:
        return sum(self.drops)

    def predict(self, images: np.ndarray, proprio: np.ndarray) -> Any:
        chunk = self.dense.predict(images, proprio)
        late = int(math.floor((time.monotonic() - self.period_start_s) / self.period_s))
        if late <= 0:
            return chunk
        end = min(self.execute_steps, len(chunk.actions))
        start = min(late, end - 1)
        self.drops.append(start)
        _LOGGER.warning("dense chunk %d period(s) late: dropped its first %d action(s)", late, start)
        quaternions = getattr(chunk, "delta_quaternions", None)
        return TrimmedChunk(
            actions=np.asarray(chunk.actions)[start:end],
            modes=np.asarray(chunk.modes)[start:end],
            delta_quaternions=None if quaternions is None else np.asarray(quaternions)[start:end],
        )


@dataclass
class RunReport:
    """How an episode on the robot went."""

    episode_id: str
    ended: str = ""  # terminated, max_steps, stopped, error
    error: str = ""
    steps: int = 0  # Tracks sent
    missed_periods: int = 0
    late_chunks: int = 0
    trimmed_actions: int = 0
    decisions: int = 0
    salient_points: list[list[float]] = field(default_factory=list)
    wall_s: float = 0.0
    held: bool = False  # Stop answered: the robot holds
    recorded: str = ""  # the dataset folder, where one was written


@dataclass(frozen=True)
class LoopStep:
    """One period as it ran: the observation, the command sent and the agent's mode (kept for the record)."""

    obs: dict
    action: dict  # ee_target_world (7,), gripper
    mode: str  # the agent's step mode (a PolicyMode, or "regrasp")
    decision: bool
    keypose: dict | None  # the keypose decision made this step, if any
    observed_s: float  # monotonic time of the observation
    frame_age_s: float  # the oldest frame's age then


class EpisodeLog:
    """Writes the episode's steps (frames, proprioception, commanded target, mode) and keypose segments."""

    def __init__(self, recorder: EpisodeRecorder) -> None:
        self.recorder = recorder
        self.segment = -1
        self._last_mode: str | None = None
        self._keypose: tuple[int, np.ndarray, float, np.ndarray] | None = None

    def add(self, obs: dict, action: dict, mode: str, decision: bool, keypose: dict | None) -> None:
        """One step; ``keypose``: the agent's keypose decision made at this step, if any."""
        policy_mode = PolicyMode.KEYPOSE.value if mode == "regrasp" else PolicyMode.parse(mode).value
        step = self.recorder.num_steps
        if decision or self._last_mode != mode:
            self.segment += 1
            self._close_keypose(step)
            if keypose is not None:
                target = np.asarray(keypose["target"], np.float64)
                salient = keypose.get("salient_point")
                salient = (
                    target[:3] if salient is None else np.asarray(salient, np.float64)
                )  # unconditioned: the target
                self._keypose = (step, target, float(action["gripper"]), salient)
        self._last_mode = mode
        self.recorder.add_step(obs, {**action, "mode": policy_mode, "segment": self.segment})

    def _close_keypose(self, end_step: int) -> None:
        if self._keypose is not None and end_step > self._keypose[0]:
            start, target, gripper, salient = self._keypose
            self.recorder.add_keypose(start, end_step, target, gripper, salient)
        self._keypose = None

    def finish(self) -> None:
        self._close_keypose(self.recorder.num_steps)


class RobotLoop:
    """One episode of ``agent`` on the robot through ``wbc``, observed by ``observer``."""

    def __init__(
        self,
        wbc: RobotWbc,
        observer: RobotObserver,
        agent: HybridAgent,
        control_hz: float = 10.0,
        trimmer: LateChunkTrimmer | None = None,
    ) -> None:
        self.wbc, self.observer, self.agent, self.trimmer = wbc, observer, agent, trimmer
        self.period_s = 1.0 / control_hz
        self.stop_requested = threading.Event()
        self.stop_reason = ""

    def request_stop(self, reason: str = "operator stop") -> None:
        """Ask the loop to stop at the next period (the signal handlers call this)."""
        self.stop_reason = self.stop_reason or reason
        self.stop_requested.set()

    def run(
        self, episode_id: str, max_steps: int, reset: bool = True, writer: DatasetWriter | None = None, task: str = ""
    ) -> RunReport:
        """Start the episode, run it to its end, hold the robot, record it into ``writer`` (if any)."""
        report = RunReport(episode_id)
        self.agent.reset()
        steps: list[LoopStep] = []
        start_s = time.monotonic()
        try:
            measured = self.wbc.start_episode(episode_id, reset=reset)
            self.observer.start_episode(measured)
            report.ended = self._periods(episode_id, measured, max_steps, report, steps)
        except Exception as exc:  # a stale frame, a camera or service failure: hold and say why
            report.ended, report.error = "error", f"{type(exc).__name__}: {exc}"
            _LOGGER.error("episode %s: %s; holding the robot", episode_id, report.error)
        finally:
            report.held = self._hold(report.ended or "interrupted")
        report.wall_s = time.monotonic() - start_s
        report.decisions = len(self.agent.decisions)
        report.salient_points = [
            [float(x) for x in d["salient_point"]] for d in self.agent.decisions if d.get("salient_point") is not None
        ]
        if self.trimmer is not None:
            report.late_chunks, report.trimmed_actions = self.trimmer.late_chunks, self.trimmer.trimmed_actions
        if writer is not None and steps:
            self._record(writer, task or "robot", report, steps)
        return report

    def _periods(
        self, episode_id: str, measured: RobotState, max_steps: int, report: RunReport, steps: list[LoopStep]
    ) -> str:
        t0 = time.monotonic()
        k = 0
        while report.steps < max_steps:
            if self.stop_requested.wait(max(0.0, t0 + k * self.period_s - time.monotonic())):
                return "stopped"
            if self.trimmer is not None:
                self.trimmer.period_start_s = t0 + k * self.period_s
            if report.steps:  # StartEpisode's state is fresh for the first period; later ones measure anew
                measured = self.wbc.measure()
            timed: TimedObservation = self.observer.observe(measured, report.steps)
            action, info = self.agent.act(timed.obs)
            if action is None:
                return "terminated"
            if self.stop_requested.is_set():  # the operator stopped while the agent decided
                return "stopped"
            target = np.asarray(action["ee_target_world"], np.float64)
            gripper = float(np.clip(action["gripper"], 0.0, 1.0))
            self.wbc.track(episode_id, target[:3], target[3:], gripper)
            keypose = None
            if info.decision and info.mode == PolicyMode.KEYPOSE and self.agent.decisions:
                keypose = dict(self.agent.decisions[-1])
            action = {"ee_target_world": target, "gripper": gripper}
            age_s = max(timed.frame_ages_s.values(), default=0.0)
            steps.append(LoopStep(timed.obs, action, str(info.mode), info.decision, keypose, timed.timestamp_s, age_s))
            report.steps += 1
            now_index = int(math.floor((time.monotonic() - t0) / self.period_s))
            report.missed_periods += max(0, now_index - k)  # periods k .. now_index - 1 got no Track in time
            k = max(k, now_index) + 1
        return "max_steps"

    def _hold(self, reason: str) -> bool:
        try:
            self.wbc.stop(reason=f"homer run: {reason}")
            return True
        except Exception as exc:  # the WBC's watchdog holds the robot without Tracks anyway
            _LOGGER.error("Stop failed (%s: %s); the WBC's watchdog holds the robot", type(exc).__name__, exc)
            return False

    def _record(self, writer: DatasetWriter, task: str, report: RunReport, steps: list[LoopStep]) -> None:
        """The episode into ``writer``; its attrs add how it ran (each step's observation time from the
        first, s, and oldest frame age, s)."""
        attrs = {
            "episode_id": report.episode_id,
            "ended": report.ended,
            "error": report.error,
            "missed_periods": report.missed_periods,
            "trimmed_actions": report.trimmed_actions,
            "robot": "tidybot",
            "observed_at_s": [step.observed_s - steps[0].observed_s for step in steps],
            "frame_age_s": [step.frame_age_s for step in steps],
            "salient_points": report.salient_points,
        }
        with writer.episode(task, 0, attrs) as recorder:
            log = EpisodeLog(recorder)
            for step in steps:
                log.add(step.obs, step.action, step.mode, step.decision, step.keypose)
            log.finish()
        report.recorded = str(writer.path)
