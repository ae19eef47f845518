"""Episode videos: camera views side by side above a caption strip (step, mode, gripper opening).

``homer replay`` and ``homer eval --video-dir`` both use it, so a demonstration and a roll-out look
the same: keypose blue, dense green, terminate red, the agent's regrasp back-off orange.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFont

MODE_COLOURS: dict[str, tuple[int, int, int]] = {
    "keypose": (40, 110, 230),
    "dense": (30, 170, 70),
    "terminate": (210, 40, 40),
    "regrasp": (230, 140, 20),  # the agent backing off a missed grasp (``AgentConfig.regrasps``)
}
MACRO_BLOCK = 16  # H.264 encoders want frame sides divisible by this


def caption_height(scale: int) -> int:
    """Height in pixels of the caption strip at ``scale``."""
    return 20 * scale


def default_font(scale: int = 1) -> Any:
    """PIL's built-in font at 12 px times ``scale``."""
    return ImageFont.load_default(size=12 * scale)


def compose_frame(
    views: Sequence[NDArray[np.uint8]],
    caption: str,
    mode: str,
    gripper: float,
    scale: int = 1,
    font: Any | None = None,
) -> NDArray[np.uint8]:
    """(H', W', 3) uint8 frame: ``views`` (same height) in a row, a caption strip below, padded to 16."""
    font = font if font is not None else default_font(scale)
    row = np.concatenate([np.asarray(v, dtype=np.uint8) for v in views], axis=1)
    if scale > 1:
        row = row.repeat(scale, axis=0).repeat(scale, axis=1)
    strip = caption_height(scale)
    height = -(-(row.shape[0] + strip) // MACRO_BLOCK) * MACRO_BLOCK
    width = -(-row.shape[1] // MACRO_BLOCK) * MACRO_BLOCK
    canvas = Image.new("RGB", (width, height), (0, 0, 0))
    canvas.paste(Image.fromarray(row), (0, 0))
    draw = ImageDraw.Draw(canvas)
    top = row.shape[0]
    pad = 3 * scale
    draw.text((pad, top + pad), caption, fill=(255, 255, 255), font=font)
    x = pad + int(draw.textlength(caption + "  ", font=font))
    mode_w = int(draw.textlength("terminate", font=font)) + 2 * pad
    draw.rectangle([x, top + 1, x + mode_w, top + strip - 2], fill=MODE_COLOURS.get(mode, (90, 90, 90)))
    draw.text((x + pad, top + pad), mode, fill=(255, 255, 255), font=font)
    x += mode_w + 2 * pad
    grip_text = f"gripper {gripper:.2f}"
    draw.text((x, top + pad), grip_text, fill=(255, 255, 255), font=font)
    x += int(draw.textlength(grip_text + " ", font=font))
    bar_w = min(60 * scale, max(0, width - x - pad))
    if bar_w > 0:
        draw.rectangle([x, top + pad, x + bar_w, top + strip - pad], outline=(200, 200, 200))
        filled = int(round(bar_w * min(max(gripper, 0.0), 1.0)))
        draw.rectangle([x, top + pad, x + filled, top + strip - pad], fill=(200, 200, 200))
    return np.asarray(canvas)


def open_video(path: str | Path, fps: float) -> Any:
    """An imageio H.264 writer for ``path`` (parent folders created); use as a context manager."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return imageio.get_writer(
        str(path), fps=fps, codec="libx264", macro_block_size=MACRO_BLOCK, ffmpeg_log_level="error"
    )
