"""``homer eval``: the hybrid agent in the simulator on held-out seeds, in-process or ``--remote``.

Both run the same ``homer_policy.agent.HybridAgent`` (remote: through the three services), so they
give the same episodes for the same seeds; in-process, ``--workers N`` spreads them over processes
(:mod:`homer.clients.eval_workers`, by default one per core) and ``--ray ADDRESS`` over the machines
of a Ray cluster (:mod:`homer.clients.eval_ray`). Seeds, salient points, outputs, failures:
docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from homer.clients.eval_ray import map_on_ray
from homer.clients.eval_workers import WORKER_TORCH_THREADS, map_in_workers, worker_count
from homer.clients.remote import RemoteConfig, RemoteStack
from homer.clients.sim.tasks import EVALUATION_SEED_START, TASK_NAMES
from homer.clients.sim.video import compose_frame, default_font, open_video
from homer.clients.software import software_versions
from homer_client.channel import ServiceError
from homer_client.keypoints import first_point_world, observation_frames
from homer_client.vocabulary import ControlForm, ObsKey
from tqdm import tqdm

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_keypoints.backends import BackendOptions, BackendRegistry, Frame
from homer_keypoints.locate import locate
from homer_policy.agent import AgentConfig, HybridAgent
from homer_policy.checkpoint import load_policy  # torch loads with a checkpoint, not with this module
from homer_policy.decoupled_agent import DecoupledAgent

SalientSource = Literal["auto", "none", "oracle", "keypoints"]


def _task_name(text: str) -> str:
    if text not in TASK_NAMES:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(TASK_NAMES)}, got {text!r}")
    return text


@dataclass(frozen=True)
class EvalConfig:
    """What ``homer eval`` runs: episodes, checkpoints, salient points, the agent, the services."""

    task: str = field(metadata=option(parse=_task_name, metavar="TASK"))
    """simulated task: cube, cube_size, cube_distractor, cube_specified, ..."""
    target: str | None = field(default=None, metadata=option(metavar="COLOUR"))
    """cube_specified: the cube the episode names (green, red)"""
    episodes: int = field(default=20, metadata=option(metavar="N"))
    """number of episodes"""
    seed_start: int | None = field(default=None, metadata=option(metavar="SEED"))
    """first seed (default: the held-out range, 100000)"""
    max_steps: int | None = field(default=None, metadata=option(metavar="N"))
    """cap episodes at N steps (default: the task's limit)"""
    image_size: int = field(default=128, metadata=option(metavar="PX"))
    """camera image side in pixels"""
    policy: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """run folder holding keypose/ and dense/ checkpoints"""
    keypose: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """keypose checkpoint folder (overrides --policy)"""
    dense: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """dense checkpoint folder (overrides --policy)"""
    dense_only: bool = False
    """the DP (WBC) baseline: the dense policy alone"""
    execute_steps: int | None = field(default=None, metadata=option(metavar="N"))
    """dense actions per chunk (default: the checkpoint's; in-process)"""
    inference_samples: int | None = field(default=None, metadata=option(metavar="N"))
    """DDIM samples per dense chunk (default: the checkpoint's; in-process)"""
    salient_point: SalientSource = field(default="auto", metadata=option(metavar="SOURCE"))
    """keypoints, oracle or none; auto: keypoints for Cond"""
    keypoint_backend: str = field(default="color", metadata=option(metavar="NAME"))
    """in-process keypoint backend"""
    prompt: str | None = field(default=None, metadata=option(metavar="TEXT"))
    """object prompt for the keypoints (default: the task's)"""
    video_dir: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """write an MP4 per episode into this folder"""
    video_episodes: int = field(default=1_000_000, metadata=option(metavar="N"))
    """only the first N episodes get videos"""
    out: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """folder for results.json"""
    label: str | None = field(default=None, metadata=option(metavar="TEXT"))
    """name of the policy in the table"""
    keep_going: bool = False
    """count a crashing episode as a failure and go on"""
    json: bool = False
    """print the summary as JSON instead of a table"""
    workers: int = field(default=0, metadata=option(metavar="N"))
    """episode processes (--ray: actors); 0: all cores"""
    ray: str | None = field(default=None, metadata=option(metavar="ADDRESS"))
    """run the episodes on the Ray cluster at HOST:PORT (in-process only)"""
    agent: AgentConfig = field(default_factory=AgentConfig)
    remote: RemoteConfig = field(default_factory=RemoteConfig)


def parse_config(argv: Sequence[str]) -> EvalConfig:
    """The config ``homer eval <argv>`` runs (bad flags exit as the command does)."""
    parser = argparse.ArgumentParser(prog="homer eval")
    add_config_arguments(parser, EvalConfig)
    return config_from_args(EvalConfig, parser.parse_args(list(argv)))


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


def run_episode(
    env: Any,
    agent: Any,
    seed: int,
    on_reset: Callable[[int], None] | None = None,
    video_path: str | None = None,
    video_cameras: tuple[str, ...] = ("base1", "wrist"),
    max_steps: int | None = None,
) -> EpisodeResult:
    """One roll-out of ``agent`` in ``env`` from ``seed`` until success, terminate or the step cap."""
    obs = env.reset(seed)
    agent.reset()
    if on_reset is not None:
        on_reset(seed)
    start = time.perf_counter()
    success, steps, terminated = False, 0, False
    dense_start_offset_m: float | None = None
    writer = open_video(video_path, fps=10.0) if video_path else None
    font = default_font(1) if writer else None
    try:
        step_cap = env.task.max_steps if max_steps is None else min(max_steps, env.task.max_steps)
        while steps < step_cap:
            action, info = agent.act(obs)
            if writer is not None:
                views = [obs["rgb"][cam] for cam in video_cameras]
                writer.append_data(
                    compose_frame(
                        views, f"seed {seed} step {steps:3d}", info.mode, float(obs["gripper_opening"]), 1, font
                    )
                )
            if action is None:
                terminated = True
                break
            if dense_start_offset_m is None and info.mode == "dense":
                target_xy = env.task.target_point_world(env.model, env.data)[:2]
                dense_start_offset_m = float(np.hypot(*(np.asarray(obs[ObsKey.EE_POSE_WORLD][:2]) - target_xy)))
            action = dict(action, gripper=float(np.clip(action["gripper"], 0.0, 1.0)))
            obs, success, done, _ = env.step(action)
            steps += 1
            if success or done:
                break
    finally:
        if writer is not None:
            writer.close()
    target = env.task.target_point_world(env.model, env.data)
    return EpisodeResult(
        seed=seed,
        success=bool(success),
        steps=steps,
        terminated_by_policy=terminated,
        decisions=len(agent.decisions),
        salient_points=[
            [float(x) for x in d["salient_point"]] for d in agent.decisions if d.get("salient_point") is not None
        ],
        target_point_world=[float(x) for x in target],
        final_ee_pose_world=[float(x) for x in obs[ObsKey.EE_POSE_WORLD]],
        dense_start_offset_m=dense_start_offset_m,
        regrasps=int(getattr(agent, "regrasps", 0)),
        scene=env.task.describe(),
        wall_s=time.perf_counter() - start,
        video=video_path or "",
    )


# -- salient points --------------------------------------------------------------------------------
def oracle_salient_point(env: Any) -> Callable[[dict], np.ndarray]:
    """The true centre of the object the task names (an upper bound for HoMeR-Cond)."""
    return lambda obs: np.asarray(env.task.target_point_world(env.model, env.data), dtype=np.float64)


def keypoint_salient_point(
    locator: Callable[[str, dict], np.ndarray | None], prompt: str
) -> Callable[[dict], np.ndarray | None]:
    """Ask a keypoint backend for the prompt's object; ``None`` (no conditioning) if it finds nothing."""
    return lambda obs: locator(prompt, obs)


def local_keypoint_locator(backend_name: str = "color") -> Callable[[str, dict], np.ndarray | None]:
    """In-process keypoint backend on the observation's base cameras (same code as the server)."""
    backend = BackendRegistry([backend_name], BackendOptions()).get(backend_name)

    def _locate(prompt: str, obs: dict) -> np.ndarray | None:
        frames = [
            Frame(
                name=f["name"],
                rgb=f["rgb"],
                depth_m=f["depth"],
                intrinsics=f["intrinsics"],
                world_from_camera=f["world_from_camera"],
            )
            for f in observation_frames(obs)
        ]
        return first_point_world(locate(backend, prompt, frames).points)

    return _locate


# -- policies --------------------------------------------------------------------------------------
LOCAL_CHECKPOINT_FLAGS = (("--policy", "policy"), ("--keypose", "keypose"), ("--dense", "dense"))


def resolve_checkpoints(config: EvalConfig) -> tuple[str | None, str | None]:
    """(keypose dir, dense dir) from ``--policy DIR`` (DIR/keypose, DIR/dense) and the explicit flags.

    With ``--remote`` there are none: the policy server's checkpoints decide, and what the
    robot side needs of them (conditioned or not, cameras, execute steps) comes from its
    ``GetInfo``; a local checkpoint flag is refused rather than silently ignored.
    """
    if config.remote.remote:
        given = [flag for flag, name in LOCAL_CHECKPOINT_FLAGS if getattr(config, name) is not None]
        if given:
            raise ValueError(
                f"{', '.join(given)}: with --remote the policy server's checkpoints decide "
                "(homer policy serve --keypose/--dense); drop the local checkpoint flags"
            )
        return None, None
    keypose = str(config.keypose) if config.keypose is not None else None
    dense = str(config.dense) if config.dense is not None else None
    if config.policy is not None:
        root = Path(config.policy)
        keypose = keypose or (str(root / "keypose") if (root / "keypose").is_dir() else None)
        dense = dense or (str(root / "dense") if (root / "dense").is_dir() else None)
    if config.dense_only:
        if dense is None:
            raise ValueError("--dense-only needs a dense checkpoint (--dense DIR, or --policy DIR with DIR/dense)")
        return None, dense
    if keypose is None:
        raise ValueError(
            "no keypose checkpoint: pass --policy DIR (with DIR/keypose) or --keypose DIR, or --dense-only"
        )
    return keypose, dense


def evaluate(config: EvalConfig, remote: RemoteStack | None = None) -> list[EvalSummary]:
    """Evaluate as ``config`` says.

    With ``config.remote.remote``, ``remote`` may be a connected :class:`RemoteStack` to use
    instead of connecting from ``config.remote`` (it stays open: the caller closes it). The
    environment and a stack connected here are closed however the evaluation ends. In-process,
    ``config.workers`` > 1 runs the episodes on that many processes, and ``config.ray`` on the
    actors of a Ray cluster (:func:`_evaluate_in_workers`).
    """
    workers = resolve_workers(config)
    keypose_dir, dense_dir = resolve_checkpoints(config)
    overrides = [
        flag
        for flag, value in (
            ("--execute-steps", config.execute_steps),
            ("--inference-samples", config.inference_samples),
        )
        if value is not None
    ]
    if config.remote.remote and overrides:
        raise ValueError(
            f"{', '.join(overrides)}: in-process only; with --remote the policy server's dense checkpoint "
            "decides (its config.json's model_config)"
        )
    if workers > 1 or config.ray is not None:
        return [_evaluate_in_workers(keypose_dir, dense_dir, config, workers)]
    owns_remote = False
    if not config.remote.remote:
        remote = None
    elif remote is None:
        remote = RemoteStack.connect(config.remote, keypoints=config.salient_point in ("auto", "keypoints"))
        owns_remote = True
    try:
        env = make_env(config, remote)
    except BaseException:
        if owns_remote:
            remote.close()
        raise
    try:
        runner = prepare_runner(env, remote, keypose_dir, dense_dir, config)
        results: list[EpisodeResult] = []
        bar = tqdm(range(config.episodes), desc=f"eval {config.task}", unit="episode", file=sys.stderr)
        for i in bar:
            results.append(runner.episode(i))
            bar.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}")
        return [summarize(_task_label(config), runner.label, results)]
    finally:
        env.close()
        if owns_remote:
            remote.close()


def resolve_workers(config: EvalConfig) -> int:
    """The processes ``config``'s episodes run on: ``--workers`` (0: the cores available), at most
    one per episode; one with ``--remote``, whose episodes run one after another. With ``--ray``
    the Ray actors asked for, as given (0: the cluster's CPUs, known once connected)."""
    if config.workers < 0:
        raise ValueError(f"--workers {config.workers}: expected a whole number >= 0 (0: the cores available)")
    if config.remote.remote:
        if config.ray is not None:
            raise ValueError("--ray: in-process only; with --remote the services run the policies")
        if config.workers > 1:
            raise ValueError("--workers: in-process only; with --remote the episodes run one after another")
        return 1
    if config.ray is not None:
        if config.video_dir is not None:
            raise ValueError("--video-dir: not with --ray, whose episodes run on the cluster's machines")
        return config.workers
    return worker_count(config.workers, config.episodes)


def make_env(config: EvalConfig, remote: RemoteStack | None) -> Any:
    """The simulated task ``config`` names, its whole-body control through ``remote`` if given."""
    # the simulator (MuJoCo rendering) loads where an evaluation runs, not with `homer --help`
    from homer.clients.sim.env import EnvConfig, HomerEnv

    task_options = {"target": config.target} if config.target else {}
    env_kwargs: dict[str, Any] = {"wbc_factory": remote.wbc_factory} if remote is not None else {}
    size = (config.image_size, config.image_size)
    return HomerEnv(config.task, EnvConfig(image_size=size), **env_kwargs, **task_options)


@dataclass
class EpisodeRunner:
    """An evaluation's agent, prepared in its environment: runs the evaluation's episode ``i``."""

    env: Any
    agent: HybridAgent
    on_reset: Callable[[int], None]
    config: EvalConfig
    label: str  # the policy's name in the table

    def episode(self, i: int) -> EpisodeResult:
        """Episode ``i`` (seed ``seed_start + i``); with ``keep_going`` a crash is a failed episode."""
        config = self.config
        seed = (EVALUATION_SEED_START if config.seed_start is None else config.seed_start) + i
        video = None
        if config.video_dir is not None and i < config.video_episodes:
            video = str(Path(config.video_dir) / f"{config.task}_seed{seed}.mp4")
        try:
            return run_episode(self.env, self.agent, seed, self.on_reset, video, max_steps=config.max_steps)
        except Exception as exc:  # an episode that crashes is a failure with its reason, not a lost run
            if not config.keep_going:
                raise
            return EpisodeResult(
                seed=seed,
                success=False,
                steps=0,
                terminated_by_policy=False,
                decisions=0,
                error=f"{type(exc).__name__}: {exc}",
            )


def prepare_runner(
    env: Any, remote: RemoteStack | None, keypose_dir: str | None, dense_dir: str | None, config: EvalConfig
) -> EpisodeRunner:
    """The policies (local checkpoints, or ``remote``'s services), salient points and agent of
    :func:`evaluate` in the environment it made."""
    prompt = config.prompt or env.task.prompt()

    control = ControlForm.WHOLE_BODY
    if remote is not None:
        keypose, dense = (None if config.dense_only else remote.keypose), remote.dense
        conditioned, cameras, execute_steps = remote.conditioned, remote.cameras, remote.execute_steps
        on_reset = lambda seed: remote.reset(prompt, seed)  # noqa: E731
    else:
        keypose = load_policy(keypose_dir) if keypose_dir else None
        dense = load_policy(dense_dir) if dense_dir else None
        control = checkpoints_control(keypose, dense)
        if dense is not None:
            dense.set_inference(config.execute_steps, config.inference_samples)
        conditioned = bool(keypose is not None and keypose.config.conditioned)
        cameras = tuple(dense.config.cameras) if dense is not None else ("base1", "base2", "wrist")
        execute_steps = dense.config.execute_steps if dense is not None else AgentConfig.execute_steps

        def on_reset(seed: int) -> None:
            if dense is not None:
                dense.generator.manual_seed(seed)

    source = config.salient_point
    if source == "auto":
        source = "keypoints" if conditioned else "none"
    salient_fn = None
    if source == "oracle":
        salient_fn = oracle_salient_point(env)
    elif source == "keypoints":
        locator = remote.locate if remote is not None else local_keypoint_locator(config.keypoint_backend)
        salient_fn = keypoint_salient_point(locator, prompt)

    agent_config = dataclasses.replace(
        config.agent,
        cameras=tuple(cameras),
        execute_steps=execute_steps,
        start_mode="dense" if config.dense_only else "keypose",
    )
    agent_class = DecoupledAgent if control is ControlForm.BASE_ARM else HybridAgent
    agent = agent_class(keypose, dense, agent_config, salient_point_fn=salient_fn)
    if remote is not None:
        remote.solve_ahead_with(agent.upcoming_target if config.remote.solve_ahead else None)
    label = config.label or _default_label(conditioned, source, config.dense_only, control)
    return EpisodeRunner(env=env, agent=agent, on_reset=on_reset, config=config, label=label)


def checkpoints_control(keypose: Any, dense: Any) -> ControlForm:
    """The control form the loaded policies were trained for (``ValueError`` where they differ)."""
    forms = {
        name: ControlForm.parse(policy.config.control)
        for name, policy in (("keypose", keypose), ("dense", dense))
        if policy is not None
    }
    if len(set(forms.values())) > 1:
        raise ValueError(
            f"the keypose checkpoint is {forms['keypose']} and the dense one {forms['dense']}: "
            "pair checkpoints trained on one control form"
        )
    return next(iter(forms.values()), ControlForm.WHOLE_BODY)


def _evaluate_in_workers(
    keypose_dir: str | None, dense_dir: str | None, config: EvalConfig, workers: int
) -> EvalSummary:
    """The in-process episodes of :func:`evaluate` on ``workers`` processes, or with ``config.ray``
    on that many Ray actors (0: the cluster's CPUs), in seed order."""
    bar = tqdm(total=config.episodes, desc=f"eval {config.task}", unit="episode", file=sys.stderr)
    done: list[EpisodeResult] = []

    def on_result(item: tuple[str, EpisodeResult]) -> None:
        done.append(item[1])
        bar.set_postfix(success=f"{sum(r.success for r in done)}/{len(done)}", refresh=False)
        bar.update()

    try:
        episodes = (_episode_in_worker, config.episodes, workers, on_result)
        if config.ray is not None:  # the checkpoints travel by content: the cluster cannot read these paths
            items = map_on_ray(config.ray, _prepare_in_worker, (keypose_dir, dense_dir), (config,), *episodes)
        else:
            items = map_in_workers(_prepare_in_worker, (keypose_dir, dense_dir, config), *episodes)
    finally:
        bar.close()
    summary = summarize(_task_label(config), items[0][0], [result for _, result in items])
    return dataclasses.replace(summary, software={**summary.software, "torch_threads": WORKER_TORCH_THREADS})


def _prepare_in_worker(keypose_dir: str | None, dense_dir: str | None, config: EvalConfig) -> EpisodeRunner:
    """A worker's environment and agent, made once for the episodes it runs."""
    env = make_env(config, None)
    return prepare_runner(env, None, keypose_dir, dense_dir, config)


def _episode_in_worker(runner: EpisodeRunner, i: int) -> tuple[str, EpisodeResult]:
    """A worker's episode ``i``, with the policy's label (the parent has no agent to ask)."""
    return runner.label, runner.episode(i)


def _task_label(config: EvalConfig) -> str:
    """The task's name in the summary (with its target cube, if named)."""
    return config.task + (f"[{config.target}]" if config.target else "")


def _default_label(conditioned: bool, source: str, dense_only: bool, control: ControlForm) -> str:
    control_label = "B+A" if control is ControlForm.BASE_ARM else "WBC"
    if dense_only:
        return f"DP ({control_label})"
    name = "HoMeR-Cond" if conditioned else "HoMeR"
    if control is ControlForm.BASE_ARM:
        name += " (B+A)"
    return f"{name} ({source})" if conditioned else name


def write_results(summaries: list[EvalSummary], out: str) -> Path:
    path = Path(out) / "results.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([asdict(s) for s in summaries], indent=2))
    return path


def _run(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(EvalConfig, args)
        summaries = evaluate(config)
    except ValueError as exc:
        print(f"homer eval: {exc}", file=sys.stderr)
        return 2
    except ServiceError as exc:  # a service down past the retry deadline, or refusing a call
        print(f"homer eval: {exc}", file=sys.stderr)
        return 1
    if config.out is not None:
        write_results(summaries, config.out)
    if config.json:
        print(json.dumps([{k: v for k, v in asdict(s).items() if k != "results"} for s in summaries], indent=2))
    else:
        print(TABLE_HEADER)
        for summary in summaries:
            print(summary.table_row())
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="evaluate a policy in simulation (in-process or --remote)",
        usage="homer eval --task TASK [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, EvalConfig)
    parser.set_defaults(func=_run)
