"""DDPM noise schedule (training) and DDIM sampler (inference), written out.

Forward process with ``abar_t = prod_{s<=t} (1 - beta_s)``, ``t = 0 .. T-1``:
``x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps``. DDIM is eta = 0 with epsilon prediction, the
arithmetic of ``diffusers.DDIMScheduler`` with ``clip_sample`` and ``set_alpha_to_one``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch


def make_betas(num_train_timesteps: int, schedule: str) -> torch.Tensor:
    """The (T,) float64 betas of ``schedule``: "squaredcos_cap_v2" (Nichol & Dhariwal,
    ``abar(u) = cos^2((u + 0.008) / 1.008 * pi / 2)``, ``beta_t = min(1 - abar((t+1)/T) / abar(t/T), 0.999)``)
    or "linear" (1e-4 .. 0.02)."""
    if schedule == "squaredcos_cap_v2":

        def alpha_bar(u: float) -> float:
            return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

        T = num_train_timesteps
        betas = [min(1 - alpha_bar((t + 1) / T) / alpha_bar(t / T), 0.999) for t in range(T)]
        return torch.tensor(betas, dtype=torch.float64)
    if schedule == "linear":
        return torch.linspace(1e-4, 0.02, num_train_timesteps, dtype=torch.float64)
    raise ValueError(f"unknown beta schedule {schedule!r}; use 'squaredcos_cap_v2' or 'linear'")


class DiffusionSchedule:
    """``abar_t`` of one beta schedule, with the forward noising and the DDIM sampler on it."""

    def __init__(self, num_train_timesteps: int = 100, beta_schedule: str = "squaredcos_cap_v2") -> None:
        self.num_train_timesteps = num_train_timesteps
        betas = make_betas(num_train_timesteps, beta_schedule)
        self.alphas_cumprod = torch.cumprod(1.0 - betas, dim=0).float()

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """``sqrt(abar_t) x0 + sqrt(1 - abar_t) noise`` per batch element."""
        abar = self.alphas_cumprod.to(x0.device)[timesteps].reshape(-1, *([1] * (x0.ndim - 1)))
        return abar.sqrt() * x0 + (1 - abar).sqrt() * noise

    def ddim_timesteps(self, num_inference_steps: int) -> list[int]:
        """``t_i = i * (T // S)`` for ``i = S-1 .. 0``, the order they are visited in."""
        if not 1 <= num_inference_steps <= self.num_train_timesteps:
            raise ValueError(f"num_inference_steps must be in [1, {self.num_train_timesteps}]")
        ratio = self.num_train_timesteps // num_inference_steps
        return [i * ratio for i in reversed(range(num_inference_steps))]

    def ddim_sample(
        self,
        predict_noise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        shape: tuple[int, ...],
        num_inference_steps: int,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
    ) -> torch.Tensor:
        """Denoise pure noise of ``shape``; ``predict_noise(x_t, t (B,))`` is the model."""
        x = torch.randn(shape, generator=generator, device=device)
        return self.ddim_denoise(predict_noise, x, num_inference_steps)

    def ddim_denoise(
        self,
        predict_noise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        x: torch.Tensor,
        num_inference_steps: int,
    ) -> torch.Tensor:
        """DDIM (eta = 0) from the initial noise ``x`` (drawn by the caller, e.g. per batch element
        from each one's own generator); deterministic: nothing more is drawn.

        Per step: ``x0_hat = (x_t - sqrt(1 - abar_t) eps_hat) / sqrt(abar_t)`` clipped to [-1, 1],
        ``x_prev = sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev) eps_hat``, ``abar_prev = 1`` past the last.
        """
        device = x.device
        timesteps = self.ddim_timesteps(num_inference_steps)
        ratio = self.num_train_timesteps // num_inference_steps
        abar = self.alphas_cumprod.to(device)
        for t in timesteps:
            eps = predict_noise(x, torch.full((x.shape[0],), t, device=device, dtype=torch.long))
            abar_t = abar[t]
            prev = t - ratio
            abar_prev = abar[prev] if prev >= 0 else torch.ones((), device=device)
            x0 = ((x - (1 - abar_t).sqrt() * eps) / abar_t.sqrt()).clamp(-1.0, 1.0)
            x = abar_prev.sqrt() * x0 + (1 - abar_prev).sqrt() * eps
        return x
