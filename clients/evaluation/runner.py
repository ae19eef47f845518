"""An evaluation's environment and agent: the policies from local checkpoints or from the
services, the salient-point source, and the agent their control form needs (whole-body or B+A)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from homer.clients.evaluation.config import EvalConfig
from homer.clients.evaluation.episode import run_episode
from homer.clients.evaluation.results import EpisodeResult
from homer.clients.evaluation.salient import keypoint_salient_point, local_keypoint_locator, oracle_salient_point
from homer.clients.remote import RemoteStack
from homer.clients.sim.tasks import EVALUATION_SEED_START
from homer_client.vocabulary import ControlForm

from homer_policy.agent import AgentConfig, HybridAgent
from homer_policy.checkpoint import load_policy  # torch loads with a checkpoint, not with this module
from homer_policy.decoupled_agent import DecoupledAgent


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
            return run_episode(
                self.env, self.agent, seed, self.on_reset, video, max_steps=config.max_steps, handoff=config.handoff
            )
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
        control = remote.control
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
    if config.label is None and config.handoff == "expert":
        label += ", expert hand-off"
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


def _default_label(conditioned: bool, source: str, dense_only: bool, control: ControlForm) -> str:
    control_label = "B+A" if control is ControlForm.BASE_ARM else "WBC"
    if dense_only:
        return f"DP ({control_label})"
    name = "HoMeR-Cond" if conditioned else "HoMeR"
    if control is ControlForm.BASE_ARM:
        name += " (B+A)"
    return f"{name} ({source})" if conditioned else name
