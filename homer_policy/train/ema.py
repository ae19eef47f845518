"""Exponential moving average of model weights, with the decay warm-up of Diffusion Policy.

After ``n`` previous updates the decay is (Diffusion Policy's ``EMAModel``, power 3/4 by
default) ``d(n) = clamp(1 - (1 + n / inv_gamma)^-power, 0, max_decay)`` with ``d(0) = 0`` (the
first update copies the weights); then ``ema <- d * ema + (1 - d) * weights`` for every floating
tensor of the state dict, integer buffers copied. ``d`` reaches 0.999 after ~10k updates and
0.9999 after ~215k, so a short run averages over roughly its last ``1 / (1 - d)`` steps.
"""

from __future__ import annotations

import torch
from torch import nn


def ema_decay(num_updates: int, power: float = 0.75, inv_gamma: float = 1.0, max_decay: float = 0.9999) -> float:
    """``d(n)`` of the module docstring, for ``n = num_updates``."""
    if num_updates <= 0:
        return 0.0
    value = 1.0 - (1.0 + num_updates / inv_gamma) ** -power
    return float(min(max(value, 0.0), max_decay))


class EMA:
    """Shadow copy (float32, on the model's device) of a model's state dict."""

    def __init__(
        self, model: nn.Module, power: float = 0.75, inv_gamma: float = 1.0, max_decay: float = 0.9999
    ) -> None:
        self.power = power
        self.inv_gamma = inv_gamma
        self.max_decay = max_decay
        self.num_updates = 0
        self.shadow: dict[str, torch.Tensor] = {
            k: (v.detach().float().clone() if v.is_floating_point() else v.detach().clone())
            for k, v in model.state_dict().items()
        }

    @property
    def decay(self) -> float:
        """Decay the next :meth:`update` will use."""
        return ema_decay(self.num_updates, self.power, self.inv_gamma, self.max_decay)

    @torch.no_grad()
    def update(self, model: nn.Module) -> float:
        decay = self.decay
        for key, value in model.state_dict().items():
            shadow = self.shadow[key]
            if shadow.is_floating_point():
                shadow.mul_(decay).add_(value.detach().float(), alpha=1.0 - decay)
            else:
                shadow.copy_(value)
        self.num_updates += 1
        return decay

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.shadow

    def load_state_dict(self, state: dict[str, torch.Tensor], num_updates: int) -> None:
        missing = set(self.shadow) - set(state)
        if missing:
            raise ValueError(f"EMA state is missing {sorted(missing)}")
        for key, shadow in self.shadow.items():
            shadow.copy_(state[key])
        self.num_updates = int(num_updates)
