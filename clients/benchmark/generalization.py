"""``homer benchmark generalization``: the paper's Cube generalization table, end to end.

Four methods, all trained on the same ``--demos`` scripted ``cube`` demonstrations (one green
cube), evaluated on four Cube variants:

- **DP (WBC)**: the dense policy alone (``homer eval --dense-only``), trained on every step of
  the demonstrations (``homer train dense --all-steps``); run folder ``dense_all_steps``;
- **HoMeR**: keypose + dense; ``keypose`` and ``dense``;
- **HoMeR-Cond-NoAugs**: keypose trained ``--cond --no-augs`` + dense; ``keypose_cond_noaugs``, ``dense``;
- **HoMeR-Cond**: keypose trained ``--cond`` + dense; ``keypose_cond``, ``dense``.

Variants: ``cube``, ``cube_size`` (random box sizes), ``cube_distractor`` (three distractor
objects) and ``cube_specified_red`` (task ``cube_specified`` with ``target=red``: a green and a
red cube, the prompt names the red one -- a colour never seen in training). The Cond methods get
their salient point from a keypoint backend (``color`` by default) asked for the task's prompt
("green cube", "red cube").

Pipeline:

1. **Data**: ``--data`` must hold at least ``--demos`` ``cube`` demonstrations; missing ones are
   collected with ``homer collect``'s code (seeds after the existing ones).
2. **Prompted points**: if a run trains HoMeR-Cond on a keypoint backend's points (the ``cpu``
   preset's ``cond_point_prompted``), the dataset is annotated first with ``homer keypoints
   annotate``'s code and the ``--keypoint-backend`` the cells are evaluated with (kept if it
   already is; one annotated with another backend is refused), in-process, or with
   ``--remote`` through the cells' keypoint server (``--keypoints``).
3. **Training**: each run folder is trained with ``homer train``'s code on episodes
   ``0..demos-1``. A folder whose finished checkpoint has the same settings is reused; an
   interrupted one is resumed; one with other settings is refused (``--retrain`` replaces it).
   ``benchmark_run.json`` in each folder records the settings it was trained with.
4. **Evaluation**: ``--episodes`` episodes per (method, variant) cell with ``homer eval``'s code
   on the held-out seeds (``--seed-start``, default 100000). A crashing episode counts as a
   failure and its error is kept. Each finished cell is saved to ``generalization.json`` at
   once; with ``--reuse`` (default) a rerun skips cells whose settings and checkpoints are
   unchanged (in-process, torch's thread count too: it changes close episodes), so an
   interrupted benchmark continues where it stopped.
5. **Report**: ``generalization.md`` (this run, the paper's figures, and whether HoMeR-Cond
   reached the goal: at least 19, 17, 16, 17 of 20, one above the best paper figure per
   column), ``generalization.json`` (every episode) and ``generalization.png`` (bar chart).

``--remote``: episodes go through the WBC and keypoint servers at ``--wbc`` / ``--keypoints``
(``homer up``'s, or ``homer wbc serve`` + ``homer keypoints serve``); a policy server serves one
pair of checkpoints, so the benchmark starts its own ``homer policy serve`` per method on a free
port (DP (WBC) gets HoMeR's keypose checkpoint there, as the server requires one) and leaves any
other policy server alone. Remote cells are cached apart from in-process ones.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import math
import os
import shutil
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from homer.clients.benchmark.report import Table, bar_chart, markdown
from homer.clients.evaluate import finite_number_arg, gripper_threshold_arg, target_lead_arg, whole_number_arg

from homer_policy.agent import AgentConfig

PAPER_EPISODES = 20
STAMP_FILE = "benchmark_run.json"
RESULTS_FILE = "generalization.json"
TABLE_FILE = "generalization.md"
CHART_FILE = "generalization.png"
TRAIN_TASK = "cube"


@dataclass(frozen=True)
class Variant:
    name: str
    task: str
    target: str | None  # cube_specified's named cube
    label: str


@dataclass(frozen=True)
class Method:
    name: str
    label: str
    keypose_run: str | None  # None: the dense policy alone (DP (WBC))
    dense_run: str  # DP (WBC) learns every step of the demonstrations; HoMeR only the dense segments
    conditioned: bool
    paper: tuple[int, ...]  # the paper's successes out of 20, in VARIANTS order


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("cube", "cube", None, "Cube"),
        Variant("cube_size", "cube_size", None, "Cube (size)"),
        Variant("cube_distractor", "cube_distractor", None, "Cube (distractor)"),
        Variant("cube_specified_red", "cube_specified", "red", "Cube (red, novel colour)"),
    )
}
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("dp", "DP (WBC)", None, "dense_all_steps", False, (9, 6, 9, 6)),
        Method("homer", "HoMeR", "keypose", "dense", False, (18, 16, 4, 2)),
        Method("homer_cond_noaugs", "HoMeR-Cond-NoAugs", "keypose_cond_noaugs", "dense", True, (18, 12, 2, 2)),
        Method("homer_cond", "HoMeR-Cond", "keypose_cond", "dense", True, (16, 14, 15, 16)),
    )
}
GOAL_METHOD = "homer_cond"
GOAL = dict(zip(VARIANTS, (19, 17, 16, 17)))  # of 20: one above the best paper figure per column

# run folder -> ``homer train`` policy and flags
RUNS: dict[str, tuple[str, ...]] = {
    "dense": ("dense",),
    "dense_all_steps": ("dense", "--all-steps"),
    "keypose": ("keypose",),
    "keypose_cond_noaugs": ("keypose", "--cond", "--no-augs"),
    "keypose_cond": ("keypose", "--cond"),
}


class BenchmarkError(Exception):
    """Input or on-disk state the user has to change (exit code 2)."""


# -- arguments -------------------------------------------------------------------------------------
def _names(kind: str, table: dict[str, Any]) -> Callable[[str], list[str]]:
    """An argparse type for a comma-separated list of names from ``table``."""

    def parse(text: str) -> list[str]:
        names = [n.strip() for n in text.split(",") if n.strip()]
        unknown = [n for n in names if n not in table]
        if unknown or not names:
            raise argparse.ArgumentTypeError(
                f"unknown {kind} {', '.join(map(repr, unknown)) or '(none given)'}; choose from {','.join(table)}"
            )
        return list(dict.fromkeys(names))

    return parse


_positive = whole_number_arg(1)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from homer_policy.config import PRESETS

    parser.add_argument(
        "--data", default="data/cube", help="dataset of cube demonstrations (collected if missing; default data/cube)"
    )
    parser.add_argument(
        "--runs",
        default="runs/generalization",
        help="folder of the run folders dense/, dense_all_steps/, keypose/, keypose_cond_noaugs/, keypose_cond/",
    )
    parser.add_argument("--out", default="out/generalization", help="folder for generalization.md/.json/.png")
    parser.add_argument("--demos", type=_positive, default=20, help="cube demonstrations to train on (default 20)")
    parser.add_argument(
        "--episodes", type=_positive, default=20, help="evaluation episodes per (method, variant) cell (default 20)"
    )
    parser.add_argument(
        "--preset", choices=PRESETS, default="cpu", help="model and training sizes for every policy (default cpu)"
    )
    parser.add_argument(
        "--methods",
        type=_names("method", METHODS),
        default=list(METHODS),
        help=f"comma-separated methods (default {','.join(METHODS)})",
    )
    parser.add_argument(
        "--variants",
        type=_names("variant", VARIANTS),
        default=list(VARIANTS),
        help=f"comma-separated variants (default {','.join(VARIANTS)})",
    )
    parser.add_argument(
        "--seed-start",
        type=int,
        default=None,
        help="first evaluation seed (default: the held-out range, 100000); must not reach training seeds",
    )
    parser.add_argument(
        "--max-steps", type=_positive, default=None, help="cap episodes at N steps (default: the task's limit)"
    )
    parser.add_argument(
        "--gripper-threshold",
        type=gripper_threshold_arg,
        default=AgentConfig.gripper_threshold,
        help="homer eval's --gripper-threshold for every cell (default "
        f"{AgentConfig.gripper_threshold}; 'none': continuous gripper commands)",
    )
    parser.add_argument(
        "--gripper-latch",
        action=argparse.BooleanOptionalAction,
        default=AgentConfig.gripper_latch,
        help="homer eval's --gripper-latch for every cell (default: %(default)s)",
    )
    parser.add_argument(
        "--regrasps",
        type=whole_number_arg(0),
        default=AgentConfig.regrasps,
        help="homer eval's --regrasps for every cell: missed grasps retried per episode "
        "(default %(default)s; 0: none, as in the paper)",
    )
    parser.add_argument(
        "--regrasp-from-start",
        action=argparse.BooleanOptionalAction,
        default=AgentConfig.regrasp_from_start,
        help="homer eval's --regrasp-from-start for every cell (default: %(default)s)",
    )
    parser.add_argument(
        "--regrasp-turn-deg",
        type=finite_number_arg,
        default=math.degrees(AgentConfig.regrasp_turn_rad),
        help="homer eval's --regrasp-turn-deg for every cell (default %(default)s; 0: no turn)",
    )
    parser.add_argument(
        "--max-target-lead-m",
        type=target_lead_arg,
        default=AgentConfig.max_target_lead_m,
        help="homer eval's --max-target-lead-m for every cell (default %(default)s; 'none': no limit)",
    )
    reuse = parser.add_mutually_exclusive_group()
    reuse.add_argument(
        "--reuse",
        dest="reuse",
        action="store_true",
        default=True,
        help="reuse finished checkpoints and cached cells with the same settings, resume interrupted training (default)",
    )
    reuse.add_argument(
        "--retrain",
        dest="reuse",
        action="store_false",
        help="delete this benchmark's run folders and cached cells, then train and evaluate everything again",
    )
    parser.add_argument(
        "--no-collect", action="store_true", help="fail (exit 2) instead of collecting missing demonstrations"
    )
    parser.add_argument(
        "--salient-point",
        choices=("keypoints", "oracle"),
        default="keypoints",
        help="the Cond methods' conditioning point: a keypoint backend (default) or the true object centre",
    )
    parser.add_argument(
        "--keypoint-backend", default="color", help="keypoint backend for the salient point (default color)"
    )
    small = parser.add_argument_group("small runs (quick checks; defaults are the presets')")
    small.add_argument(
        "--steps", type=_positive, default=None, help="training steps of every policy (default: the preset's)"
    )
    small.add_argument(
        "--train-batch-size", type=_positive, default=None, help="training batch size (default: the preset's)"
    )
    small.add_argument(
        "--train-workers", type=int, default=None, help="DataLoader workers while training (default: the preset's)"
    )
    small.add_argument("--threads", type=int, default=0, help="torch CPU threads for training (0: torch's default)")
    small.add_argument(
        "--image-size",
        type=_positive,
        default=128,
        help="camera image side when collecting new data (default 128; evaluation uses the dataset's)",
    )
    remote = parser.add_argument_group("remote evaluation through the services")
    remote.add_argument(
        "--remote",
        action="store_true",
        help="evaluate through the WBC and keypoint servers (e.g. from `homer up`) and a policy server per method",
    )
    remote.add_argument("--wbc", default="127.0.0.1:50051", help="WBC service address")
    remote.add_argument("--keypoints", default="127.0.0.1:50052", help="keypoint server address")
    remote.add_argument("--token", default=None, help="shared-secret token for the services (or HOMER_TOKEN)")
    remote.add_argument("--timeout-s", type=float, default=10.0, help="deadline of each remote call")


def check_arguments(args: argparse.Namespace) -> None:
    from homer.clients.sim.tasks import EVALUATION_SEED_START

    if args.seed_start is not None and args.seed_start < EVALUATION_SEED_START:
        raise BenchmarkError(
            f"--seed-start {args.seed_start} is below the held-out evaluation seeds (>= {EVALUATION_SEED_START}); "
            "lower seeds are the training scenes"
        )
    if args.train_workers is not None and args.train_workers < 0:
        raise BenchmarkError(f"--train-workers must be >= 0, got {args.train_workers}")
    if args.timeout_s <= 0:
        raise BenchmarkError(f"--timeout-s must be positive, got {args.timeout_s}")


# -- 1. data ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DataInfo:
    path: Path
    episodes: int  # complete episodes in the store (training uses the first ``demos``)
    image_size: int
    seeds: list[int]


def _open_demos(path: Path, demos: int) -> Any:
    """The dataset at ``path`` (None if absent), checked to start with ``demos`` cube episodes."""
    from homer_policy.data.store import DatasetError, open_dataset

    if not path.exists():
        return None
    try:
        dataset = open_dataset(path)
    except DatasetError as exc:
        raise BenchmarkError(f"--data {path}: {exc}") from None
    for episode in list(dataset)[:demos]:
        if episode.task != TRAIN_TASK:
            raise BenchmarkError(
                f"--data {path}: episode {episode.name} is a {episode.task!r} demonstration; the benchmark trains on "
                f"{TRAIN_TASK!r} demonstrations only (choose another --data)"
            )
    return dataset


def ensure_data(args: argparse.Namespace) -> DataInfo:
    """``--demos`` cube demonstrations at ``--data``, collecting the missing ones."""
    from homer.clients.sim import collect as collect_cli

    path = Path(args.data)
    dataset = _open_demos(path, args.demos)
    have = len(dataset) if dataset is not None else 0
    next_seed = max(e.seed for e in dataset) + 1 if have else 0
    if have < args.demos:
        if args.no_collect:
            raise BenchmarkError(
                f"--data {path} holds {have} demonstrations, {args.demos} needed, and --no-collect forbids collecting "
                f"(run `homer collect --task {TRAIN_TASK} --episodes {args.demos - have} --seed-start {next_seed} --out {path}` "
                "or drop --no-collect)"
            )
        argv = [
            "collect",
            "--task",
            TRAIN_TASK,
            "--episodes",
            str(args.demos - have),
            "--out",
            str(path),
            "--seed-start",
            str(next_seed),
        ]
        if dataset is not None:
            argv += ["--image-size", str(dataset.meta.image_size[0]), "--num-points", str(dataset.meta.num_points)]
        else:
            argv += ["--image-size", str(args.image_size)]
        parser = argparse.ArgumentParser(prog="homer")
        collect_cli.register(parser.add_subparsers(dest="command"))
        collect_args = parser.parse_args(argv)
        code = collect_args.func(collect_args)
        dataset = _open_demos(path, args.demos)
        if code != 0 or dataset is None or len(dataset) < args.demos:
            raise RuntimeError(
                f"collecting {args.demos - have} cube demonstrations into {path} failed (exit code {code})"
            )
    assert dataset is not None
    return DataInfo(path, len(dataset), int(dataset.meta.image_size[0]), [e.seed for e in list(dataset)[: args.demos]])


# -- 2. training -----------------------------------------------------------------------------------
def _train_parser() -> argparse.ArgumentParser:
    from homer_policy.train import cli as train_cli

    parser = argparse.ArgumentParser(prog="homer")
    train_cli.register(parser.add_subparsers(dest="command"))
    return parser


def train_argv(run: str, args: argparse.Namespace, data: DataInfo) -> list[str]:
    """The ``homer train`` arguments of run folder ``run`` (what defines its weights)."""
    argv = [
        "train",
        *RUNS[run],
        "--data",
        str(data.path),
        "--out",
        str(Path(args.runs) / run),
        "--preset",
        args.preset,
        "--episodes",
        f"0-{args.demos - 1}",
    ]
    if args.steps is not None:
        argv += ["--steps", str(args.steps)]
    if args.train_batch_size is not None:
        argv += ["--batch-size", str(args.train_batch_size)]
    return argv


def _json_equal(a: Any, b: Any) -> bool:
    return json.loads(json.dumps(a)) == json.loads(json.dumps(b))


def run_state(run_dir: Path, stamp: dict[str, Any], train_args: argparse.Namespace) -> tuple[str, str]:
    """(``"reuse"`` | ``"resume"`` | ``"train"`` | ``"other"``, why) for a run folder."""
    from homer_policy.checkpoint import CONFIG_FILE, read_config
    from homer_policy.train.cli import build_configs
    from homer_policy.train.loop import latest_checkpoint

    if not run_dir.exists() or not any(run_dir.iterdir()):
        return "train", "no run yet"
    if not (run_dir / STAMP_FILE).is_file():
        return "other", f"{run_dir} holds files but no {STAMP_FILE}: it was not made by this benchmark"
    saved = json.loads((run_dir / STAMP_FILE).read_text())
    if not _json_equal(saved, stamp):
        changed = sorted(k for k in set(saved) | set(stamp) if not _json_equal(saved.get(k), stamp.get(k)))
        detail = "; ".join(f"{k}: {json.dumps(saved.get(k))} then, {json.dumps(stamp.get(k))} now" for k in changed)
        return "other", f"{run_dir} was trained with other settings ({detail})"
    model_cfg, train_cfg = build_configs(train_args)
    if (run_dir / CONFIG_FILE).is_file():
        meta = read_config(run_dir)
        # Compared as configs, not as JSON: a field added to the code since (at its default,
        # which is the behaviour before it existed) does not make a finished run "other".
        if (
            meta.get("preset") != train_args.preset
            or _stored_config(type(model_cfg), meta["model_config"]) != model_cfg
        ):
            return "other", f"{run_dir}'s checkpoint has another preset or model configuration than the code's now"
        changed = _changed_training(meta["train_config"], train_cfg)
        if changed:
            return "other", f"{run_dir} was trained with other settings than the preset's now ({', '.join(changed)})"
        if int(meta["step"]) >= train_cfg.steps:
            return "reuse", f"finished at step {meta['step']}"
    if latest_checkpoint(run_dir) is not None:
        return "resume", "interrupted"
    return "train", "interrupted before its first checkpoint"


def _changed_training(saved_json: dict[str, Any], now: Any) -> list[str]:
    """Train-config fields (a preset's step count, precision, layout...) in which a checkpoint's
    run differs from the code's now; how it was executed (threads, workers, logging) does not count."""
    from homer_policy.config import TrainConfig
    from homer_policy.train.loop import RESUMABLE_CHANGES

    saved = _stored_config(TrainConfig, saved_json)
    if saved is None:
        return ["a field the code no longer has"]
    execution = RESUMABLE_CHANGES - {"steps"}
    return [
        f.name
        for f in fields(TrainConfig)
        if f.name not in execution and getattr(saved, f.name) != getattr(now, f.name)
    ]


def _stored_config(cls: type, values: dict[str, Any]) -> Any:
    """The checkpoint's model config, or None if the code no longer has one of its fields."""
    from homer_policy.config import config_from_json

    try:
        return config_from_json(cls, values)
    except (TypeError, ValueError):
        return None


def _looks_like_run(run_dir: Path) -> bool:
    return any((run_dir / name).exists() for name in (STAMP_FILE, "config.json", "checkpoints", "metrics.jsonl"))


def runs_on_prompted_points(
    parser: argparse.ArgumentParser, args: argparse.Namespace, data: DataInfo, runs: Sequence[str]
) -> list[str]:
    """The runs whose keypose config trains on the dataset's prompted points."""
    from homer_policy.config import KeyposeConfig
    from homer_policy.train.cli import build_configs

    configs = {run: build_configs(parser.parse_args(train_argv(run, args, data)))[0] for run in runs}
    return [run for run, cfg in configs.items() if isinstance(cfg, KeyposeConfig) and cfg.cond_point_prompted]


def ensure_prompted_points(args: argparse.Namespace, data: DataInfo) -> str:
    """Annotate ``--data`` with ``--keypoint-backend``'s points unless it already is; the backend."""
    import grpc
    from homer.clients.evaluate import local_keypoint_locator
    from homer.clients.keypoints.annotate import ANNOTATION_GROUP, annotate_dataset, server_locator, summary
    from homer_client.channel import token_or_env

    from homer_policy.data.readers import PROMPTED_POINT_KEY
    from homer_policy.data.store import DatasetError, open_dataset

    backend = args.keypoint_backend
    episodes = list(open_dataset(data.path))
    have = {
        ep.group_attrs(ANNOTATION_GROUP).get("backend") if ep.get(PROMPTED_POINT_KEY) is not None else None
        for ep in episodes
    }
    if have == {backend}:
        return backend
    others = sorted(b for b in have if b not in (None, backend))
    if others:
        raise BenchmarkError(
            f"--data {data.path} has prompted points from the {others[0]!r} keypoint backend, and the cells use "
            f"{backend!r}; run `homer keypoints annotate --data {data.path} --backend {backend} --overwrite`"
        )
    where = f"the keypoint server at {args.keypoints}" if args.remote else "in-process"
    print(f"homer benchmark: annotating {data.path} with the {backend!r} keypoint backend ({where})", file=sys.stderr)
    client = None
    try:
        if args.remote:  # the cells' own keypoint server (MolMo's weights need not be here)
            from homer_client.keypoints import KeypointClient

            client = KeypointClient(
                args.keypoints,
                token=token_or_env(args.token),
                timeout_s=max(args.timeout_s, KeypointClient.default_timeout_s),
            )
            results = annotate_dataset(
                str(data.path), server_locator(client, backend), backend, server=args.keypoints, overwrite=True
            )
        else:
            results = annotate_dataset(str(data.path), local_keypoint_locator(backend), backend, overwrite=True)
    except (DatasetError, grpc.RpcError) as exc:
        raise BenchmarkError(
            f"annotating --data {data.path} with the {backend!r} keypoint backend ({where}): {exc}"
        ) from None
    finally:
        if client is not None:
            client.close()
    print(f"homer benchmark: prompted points {json.dumps(summary(results))}", file=sys.stderr)
    return backend


def ensure_runs(args: argparse.Namespace, data: DataInfo, runs: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Train, resume or reuse each run folder; returns ``{run: {path, step, fingerprint, ...}}``."""
    parser = _train_parser()
    prompted = runs_on_prompted_points(parser, args, data, runs)
    backend = ensure_prompted_points(args, data) if prompted else None
    out: dict[str, dict[str, Any]] = {}
    for run in runs:
        run_dir = Path(args.runs) / run
        argv = train_argv(run, args, data)
        stamp = {"train_argv": argv[1:], "data": str(data.path.resolve()), "seeds": data.seeds}
        if run in prompted:
            stamp["prompted_points"] = backend
        execution = [
            "--threads",
            str(args.threads),
            *(["--num-workers", str(args.train_workers)] if args.train_workers is not None else []),
        ]
        train_args = parser.parse_args(argv + execution)
        state, why = run_state(run_dir, stamp, train_args)
        if not args.reuse and state != "train":
            if run_dir.exists() and not _looks_like_run(run_dir):
                raise BenchmarkError(f"--retrain: {run_dir} does not look like a training run; refusing to delete it")
            shutil.rmtree(run_dir, ignore_errors=False)
            state, why = "train", "--retrain"
        if state == "other":
            raise BenchmarkError(f"{why}; pass --retrain to replace it, or choose another --runs")
        print(f"homer benchmark: {run}: {state} ({why})", file=sys.stderr)
        if state in ("train", "resume"):
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / STAMP_FILE).write_text(json.dumps(stamp, indent=2) + "\n")
            train_args = parser.parse_args(argv + execution + (["--resume"] if state == "resume" else []))
            code = train_args.func(train_args)
            if code != 0:
                raise RuntimeError(f"homer {' '.join(argv)} failed with exit code {code}")
        out[run] = run_record(run_dir)
    return out


def run_record(run_dir: Path) -> dict[str, Any]:
    """Identity of a finished run folder: its step, preset and the SHA-256 of its weights."""
    from homer_policy.checkpoint import MODEL_FILE, read_config

    meta = read_config(run_dir)
    digest = hashlib.sha256((run_dir / MODEL_FILE).read_bytes()).hexdigest()
    return {"path": str(run_dir), "step": int(meta["step"]), "preset": meta.get("preset", ""), "sha256": digest}


def runs_needed(methods: Sequence[str], remote: bool) -> list[str]:
    runs: list[str] = []
    for name in methods:
        for run in _policy_runs(METHODS[name], remote):
            if run not in runs:
                runs.append(run)
    return runs


# -- 3. evaluation ---------------------------------------------------------------------------------
def cell_name(method: str, variant: str) -> str:
    return f"{method}/{variant}"


def cell_key(
    method: str, variant: str, args: argparse.Namespace, data: DataInfo, runs: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """What a cell's episodes depend on; a cached cell is reused only when its key is equal."""
    import torch
    from homer.clients.sim.tasks import EVALUATION_SEED_START

    m = METHODS[method]
    return {
        "method": method,
        "variant": variant,
        "episodes": args.episodes,
        "seed_start": EVALUATION_SEED_START if args.seed_start is None else args.seed_start,
        "max_steps": args.max_steps,
        "image_size": data.image_size,
        "salient_point": args.salient_point if m.conditioned else "none",
        "keypoint_backend": args.keypoint_backend if m.conditioned and args.salient_point == "keypoints" else "",
        "remote": bool(args.remote),
        "gripper_threshold": args.gripper_threshold,
        "gripper_latch": args.gripper_latch,
        "regrasps": args.regrasps,
        "regrasp_from_start": args.regrasp_from_start,
        "regrasp_turn_deg": args.regrasp_turn_deg,
        "max_target_lead_m": args.max_target_lead_m,
        "checkpoints": {run: runs[run]["sha256"] for run in _policy_runs(m, args.remote)},
        # in-process, torch's thread count rounds the policies' arithmetic differently, and
        # close episodes go the other way: a cell is reused only at the same count
        "inference_threads": 0 if args.remote else torch.get_num_threads(),
    }


def _policy_runs(method: Method, remote: bool) -> list[str]:
    # the policy server needs a keypose checkpoint even for DP (WBC), which never asks it
    keypose = method.keypose_run or (METHODS["homer"].keypose_run if remote else None)
    return [r for r in (keypose, method.dense_run) if r is not None]


def eval_namespace(
    method: Method,
    variant: Variant,
    args: argparse.Namespace,
    data: DataInfo,
    runs: dict[str, dict[str, Any]],
    policy_server: str | None,
) -> argparse.Namespace:
    """``homer eval`` arguments of one cell, parsed by eval's own parser."""
    from homer.clients.evaluate import add_eval_arguments

    argv = [
        "--task",
        variant.task,
        "--episodes",
        str(args.episodes),
        "--image-size",
        str(data.image_size),
        "--label",
        method.label,
        "--keep-going",
    ]
    if not args.remote:  # remote: the cell's policy server holds the checkpoints
        argv += ["--dense", runs[method.dense_run]["path"]]
    if variant.target is not None:
        argv += ["--target", variant.target]
    if args.seed_start is not None:
        argv += ["--seed-start", str(args.seed_start)]
    if args.max_steps is not None:
        argv += ["--max-steps", str(args.max_steps)]
    argv += ["--gripper-threshold", "none" if args.gripper_threshold is None else repr(args.gripper_threshold)]
    argv += ["--gripper-latch" if args.gripper_latch else "--no-gripper-latch"]
    argv += ["--regrasps", str(args.regrasps)]
    argv += ["--regrasp-from-start" if args.regrasp_from_start else "--no-regrasp-from-start"]
    argv += ["--regrasp-turn-deg", repr(args.regrasp_turn_deg)]
    argv += ["--max-target-lead-m", "none" if args.max_target_lead_m is None else repr(args.max_target_lead_m)]
    if method.keypose_run is None:
        argv += ["--dense-only"]
    elif not args.remote:
        argv += ["--keypose", runs[method.keypose_run]["path"]]
    if method.conditioned:
        argv += ["--salient-point", args.salient_point, "--keypoint-backend", args.keypoint_backend]
    else:
        argv += ["--salient-point", "none"]
    if args.remote:
        assert policy_server is not None
        argv += [
            "--remote",
            "--wbc",
            args.wbc,
            "--keypoints",
            args.keypoints,
            "--policy-server",
            policy_server,
            "--keypoint-server-backend",
            args.keypoint_backend,
            "--timeout-s",
            str(args.timeout_s),
        ]
        if args.token:
            argv += ["--token", args.token]
    parser = argparse.ArgumentParser(prog="homer eval")
    add_eval_arguments(parser)
    return parser.parse_args(argv)


@contextmanager
def policy_server(method: Method, args: argparse.Namespace, runs: dict[str, dict[str, Any]]) -> Iterator[str | None]:
    """A ``homer policy serve`` for ``method``'s checkpoints with ``--remote``; None in-process."""
    if not args.remote:
        yield None
        return
    from homer.services.launcher import service_process
    from homer_client.channel import token_or_env

    keypose, dense = _policy_runs(method, remote=True)
    token = token_or_env(args.token)
    arguments = ["--keypose", runs[keypose]["path"], "--dense", runs[dense]["path"], "--device", "cpu"]
    with service_process("policy", arguments, token=token) as service:
        yield service.address


def load_results(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {}
    try:
        document = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BenchmarkError(f"{path} is not valid JSON ({exc}); delete it or pass --retrain") from None
    if document.get("benchmark") != "generalization":
        raise BenchmarkError(f"{path} is not a generalization benchmark result; choose another --out")
    return document


def write_json(path: Path, document: dict[str, Any]) -> None:
    """Write ``document`` atomically (a crash never leaves half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(document, indent=2) + "\n")
    os.replace(tmp, path)


def run_cells(
    args: argparse.Namespace,
    data: DataInfo,
    runs: dict[str, dict[str, Any]],
    document: dict[str, Any],
    results_path: Path,
) -> tuple[int, int]:
    """Evaluate every selected cell not cached with an equal key; returns (evaluated, reused)."""
    from homer.clients.evaluate import evaluate
    from homer.clients.sim.tasks import make_task
    from tqdm import tqdm

    cells: dict[str, Any] = document.setdefault("cells", {})
    evaluated = reused = 0
    bar = tqdm(total=len(args.methods) * len(args.variants), desc="generalization", unit="cell", file=sys.stderr)
    for method_name in args.methods:
        method = METHODS[method_name]
        todo = []
        for variant_name in args.variants:
            key = cell_key(method_name, variant_name, args, data, runs)
            cached = cells.get(cell_name(method_name, variant_name))
            if args.reuse and cached is not None and _json_equal(cached.get("key"), key):
                reused += 1
                bar.update(1)
            else:
                todo.append((VARIANTS[variant_name], key))
        if not todo:
            continue
        with policy_server(method, args, runs) as address:
            for variant, key in todo:
                bar.set_description(f"generalization {method.label} / {variant.label}")
                summary = evaluate(eval_namespace(method, variant, args, data, runs, address))[0]
                options = {"target": variant.target} if variant.target else {}
                cells[cell_name(method.name, variant.name)] = {
                    "key": key,
                    "method": method.name,
                    "variant": variant.name,
                    "task": variant.task,
                    "task_options": options,
                    "prompt": make_task(variant.task, **options).prompt(),
                    "successes": summary.successes,
                    "episodes": summary.episodes,
                    "success_rate": summary.success_rate,
                    "ci95": list(summary.ci95),
                    "mean_steps": summary.mean_steps,
                    "mean_step_ms": summary.mean_step_ms,
                    "errors": sum(1 for r in summary.results if r.error),
                    "software": summary.software,
                    "finished_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                    "results": [asdict(r) for r in summary.results],
                }
                write_json(results_path, document)
                evaluated += 1
                bar.update(1)
                bar.set_postfix(last=f"{summary.successes}/{summary.episodes}")
    bar.close()
    return evaluated, reused


# -- 4. report -------------------------------------------------------------------------------------
def build_table(args: argparse.Namespace, document: dict[str, Any]) -> Table:
    cells = document["cells"]
    methods = [(m, METHODS[m].label) for m in args.methods]
    variants = [(v, VARIANTS[v].label) for v in args.variants]
    successes = {m: {v: cells[cell_name(m, v)]["successes"] for v in args.variants} for m in args.methods}
    errors = {m: {v: cells[cell_name(m, v)]["errors"] for v in args.variants} for m in args.methods}
    paper = {m: dict(zip(VARIANTS, METHODS[m].paper)) for m in args.methods}
    notes = []
    crashed = [(m, v) for m in args.methods for v in args.variants if errors[m][v]]
    if crashed:
        m, v = crashed[0]
        first = next(r["error"] for r in cells[cell_name(m, v)]["results"] if r["error"])
        notes.append(
            f"{sum(errors[m][v] for m, v in crashed)} episode(s) crashed and count as failures "
            f"(first: {METHODS[m].label} on {VARIANTS[v].label}: `{first[:160]}`); see {RESULTS_FILE}."
        )
    return Table(methods, variants, args.episodes, successes, paper, PAPER_EPISODES, GOAL_METHOD, GOAL, errors, notes)


def describe(args: argparse.Namespace, document: dict[str, Any]) -> str:
    settings = document["settings"]
    seed_start = settings["seed_start"]
    where = "through the services (`--remote`)" if args.remote else "in-process"
    point = (
        f"the `{args.keypoint_backend}` keypoint backend"
        if args.salient_point == "keypoints"
        else "the true object centre (oracle)"
    )
    return (
        f"{args.episodes} episode{'s' if args.episodes != 1 else ''} per cell on the held-out seeds {seed_start}..{seed_start + args.episodes - 1}"
        + (f", at most {args.max_steps} steps each" if args.max_steps else "")
        + f"; every policy trained with preset `{args.preset}` on {args.demos} scripted `cube` demonstrations "
        f"(green cube only) from `{args.data}`; evaluation {where}; the Cond methods' salient point from {point}, "
        'prompted with the task\'s object ("green cube", "red cube").'
    )


def run(args: argparse.Namespace) -> int:
    from homer.clients.sim.tasks import EVALUATION_SEED_START

    try:
        check_arguments(args)
        out = Path(args.out)
        results_path = out / RESULTS_FILE
        document = load_results(results_path) if args.reuse else {}
        data = ensure_data(args)
        runs = ensure_runs(args, data, runs_needed(args.methods, args.remote))
    except BenchmarkError as exc:
        print(f"homer benchmark generalization: {exc}", file=sys.stderr)
        return 2
    document.update(
        benchmark="generalization",
        settings={
            "data": str(data.path),
            "episodes_in_data": data.episodes,
            "demos": args.demos,
            "train_seeds": data.seeds,
            "preset": args.preset,
            "episodes": args.episodes,
            "max_steps": args.max_steps,
            "seed_start": EVALUATION_SEED_START if args.seed_start is None else args.seed_start,
            "salient_point": args.salient_point,
            "keypoint_backend": args.keypoint_backend,
            "remote": bool(args.remote),
            "methods": args.methods,
            "variants": args.variants,
        },
        runs=runs,
        paper={
            "episodes": PAPER_EPISODES,
            "successes": {m.name: dict(zip(VARIANTS, m.paper)) for m in METHODS.values()},
        },
        goal={"method": GOAL_METHOD, "successes_of_20": GOAL},
    )
    document.setdefault("cells", {})
    evaluated, reused = run_cells(args, data, runs, document, results_path)
    table = build_table(args, document)
    document["goal"]["met"] = {v: table.goal_met(v) for v in args.variants}
    write_json(results_path, document)
    title = "HoMeR generalization on the Cube variants"
    text = markdown(table, title, describe(args, document))
    (out / TABLE_FILE).write_text(text)
    bar_chart(table, out / CHART_FILE, f"{title} ({args.episodes} episodes per cell, preset {args.preset})")
    print(text)
    print(
        f"homer benchmark generalization: {evaluated} cell(s) evaluated, {reused} reused; "
        f"wrote {out / TABLE_FILE}, {results_path}, {out / CHART_FILE}",
        file=sys.stderr,
    )
    return 0


def register_benchmark(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "generalization",
        help="train DP (WBC), HoMeR, HoMeR-Cond-NoAugs, HoMeR-Cond on cube demos and evaluate them on 4 Cube variants",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    parser.set_defaults(func=run)
