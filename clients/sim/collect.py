"""``homer collect``: record scripted demonstrations with HoMeR annotations into a dataset.

Each attempt resets ``HomerEnv`` with the next scene seed (``--seed-start``, ``--seed-start + 1``,
...) and runs the task's scripted expert (``homer.clients.sim.expert``), whose own variety comes from
``np.random.default_rng([seed, EXPERT_STREAM])``. Every step is streamed into
``DatasetWriter`` (observation + action with its ``mode`` and ``segment``), the keypose segments
are added when the episode ends, and only successful episodes are committed; failed attempts
are discarded and counted. Attempts stop once ``--episodes`` successes are stored or after
``--max-attempts``.

Seeds: collection uses seeds from ``--seed-start`` (default 0) upward; evaluation uses the
held-out seeds from ``EVALUATION_SEED_START`` (100000) upward, and collection refuses to reach them.

Resuming: collecting into an existing dataset walks the same seeds, and a seed the dataset
already holds for this task and these task options is not recorded again; it counts towards
``--episodes``. So the same command run again after an interruption finishes the set (a kill
during episode 3 of 6, then a rerun: seeds 0..5, each once), and a finished command run again
records nothing. ``homer info`` reports any seed a dataset holds twice.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from homer.clients.sim.tasks import EVALUATION_SEED_START, TASK_NAMES

EXPERT_STREAM = 7  # second entropy word of the expert's generator: independent of the scene's stream


class _DiscardEpisode(Exception):
    """Raised inside the writer's episode block to drop a failed attempt."""


def parse_variant(items: list[str]) -> dict[str, Any]:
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


def recorded_seeds(path: str, task: str, options: dict[str, Any]) -> set[int]:
    """Seeds of the episodes of ``task`` with ``options`` already in the dataset at ``path`` (none if new)."""
    from homer_policy.data.store import open_dataset

    if not Path(path).exists():
        return set()
    return {
        episode.seed
        for episode in open_dataset(path)
        if episode.task == task and episode.attrs.get("task_options", {}) == options
    }


def collect(args: argparse.Namespace) -> int:
    import mujoco
    import numpy as np
    from homer.clients.sim.env import EnvConfig, HomerEnv
    from homer.clients.sim.expert import run_expert_episode
    from tqdm import tqdm

    from homer_policy.data.store import DatasetWriter

    options = parse_variant(args.variant)
    if args.target is not None:
        options["target"] = args.target
    max_attempts = args.max_attempts if args.max_attempts is not None else 3 * args.episodes + 10
    if args.episodes < 1 or max_attempts < 1 or args.seed_start < 0:
        print("error: --episodes and --max-attempts must be >= 1 and --seed-start >= 0", file=sys.stderr)
        return 2
    if args.seed_start + max_attempts > EVALUATION_SEED_START:
        print(
            f"error: seeds {args.seed_start}..{args.seed_start + max_attempts - 1} reach the held-out evaluation "
            f"seeds (>= {EVALUATION_SEED_START}); choose a lower --seed-start or fewer --max-attempts",
            file=sys.stderr,
        )
        return 2
    try:
        env = HomerEnv(
            args.task, EnvConfig(image_size=(args.image_size, args.image_size), num_points=args.num_points), **options
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    writer = DatasetWriter(
        args.out,
        cameras=env.config.cameras,
        image_size=env.config.image_size,
        control_hz=env.config.control_hz,
        num_points=env.config.num_points,
        metadata={"source": "homer collect (scripted experts)", "mujoco_version": mujoco.__version__},
    )
    task = env.task
    already = recorded_seeds(args.out, task.name, options)
    successes = attempts = 0
    skipped: list[int] = []
    failures: list[dict[str, Any]] = []
    progress = tqdm(total=args.episodes, desc=f"collect {task.name}", unit="episode")
    try:
        while successes < args.episodes and attempts < max_attempts:
            seed = args.seed_start + attempts
            attempts += 1
            if seed in already:
                skipped.append(seed)
                successes += 1
                progress.update(1)
                continue
            rng = np.random.default_rng([seed, EXPERT_STREAM])
            attrs = {"prompt": task.prompt(), "target_object": task.target_body, "task_options": options}
            try:
                with writer.episode(task=task.name, seed=seed, attrs=attrs) as recorder:
                    episode = run_expert_episode(env, seed, rng, on_step=recorder.add_step)
                    if not episode.success:
                        raise _DiscardEpisode(episode.failure)
                    for k in episode.keyposes:
                        recorder.add_keypose(
                            k.start_step, k.end_step, k.target_pose_world, k.gripper, k.salient_point_world
                        )
                    recorder.set_success(True)
            except _DiscardEpisode as exc:
                failures.append({"seed": seed, "reason": str(exc)})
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
        f"seeds {args.seed_start}..{args.seed_start + attempts - 1}; dataset {args.out}"
    )
    if skipped:
        print(f"  {len(skipped)} seeds already in the dataset, not recorded again: {_ranges(skipped)}")
    for failure in failures:
        print(f"  failed seed {failure['seed']}: {failure['reason']}")
    return 0 if successes >= args.episodes else 1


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
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", required=True, choices=TASK_NAMES, help="which simulated task to demonstrate")
    parser.add_argument("--episodes", type=int, default=20, help="successful episodes to store (default 20)")
    parser.add_argument(
        "--out",
        required=True,
        help="dataset directory (created, or resumed if it is a dataset: seeds it holds are skipped)",
    )
    parser.add_argument(
        "--seed-start", type=int, default=0, help="first scene seed; attempts use consecutive seeds (default 0)"
    )
    parser.add_argument("--image-size", type=int, default=128, help="square camera image side in pixels (default 128)")
    parser.add_argument("--num-points", type=int, default=1024, help="points per fused point cloud (default 1024)")
    parser.add_argument(
        "--target", choices=("green", "red"), default=None, help="cube_specified: which cube to lift (default green)"
    )
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a task option passed to make_task (repeatable), e.g. target=red",
    )
    parser.add_argument(
        "--max-attempts",
        type=int,
        default=None,
        help="give up after this many attempts (default 3 x episodes + 10)",
    )
    parser.set_defaults(func=collect)
