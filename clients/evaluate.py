"""``homer eval``: run the hybrid agent in the simulator on held-out seeds and report success.

In-process (default) the keypose and dense checkpoints are loaded here and every end-effector
target goes to the in-process whole-body controller. With ``--remote`` the same loop runs
through the three services: observations to the policy server, prompt + frames to the
keypoint server (HoMeR-Cond), end-effector targets to the WBC service — the agent logic
(:class:`homer_policy.agent.HybridAgent`) is the same object either way, so both modes give
the same episodes for the same seeds and checkpoints.

Seeds: episode ``i`` uses seed ``seed_start + i`` with ``seed_start`` defaulting to
``homer.clients.sim.tasks.EVALUATION_SEED_START`` (100000), a range collection never reaches. The
dense policy's sampling noise is re-seeded with the episode seed, so a run is reproducible.

Salient points for HoMeR-Cond (``--salient-point``): ``keypoints`` asks a keypoint backend
("point to the <prompt>"; in-process ``color`` by default, or the keypoint server with
``--remote``), ``oracle`` uses the true centre of the object the task names, ``none`` gives no
point (the conditioned model then predicts saliency itself).

Output: a success table (successes / episodes with a 95 % Wilson interval, mean episode length),
``results.json`` under ``--out``, and one MP4 per episode with ``--video-dir``.

Failures of the services (``--remote``): a call to a service that is down is retried until
``--retry-deadline-s``, then fails with a message naming the service and its address
(``homer_client.channel.ServiceError``). Without ``--keep-going`` the command stops and exits with
code 1 and that message; with it the episode is recorded as failed with the message in its
``error`` field and the next episode starts. A restarted policy server's lost session is
started again with the episode's seed (``--lost-session reset``, the default) or ends the
episode (``--lost-session raise``); see ``homer.clients.remote``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from homer_policy.agent import AgentConfig  # numpy only

SALIENT_SOURCES = ("auto", "none", "oracle", "keypoints")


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
    from homer.clients.software import software_versions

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
    from homer.clients.sim.video import compose_frame, default_font, open_video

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
                dense_start_offset_m = float(np.hypot(*(np.asarray(obs["ee_pose_world"][:2]) - target_xy)))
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
        final_ee_pose_world=[float(x) for x in obs["ee_pose_world"]],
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
    locate: Callable[[str, dict], np.ndarray | None], prompt: str
) -> Callable[[dict], np.ndarray | None]:
    """Ask a keypoint backend for the prompt's object; ``None`` (no conditioning) if it finds nothing."""
    return lambda obs: locate(prompt, obs)


def local_keypoint_locator(backend_name: str = "color") -> Callable[[str, dict], np.ndarray | None]:
    """In-process keypoint backend on the observation's base cameras (same code as the server)."""
    from homer_client.keypoints import first_point_world, observation_frames

    from homer_keypoints.backends import BackendOptions, BackendRegistry, Frame
    from homer_keypoints.locate import locate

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


def resolve_checkpoints(args: argparse.Namespace) -> tuple[str | None, str | None]:
    """(keypose dir, dense dir) from ``--policy DIR`` (DIR/keypose, DIR/dense) and the explicit flags.

    With ``--remote`` there are none: the policy server's checkpoints decide, and what the
    robot side needs of them (conditioned or not, cameras, execute steps) comes from its
    ``GetInfo``; a local checkpoint flag is refused rather than silently ignored.
    """
    if args.remote:
        given = [flag for flag, name in LOCAL_CHECKPOINT_FLAGS if getattr(args, name)]
        if given:
            raise ValueError(
                f"{', '.join(given)}: with --remote the policy server's checkpoints decide "
                "(homer policy serve --keypose/--dense); drop the local checkpoint flags"
            )
        return None, None
    keypose, dense = args.keypose, args.dense
    if args.policy:
        root = Path(args.policy)
        keypose = keypose or (str(root / "keypose") if (root / "keypose").is_dir() else None)
        dense = dense or (str(root / "dense") if (root / "dense").is_dir() else None)
    if args.dense_only:
        if dense is None:
            raise ValueError("--dense-only needs a dense checkpoint (--dense DIR, or --policy DIR with DIR/dense)")
        return None, dense
    if keypose is None:
        raise ValueError(
            "no keypose checkpoint: pass --policy DIR (with DIR/keypose) or --keypose DIR, or --dense-only"
        )
    return keypose, dense


def evaluate(args: argparse.Namespace, remote: Any = None) -> list[EvalSummary]:
    """Evaluate as ``args`` (the ``homer eval`` flags) say.

    With ``--remote``, ``remote`` may be a connected ``homer.clients.remote.RemoteStack`` to use
    instead of connecting from the flags (it stays open: the caller closes it). The environment
    and a stack connected here are closed however the evaluation ends.
    """
    from homer.clients.sim.env import EnvConfig, HomerEnv

    keypose_dir, dense_dir = resolve_checkpoints(args)
    overrides = [
        flag
        for flag, value in (("--execute-steps", args.execute_steps), ("--inference-samples", args.inference_samples))
        if value is not None
    ]
    if args.remote and overrides:
        raise ValueError(
            f"{', '.join(overrides)}: in-process only; with --remote the policy server's dense checkpoint "
            "decides (its config.json's model_config)"
        )
    task_options = {"target": args.target} if args.target else {}
    size = (args.image_size, args.image_size)
    env_kwargs: dict[str, Any] = {}
    owns_remote = False
    if not args.remote:
        remote = None
    elif remote is None:
        from homer.clients.remote import RemoteStack

        remote = RemoteStack.connect(args)
        owns_remote = True
    if remote is not None:
        env_kwargs["wbc_factory"] = remote.wbc_factory
    try:
        env = HomerEnv(args.task, EnvConfig(image_size=size), **env_kwargs, **task_options)
    except BaseException:
        if owns_remote:
            remote.close()
        raise
    try:
        return [_evaluate_in(env, remote, keypose_dir, dense_dir, args)]
    finally:
        env.close()
        if owns_remote:
            remote.close()


def _evaluate_in(
    env: Any, remote: Any, keypose_dir: str | None, dense_dir: str | None, args: argparse.Namespace
) -> EvalSummary:
    """The episodes of :func:`evaluate` in the environment it made."""
    from homer.clients.sim.tasks import EVALUATION_SEED_START
    from tqdm import tqdm

    from homer_policy.agent import AgentConfig, HybridAgent

    prompt = args.prompt or env.task.prompt()

    if remote is not None:
        keypose, dense = (None if args.dense_only else remote.keypose), remote.dense
        conditioned, cameras, execute_steps = remote.conditioned, remote.cameras, remote.execute_steps
        on_reset = lambda seed: remote.reset(prompt, seed)  # noqa: E731
    else:
        from homer_policy.checkpoint import load_policy

        keypose = load_policy(keypose_dir) if keypose_dir else None
        dense = load_policy(dense_dir) if dense_dir else None
        if dense is not None:
            dense.set_inference(args.execute_steps, args.inference_samples)
        conditioned = bool(keypose is not None and keypose.config.conditioned)
        cameras = tuple(dense.config.cameras) if dense is not None else ("base1", "base2", "wrist")
        execute_steps = dense.config.execute_steps if dense is not None else AgentConfig.execute_steps

        def on_reset(seed: int) -> None:
            if dense is not None:
                dense.generator.manual_seed(seed)

    source = args.salient_point
    if source == "auto":
        source = "keypoints" if conditioned else "none"
    salient_fn = None
    if source == "oracle":
        salient_fn = oracle_salient_point(env)
    elif source == "keypoints":
        locator = remote.locate if remote is not None else local_keypoint_locator(args.keypoint_backend)
        salient_fn = keypoint_salient_point(locator, prompt)

    agent = HybridAgent(
        keypose,
        dense,
        AgentConfig(
            cameras=cameras,
            execute_steps=execute_steps,
            start_mode="dense" if args.dense_only else "keypose",
            gripper_threshold=args.gripper_threshold,
            gripper_latch=args.gripper_latch,
            regrasps=args.regrasps,
            regrasp_from_start=args.regrasp_from_start,
            regrasp_turn_rad=math.radians(args.regrasp_turn_deg),
            max_target_lead_m=args.max_target_lead_m,
        ),
        salient_point_fn=salient_fn,
    )
    if remote is not None:
        remote.solve_ahead_with(agent.upcoming_target if args.solve_ahead else None)
    seed_start = EVALUATION_SEED_START if args.seed_start is None else args.seed_start
    label = args.label or _default_label(keypose_dir, dense_dir, conditioned, source, args)
    results: list[EpisodeResult] = []
    bar = tqdm(range(args.episodes), desc=f"eval {args.task}", unit="episode", file=sys.stderr)
    for i in bar:
        seed = seed_start + i
        video = None
        if args.video_dir and i < args.video_episodes:
            video = str(Path(args.video_dir) / f"{args.task}_seed{seed}.mp4")
        try:
            result = run_episode(env, agent, seed, on_reset, video, max_steps=args.max_steps)
        except Exception as exc:  # an episode that crashes is a failure with its reason, not a lost run
            if not args.keep_going:
                raise
            result = EpisodeResult(
                seed=seed,
                success=False,
                steps=0,
                terminated_by_policy=False,
                decisions=0,
                error=f"{type(exc).__name__}: {exc}",
            )
        results.append(result)
        bar.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}")
    return summarize(args.task + (f"[{args.target}]" if args.target else ""), label, results)


def _default_label(
    keypose_dir: str | None, dense_dir: str | None, conditioned: bool, source: str, args: argparse.Namespace
) -> str:
    if args.dense_only:
        return "DP (WBC)"
    name = "HoMeR-Cond" if conditioned else "HoMeR"
    return f"{name} ({source})" if conditioned else name


def write_results(summaries: list[EvalSummary], out: str) -> Path:
    path = Path(out) / "results.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([asdict(s) for s in summaries], indent=2))
    return path


def _finite_float(text: str, expected: str) -> float:
    """``text`` as a finite float, else an argparse error: "expected <expected>, got <text>"."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return value


def gripper_threshold_arg(text: str) -> float | None:
    """``--gripper-threshold``: a number, or ``none`` for continuous gripper commands."""
    return None if text.lower() == "none" else _finite_float(text, "a finite number or 'none'")


def finite_number_arg(text: str) -> float:
    """An argparse ``type``: a finite number, else a message saying so."""
    return _finite_float(text, "a finite number")


def target_lead_arg(text: str) -> float | None:
    """``--max-target-lead-m``: a distance in metres > 0, or ``none`` for no limit."""
    if text.lower() == "none":
        return None
    expected = "a finite distance in metres > 0 or 'none'"
    value = _finite_float(text, expected)
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return value


def whole_number_arg(minimum: int) -> Callable[[str], int]:
    """An argparse ``type``: a whole number ``>= minimum``, else a message saying so."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {value}")
        return value

    return parse


def add_eval_arguments(parser: argparse.ArgumentParser) -> None:
    from homer.clients.sim.tasks import TASK_NAMES

    parser.add_argument("--task", required=True, choices=TASK_NAMES, help="simulated task to evaluate on")
    parser.add_argument("--target", default=None, help="cube_specified: which cube the episode names (green, red)")
    parser.add_argument("--episodes", type=int, default=20, help="number of episodes (default 20)")
    parser.add_argument("--seed-start", type=int, default=None, help="first seed (default: the held-out range, 100000)")
    parser.add_argument("--policy", default=None, help="run folder holding keypose/ and dense/ checkpoints")
    parser.add_argument("--keypose", default=None, help="keypose checkpoint folder (overrides --policy)")
    parser.add_argument("--dense", default=None, help="dense checkpoint folder (overrides --policy)")
    parser.add_argument("--dense-only", action="store_true", help="the DP (WBC) baseline: the dense policy alone")
    parser.add_argument(
        "--execute-steps",
        type=int,
        default=None,
        help="dense actions executed per chunk (default: the checkpoint's; in-process only)",
    )
    parser.add_argument(
        "--inference-samples",
        type=int,
        default=None,
        help="DDIM samples averaged into each dense chunk (default: the checkpoint's; in-process only)",
    )
    parser.add_argument(
        "--salient-point",
        choices=SALIENT_SOURCES,
        default="auto",
        help="HoMeR-Cond's conditioning point: keypoints (default for Cond), oracle, or none",
    )
    parser.add_argument("--keypoint-backend", default="color", help="in-process keypoint backend (default: color)")
    parser.add_argument("--prompt", default=None, help="object prompt for the keypoint backend (default: the task's)")
    parser.add_argument(
        "--max-steps", type=int, default=None, help="cap episodes at N steps (default: the task's limit)"
    )
    parser.add_argument("--image-size", type=int, default=128, help="camera image side in pixels (default 128)")
    parser.add_argument("--video-dir", default=None, help="write an MP4 per episode into this folder")
    parser.add_argument("--video-episodes", type=int, default=1_000_000, help="only the first N episodes get videos")
    parser.add_argument("--out", default=None, help="folder for results.json")
    parser.add_argument("--label", default=None, help="name of the policy in the table")
    parser.add_argument("--keep-going", action="store_true", help="count a crashing episode as a failure and go on")
    parser.add_argument(
        "--gripper-threshold",
        type=gripper_threshold_arg,
        default=AgentConfig.gripper_threshold,
        help="gripper commands are closed (1) above this predicted value, open (0) below "
        f"(default {AgentConfig.gripper_threshold}); 'none' sends the predicted value itself",
    )
    parser.add_argument(
        "--gripper-latch",
        action=argparse.BooleanOptionalAction,
        default=AgentConfig.gripper_latch,
        help="a closed gripper stays closed through dense chunks that end closed "
        "(default: %(default)s; see AgentConfig.gripper_latch)",
    )
    parser.add_argument(
        "--regrasps",
        type=whole_number_arg(0),
        default=AgentConfig.regrasps,
        help="missed grasps (the fingers closed on nothing) the agent backs off from and retries per "
        "episode (default %(default)s; 0: none, as in the paper's agent; see AgentConfig.regrasps)",
    )
    parser.add_argument(
        "--regrasp-from-start",
        action=argparse.BooleanOptionalAction,
        default=AgentConfig.regrasp_from_start,
        help="a back-off returns to the episode's start pose before the next decision "
        "(default: %(default)s; --no-regrasp-from-start: it stops 5 cm above the miss)",
    )
    parser.add_argument(
        "--regrasp-turn-deg",
        type=finite_number_arg,
        default=math.degrees(AgentConfig.regrasp_turn_rad),
        help="every second retry turns a top-down grasp's jaws by this many degrees about the vertical "
        "(default %(default)s; 0: every retry repeats the approach; see AgentConfig.regrasp_turn_rad)",
    )
    parser.add_argument(
        "--max-target-lead-m",
        type=target_lead_arg,
        default=AgentConfig.max_target_lead_m,
        help="dense targets are kept within this distance (m) of the measured end effector "
        "(default %(default)s; 'none': no limit; see AgentConfig.max_target_lead_m)",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON instead of a table")
    remote = parser.add_argument_group("remote evaluation through the services")
    remote.add_argument("--remote", action="store_true", help="use the WBC, policy and keypoint servers")
    remote.add_argument("--wbc", default="127.0.0.1:50051", help="WBC service address")
    remote.add_argument("--policy-server", default="127.0.0.1:50053", help="policy server address")
    remote.add_argument("--keypoints", default="127.0.0.1:50052", help="keypoint server address")
    remote.add_argument(
        "--keypoint-server-backend", default="", help="backend the keypoint server should use ('' = its default)"
    )
    remote.add_argument("--token", default=None, help="shared-secret token for the services (or HOMER_TOKEN)")
    remote.add_argument(
        "--timeout-s", type=float, default=10.0, help="deadline of each remote call attempt, s (default 10)"
    )
    remote.add_argument(
        "--retry-deadline-s",
        type=float,
        default=10.0,
        help="keep retrying a service that is down for this long before the episode fails, s (default 10)",
    )
    remote.add_argument(
        "--solve-ahead",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="send the next step's Solve as soon as its target is known (inside a dense chunk, "
        "and on a keypose's way once the physics has stepped) while the simulation runs "
        "(same answers, the round trip hidden behind it; default on)",
    )
    remote.add_argument(
        "--lost-session",
        choices=("reset", "raise"),
        default="reset",
        help="a restarted policy server lost the episode's session: reset it with the same seed "
        "and carry on (default), or end the episode with the error",
    )
    remote.add_argument(
        "--image-format",
        choices=("auto", "png", "raw", "jpeg"),
        default="auto",
        help="how camera frames travel to the servers: auto (default: raw to a server on this "
        "machine, png to others), png or raw (both lossless), jpeg (smallest, lossy)",
    )


def _run(args: argparse.Namespace) -> int:
    from homer_client.channel import ServiceError

    try:
        summaries = evaluate(args)
    except ValueError as exc:
        print(f"homer eval: {exc}", file=sys.stderr)
        return 2
    except ServiceError as exc:  # a service down past the retry deadline, or refusing a call
        print(f"homer eval: {exc}", file=sys.stderr)
        return 1
    if args.out:
        write_results(summaries, args.out)
    if args.json:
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
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_eval_arguments(parser)
    parser.set_defaults(func=_run)
