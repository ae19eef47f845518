"""An evaluation's results: each episode's :class:`EpisodeResult`, their :class:`EvalSummary`
(successes with a 95 % Wilson interval) and ``results.json``."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from homer.clients.software import software_versions


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (well behaved at 0/n and n/n)."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    terminated_by_policy: bool
    decisions: int
    salient_points: list[list[float]] = field(default_factory=list)
    target_point_world: list[float] = field(default_factory=list)
    final_ee_pose_world: list[float] = field(default_factory=list)
    # Horizontal distance (m) from the end effector to the target point when the agent first acts
    # in dense mode, i.e. how close the keypose hand-off left it; None if it never did.
    dense_start_offset_m: float | None = None
    # Where the end effector was when the agent first commanded the gripper closed: its offset
    # (m) from the target point along the task's target axes (a door's handle: x out of the door,
    # z along the bar; a cube's own axes); None if it never closed.
    grasp_offset_target_m: list[float] | None = None
    expert_steps: int = 0  # steps the task's expert drove before handing over (``--handoff expert``)
    regrasps: int = 0  # missed grasps the agent backed off from and retried (``AgentConfig.regrasps``)
    scene: dict = field(default_factory=dict)  # the task's sampled scene (``Task.describe()``)
    wall_s: float = 0.0
    error: str = ""
    video: str = ""


@dataclass
class EvalSummary:
    task: str
    label: str
    episodes: int
    successes: int
    success_rate: float
    ci95: tuple[float, float]
    mean_steps: float
    mean_step_ms: float
    results: list[EpisodeResult]
    software: dict = field(default_factory=dict)  # what ran it (``homer.clients.software.software_versions``)

    def table_row(self) -> str:
        lo, hi = self.ci95
        return (
            f"| {self.task} | {self.label} | {self.successes}/{self.episodes} | {100 * self.success_rate:.0f}% "
            f"| [{100 * lo:.0f}%, {100 * hi:.0f}%] | {self.mean_steps:.1f} |"
        )


TABLE_HEADER = "| task | policy | successes | rate | 95% CI | mean length |\n|---|---|---|---|---|---|"


def summarize(task: str, label: str, results: list[EpisodeResult]) -> EvalSummary:
    successes = sum(r.success for r in results)
    steps = [r.steps for r in results] or [0]
    total_steps = max(1, sum(r.steps for r in results))
    return EvalSummary(
        task=task,
        label=label,
        episodes=len(results),
        successes=successes,
        success_rate=successes / max(1, len(results)),
        ci95=wilson_interval(successes, len(results)),
        mean_steps=float(np.mean(steps)),
        mean_step_ms=1000.0 * sum(r.wall_s for r in results) / total_steps,
        results=results,
        software=software_versions(),
    )


def write_results(summaries: list[EvalSummary], out: str) -> Path:
    path = Path(out) / "results.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([asdict(s) for s in summaries], indent=2))
    return path
