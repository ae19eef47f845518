"""Learning-rate schedule: linear warmup then cosine decay to zero.

For the update at (0-based) step ``s`` with warmup ``W`` and ``S`` total steps (the formula of
``diffusers.optimization.get_cosine_schedule_with_warmup``, used by Diffusion Policy):

- ``s < W``: ``lr = base * s / W``;
- otherwise, with ``u = (s - W) / max(1, S - W)``: ``lr = base * 0.5 * (1 + cos(pi * u))``.
"""

from __future__ import annotations

import math


def cosine_with_warmup(step: int, base_lr: float, warmup_steps: int, total_steps: int) -> float:
    """The learning rate of the update at ``step`` (see the module docstring)."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if step < warmup_steps:
        return base_lr * step / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return base_lr * 0.5 * (1.0 + math.cos(math.pi * progress))
