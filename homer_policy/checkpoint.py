"""Policy checkpoints: safetensors weights + a JSON description, never pickle.

A checkpoint is a directory: ``model.safetensors`` (the weights to run, EMA after training),
``config.json`` (format, policy, preset, typed model and train configs, normalisation statistics,
dataset, step, metrics) and, for ``--resume``, ``training_state.safetensors`` (raw weights under
``model.``, optimiser tensors under ``optimizer.``). Files are renamed into place, ``config.json``
last, so a directory with one is complete.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from homer_policy.config import config_from_json

if TYPE_CHECKING:
    import torch

    from homer_policy.dense.policy import DensePolicy
    from homer_policy.keypose.policy import KeyposePolicy

ConfigT = TypeVar("ConfigT")
ModelT = TypeVar("ModelT", bound="torch.nn.Module")

FORMAT = "homer-policy-checkpoint"
FORMAT_VERSION = 1
MODEL_FILE = "model.safetensors"
TRAINING_STATE_FILE = "training_state.safetensors"
CONFIG_FILE = "config.json"
_MAX_HEADER_BYTES = 100 * 2**20
_PICKLE_SUFFIXES = (".pt", ".pth", ".pkl", ".pickle", ".ckpt", ".bin")


class CheckpointError(ValueError):
    """A checkpoint directory or file that homer refuses to load."""


def save_checkpoint(
    directory: str | Path,
    model_state: dict[str, torch.Tensor],
    config: dict[str, Any],
    training_state: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write a checkpoint into ``directory`` (created); ``config`` gets ``format`` fields added."""
    from safetensors.torch import save_file  # torch only here: reading a config.json stays light

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for name, state in ((MODEL_FILE, model_state), (TRAINING_STATE_FILE, training_state)):
        if state is None:
            continue
        tmp = directory / f".{name}.tmp"
        save_file({k: v.detach().cpu().contiguous().clone() for k, v in state.items()}, str(tmp))
        os.replace(tmp, directory / name)
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, **config}
    tmp = directory / f".{CONFIG_FILE}.tmp"
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=True))
    os.replace(tmp, directory / CONFIG_FILE)
    return directory


def check_safetensors_file(path: str | Path) -> None:
    """Raise :class:`CheckpointError` unless ``path`` is a well-formed safetensors file (a pickle
    or a ``torch.save`` zip renamed to ``.safetensors`` is refused before any reader sees it)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path} does not exist or is not a file")
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(8)
        header_len = struct.unpack("<Q", head)[0] if len(head) == 8 else -1
        header = f.read(header_len) if 0 < header_len <= min(size - 8, _MAX_HEADER_BYTES) else b""
    try:
        parsed = json.loads(header) if header[:1] == b"{" else None
    except (UnicodeDecodeError, json.JSONDecodeError):
        parsed = None
    if isinstance(parsed, dict):
        return
    if head[:1] == b"\x80":
        what = "a Python pickle"
    elif head[:2] == b"PK":
        what = "a zip archive (the torch.save format, which pickles)"
    else:
        what = "not a safetensors file (bad header)"
    raise CheckpointError(f"{path} is {what}; homer loads only safetensors + JSON checkpoints, never pickle")


def load_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a checked safetensors file, on the CPU."""
    from safetensors.torch import load_file  # torch only here: reading a config.json stays light

    check_safetensors_file(path)
    return load_file(str(path))


def read_config(directory: str | Path) -> dict[str, Any]:
    """The parsed ``config.json`` of a checkpoint directory, with its format checked."""
    directory = Path(directory)
    if directory.is_file():
        if directory.suffix in _PICKLE_SUFFIXES:
            raise CheckpointError(
                f"{directory} looks like a pickled PyTorch checkpoint; homer loads only checkpoint "
                f"directories with {MODEL_FILE} + {CONFIG_FILE}"
            )
        raise CheckpointError(f"{directory} is a file; pass the checkpoint directory ({MODEL_FILE} + {CONFIG_FILE})")
    config_path = directory / CONFIG_FILE
    if not config_path.is_file():
        raise CheckpointError(f"{directory} is not a checkpoint directory: {CONFIG_FILE} is missing")
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{config_path} is not valid JSON: {exc}") from exc
    if config.get("format") != FORMAT:
        raise CheckpointError(f"{config_path} is not a homer policy checkpoint (format={config.get('format')!r})")
    if int(config.get("format_version", -1)) > FORMAT_VERSION:
        raise CheckpointError(
            f"{config_path} has format_version {config.get('format_version')}, this homer reads <= {FORMAT_VERSION}"
        )
    if config.get("policy") not in ("keypose", "dense"):
        raise CheckpointError(f"{config_path} names an unknown policy {config.get('policy')!r}")
    return config


def load_model(
    directory: str | Path, policy: str, config_class: type[ConfigT], build: Callable[[ConfigT], ModelT]
) -> tuple[ModelT, dict[str, Any]]:
    """``(model, config.json)`` of a ``policy`` ("keypose" or "dense") checkpoint: the model is
    ``build(config)`` for its ``model_config`` rebuilt as ``config_class``, with the saved weights.

    A checkpoint of the other policy, or weights that do not match the config's parameters
    (missing or unexpected names), raise :class:`CheckpointError`.
    """
    meta = read_config(directory)
    if meta["policy"] != policy:
        raise CheckpointError(f"{directory} holds a {meta['policy']} policy, not a {policy} policy")
    model = build(config_from_json(config_class, meta["model_config"]))
    state = load_tensors(Path(directory) / MODEL_FILE)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{directory}: weights do not match the config (missing {missing}, unexpected {unexpected})"
        )
    return model, meta


def load_policy(path: str | Path, device: str = "cpu") -> KeyposePolicy | DensePolicy:
    """The policy saved in checkpoint directory ``path`` (keypose or dense, from its config)."""
    config = read_config(path)
    # The policy modules import torch and this module: imported here, the one that is needed.
    if config["policy"] == "keypose":
        from homer_policy.keypose.policy import KeyposePolicy

        return KeyposePolicy.from_checkpoint(path, device=device)
    from homer_policy.dense.policy import DensePolicy

    return DensePolicy.from_checkpoint(path, device=device)
