"""``homer collect``: record scripted demonstrations with HoMeR annotations into a dataset.

Attempt ``i`` runs the task's expert on scene seed ``seed_start + i``; only successes are stored.
Collecting into an existing dataset resumes: a seed it holds for the task and its options counts
towards ``episodes`` and is not recorded again.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Literal

import mujoco
import numpy as np
from homer.clients.sim import expert
from homer.clients.sim.expert_decoupled import STANDOFF_CHANGES_M, decoupled_plan
from homer.clients.sim.tasks import EVALUATION_SEED_START, TASK_NAMES
from homer_client.vocabulary import ControlForm
from tqdm import tqdm

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.data.store import DatasetWriter, open_dataset

EXPERT_STREAM = 7  # second entropy word of the expert's generator: independent of the scene's stream

TaskName = Literal[TASK_NAMES]  # type: ignore[valid-type]


@dataclass(frozen=True)
class CollectConfig:
    """What ``homer collect`` records, and where."""

    task: TaskName
    """which simulated task to demonstrate"""
    out: Path = field(metadata=option(metavar="DIR"))
    """dataset directory (created, or resumed: seeds it holds are skipped)"""
    episodes: int = 20
    """successful episodes to store"""
    seed_start: int = 0
    """first scene seed; attempts use consecutive seeds"""
    image_size: int = 128
    """square camera image side in pixels"""
    num_points: int = 1024
    """points per fused point cloud"""
    target: Literal["green", "red"] | None = None
    """cube_specified: which cube to lift (default green)"""
    variant: tuple[str, ...] = field(default=(), metadata=option(repeat=True, metavar="KEY=VALUE"))
    """a task option for make_task (repeatable), e.g. target=red"""
    max_attempts: int | None = None
    """give up after this many attempts (default 3 x episodes + 10)"""
    control: Literal["whole_body", "base_arm"] = "whole_body"
    """the experts' form: whole-body, or base + arm (park the base, then the arm alone)"""


class _DiscardEpisode(Exception):
    """Raised inside the writer's episode block to drop a failed attempt."""


def parse_variant(items: Sequence[str]) -> dict[str, Any]:
    """``["key=value", ...]`` -> task options; values are parsed as JSON when they can be (numbers, booleans)."""
    options: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--variant takes KEY=VALUE, got {item!r}")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def recorded_seeds(path: str | Path, task: str, options: dict[str, Any], control: str = "whole_body") -> set[int]:
    """Seeds of the episodes of ``task`` with ``options`` and ``control`` already in the dataset at
    ``path`` (none if new)."""
    if not Path(path).exists():
        return set()
    return {
        episode.seed
        for episode in open_dataset(path)
        if episode.task == task and episode.attrs.get("task_options", {}) == options and episode.control() == control
    }


def collect(config: CollectConfig) -> int:
    """Record ``config``'s demonstrations; 0 when ``episodes`` successes are stored, 1 if not, 2 on bad options."""
    # The simulator (WBC with mink's QP solvers, cameras) costs every ``homer`` command about 0.5 s to import.
    from homer.clients.sim.env import EnvConfig, HomerEnv

    options = parse_variant(config.variant)
    if config.target is not None:
        options["target"] = config.target
    max_attempts = config.max_attempts if config.max_attempts is not None else 3 * config.episodes + 10
    if config.episodes < 1 or max_attempts < 1 or config.seed_start < 0:
        print("error: --episodes and --max-attempts must be >= 1 and --seed-start >= 0", file=sys.stderr)
        return 2
    if config.seed_start + max_attempts > EVALUATION_SEED_START:
        print(
            f"error: seeds {config.seed_start}..{config.seed_start + max_attempts - 1} reach the held-out evaluation "
            f"seeds (>= {EVALUATION_SEED_START}); choose a lower --seed-start or fewer --max-attempts",
            file=sys.stderr,
        )
        return 2
    try:
        env = HomerEnv(
            config.task,
            EnvConfig(image_size=(config.image_size, config.image_size), num_points=config.num_points),
            **options,
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if config.control == "base_arm" and getattr(env.task, "view_keypose", False):
        # the decoupled expert parks the base for the plan's first keypose, the pre-grasp
        env.close()
        print(
            "error: view_keypose is an option of the whole-body door experts, not of --control base_arm",
            file=sys.stderr,
        )
        return 2
    writer = DatasetWriter(
        config.out,
        cameras=env.config.cameras,
        image_size=env.config.image_size,
        control_hz=env.config.control_hz,
        num_points=env.config.num_points,
        metadata={"source": "homer collect (scripted experts)", "mujoco_version": mujoco.__version__},
    )
    task = env.task
    already = recorded_seeds(config.out, task.name, options, config.control)
    successes = attempts = 0
    skipped: list[int] = []
    failures: list[dict[str, Any]] = []
    progress = tqdm(total=config.episodes, desc=f"collect {task.name}", unit="episode")
    try:
        while successes < config.episodes and attempts < max_attempts:
            seed = config.seed_start + attempts
            attempts += 1
            if seed in already:
                skipped.append(seed)
                successes += 1
                progress.update(1)
                continue
            attrs = {
                "prompt": task.prompt(),
                "target_object": task.target_body,
                "task_options": options,
                "control": config.control,
            }
            reasons = []
            # A decoupled expert whose arm alone falls short on a seed parks elsewhere and tries again.
            for change_m in STANDOFF_CHANGES_M if config.control == ControlForm.BASE_ARM else (None,):
                rng = np.random.default_rng([seed, EXPERT_STREAM])
                plan_fn = None if change_m is None else partial(decoupled_plan, standoff_change_m=change_m)
                extra = {} if change_m is None else {"base_standoff_change_m": change_m}
                try:
                    with writer.episode(task=task.name, seed=seed, attrs={**attrs, **extra}) as recorder:
                        episode = expert.run_expert_episode(env, seed, rng, on_step=recorder.add_step, plan_fn=plan_fn)
                        if not episode.success:
                            raise _DiscardEpisode(episode.failure)
                        for k in episode.keyposes:
                            recorder.add_keypose(
                                k.start_step, k.end_step, k.target_pose_world, k.gripper, k.salient_point_world
                            )
                        recorder.set_success(True)
                    break
                except _DiscardEpisode as exc:
                    reasons.append(str(exc) if change_m is None else f"{exc} (standoff {change_m:+.2f} m)")
            else:
                failures.append({"seed": seed, "reason": "; ".join(reasons)})
                progress.set_postfix(attempts=attempts, failed=len(failures))
                continue
            successes += 1
            progress.set_postfix(attempts=attempts, failed=len(failures), refresh=False)
            progress.update(1)
    finally:
        progress.close()
        env.close()
    failure_share = len(failures) / attempts if attempts else 0.0
    print(
        f"{task.name}: {successes}/{attempts} attempts succeeded (failure share {failure_share:.3f}); "
        f"seeds {config.seed_start}..{config.seed_start + attempts - 1}; dataset {config.out}"
    )
    if skipped:
        print(f"  {len(skipped)} seeds already in the dataset, not recorded again: {_ranges(skipped)}")
    for failure in failures:
        print(f"  failed seed {failure['seed']}: {failure['reason']}")
    return 0 if successes >= config.episodes else 1


def _ranges(seeds: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0..2, 5"``."""
    runs: list[list[int]] = []  # [first, last] of each run of consecutive seeds
    for seed in sorted(seeds):
        if runs and seed == runs[-1][1] + 1:
            runs[-1][1] = seed
        else:
            runs.append([seed, seed])
    return ", ".join(str(a) if a == b else f"{a}..{b}" for a, b in runs)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "collect",
        help="record scripted demonstrations (keypose/dense/terminate annotations) into a dataset",
        description="Record scripted demonstrations of a simulated task into a dataset. "
        "Run it again after an interruption to finish the set: seeds already recorded are skipped.",
        usage="%(prog)s --task TASK --out DIR [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, CollectConfig)
    parser.set_defaults(func=lambda args: collect(config_from_args(CollectConfig, args)))
