"""The ``molmo`` backend: Molmo-7B-D (``allenai/Molmo-7B-D-0924``) through Hugging Face transformers.

Loading and generation follow the model card (remote code): bf16 with ``device_map="auto"`` on a
GPU, float32 on the CPU (very slow for 7B). Weights load with ``local_files_only`` unless
``allow_download``. Molmo's remote code needs transformers < 4.54, hence the optional extra
``molmo``, imported only when the backend is built; any failure to build is a
``BackendUnavailableError`` saying how to fix it.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

from homer_client import wire
from PIL import Image

from homer_keypoints.backends import BackendOptions, BackendUnavailableError, Frame, FrameAnswer
from homer_keypoints.parsing import molmo_prompt

DEFAULT_MODEL = "allenai/Molmo-7B-D-0924"
MAX_NEW_TOKENS = 200
STOP_STRING = "<|endoftext|>"
INSTALL_HINT = (
    "install the optional extra into the server's environment: pip install -e '.[molmo]' "
    "(transformers>=4.45,<4.54, accelerate, einops, torch with CUDA)"
)


def missing_weights(model: str) -> str | None:
    """Why ``model`` cannot load without a download (``None`` if it may): not an existing folder,
    and not a hub id with a ``config.json`` in the local Hugging Face cache. Reads only the disk."""
    if os.path.isdir(model):
        return None
    looks_like_path = model.startswith((os.sep, ".", "~")) or model.count("/") > 1
    if not looks_like_path:
        try:  # huggingface_hub comes with the optional transformers of the molmo extra
            from huggingface_hub import try_to_load_from_cache
            from huggingface_hub.constants import HF_HUB_CACHE
        except ImportError:
            return f"{model!r} is not a folder, and huggingface_hub is missing to look it up in the cache"
        try:
            cached = try_to_load_from_cache(model, "config.json")
        except ValueError:  # not a valid repo id
            cached = None
        if isinstance(cached, str):
            return None
        return f"{model!r} is not a folder, and not a hub id in the Hugging Face cache ({HF_HUB_CACHE})"
    return f"no folder {model!r}"


def select_frames(frames: Sequence[Frame], camera: str) -> list[Frame]:
    """The frames MolMo is asked about; ``ValueError`` for an absent name.

    ``"base"``: every frame whose name starts with ``base`` (every frame if none does); ``"all"``:
    every frame; otherwise the one frame of that name.
    """
    if camera == "all":
        return list(frames)
    if camera == "base":
        base = [frame for frame in frames if frame.name.startswith("base")]
        return base or list(frames)
    chosen = [frame for frame in frames if frame.name == camera]
    if not chosen:
        raise ValueError(
            f"frames: the molmo backend asks camera {camera!r} (server flag --molmo-camera) but the request "
            f"has {', '.join(wire.preview(frame.name) for frame in frames)}"
        )
    return chosen


class MolmoBackend:
    """A loaded MolMo model and processor.

    ``model`` is a local folder or a hub id already in the Hugging Face cache; anything else is
    refused before transformers is asked. Each asked frame is one generation (one image per prompt,
    as the model was trained), answers in frame order (MolMo gives no confidence to rank by);
    generation is serialised by a lock.
    """

    name = "molmo"

    def __init__(
        self, model: str = DEFAULT_MODEL, device: str = "auto", camera: str = "base", allow_download: bool = False
    ) -> None:
        try:  # the molmo extra: imported when the backend is built, so the server starts without it
            import torch
            import transformers
            from transformers import AutoModelForCausalLM, AutoProcessor, GenerationConfig
        except ImportError as exc:
            raise BackendUnavailableError(
                f"the molmo backend cannot import {exc.name or exc}: {INSTALL_HINT}"
            ) from None
        version = tuple(int(part) for part in transformers.__version__.split(".")[:2] if part.isdigit())
        if version >= (4, 54):
            raise BackendUnavailableError(
                f"transformers {transformers.__version__} is installed; Molmo's remote code needs <4.54: {INSTALL_HINT}"
            )
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if device not in ("cuda", "cpu"):
            raise BackendUnavailableError(f"--device must be auto, cuda or cpu, got {device!r}")
        if device == "cuda" and not torch.cuda.is_available():
            raise BackendUnavailableError(
                "--device cuda but this machine has no usable CUDA GPU (torch.cuda.is_available() is False); "
                "run the server on a GPU host, or use --device cpu (very slow for a 7B model) or the color backend"
            )
        load_kwargs: dict[str, Any] = (
            {"torch_dtype": torch.bfloat16, "device_map": "auto"}
            if device == "cuda"
            else {"torch_dtype": torch.float32}
        )
        fix = (
            f"Pass --model with a local copy of {DEFAULT_MODEL} (huggingface-cli download {DEFAULT_MODEL} "
            f"--local-dir DIR on a machine with internet) or a hub id already in the Hugging Face cache"
        )
        if not allow_download:
            missing = missing_weights(model)
            if missing is not None:
                raise BackendUnavailableError(
                    f"cannot load MolMo from {model!r}: {missing}; downloads are off (--allow-download "
                    f"permits them). {fix}"
                )
        started = time.perf_counter()
        hub: dict[str, Any] = {"trust_remote_code": True, "local_files_only": not allow_download}
        try:
            self.processor = AutoProcessor.from_pretrained(model, **hub)
            # safetensors only: a folder holding just pytorch_model.bin would be unpickled.
            self.model = AutoModelForCausalLM.from_pretrained(model, use_safetensors=True, **hub, **load_kwargs)
        except Exception as exc:  # noqa: BLE001 -- any load failure (files, remote code, CUDA memory) means "unavailable"
            raise BackendUnavailableError(
                f"cannot load MolMo from {model!r} ({type(exc).__name__}: {exc}). {fix}"
            ) from None
        self.model.eval()
        self.load_time_s = time.perf_counter() - started
        self.device = device
        self.camera = camera
        self._torch = torch
        self._generation_config = GenerationConfig(max_new_tokens=MAX_NEW_TOKENS, stop_strings=STOP_STRING)
        self._lock = threading.Lock()

    def generate(self, rgb: Any, prompt: str) -> str:
        """MolMo's answer (decoded text) to ``prompt`` about one uint8 RGB image; floating inputs
        (the image crops) are cast to the model's dtype, as the model card does."""
        torch = self._torch
        inputs = self.processor.process(images=[Image.fromarray(rgb)], text=prompt)
        dtype = self.model.dtype
        batch = {}
        for key, value in inputs.items():
            value = value.to(self.model.device).unsqueeze(0)
            batch[key] = value.to(dtype) if value.is_floating_point() else value
        with self._lock, torch.inference_mode():
            output = self.model.generate_from_batch(batch, self._generation_config, tokenizer=self.processor.tokenizer)
        generated = output[0, batch["input_ids"].size(1) :]
        return str(self.processor.tokenizer.decode(generated, skip_special_tokens=True))

    def answer(self, prompt: str, frames: Sequence[Frame], segment_names: Mapping[int, str]) -> list[FrameAnswer]:
        question = molmo_prompt(prompt)
        return [
            FrameAnswer(frame.name, self.generate(frame.rgb, question)) for frame in select_frames(frames, self.camera)
        ]


def create(options: BackendOptions) -> MolmoBackend:
    return MolmoBackend(options.molmo_model, options.device, options.molmo_camera, options.allow_download)
