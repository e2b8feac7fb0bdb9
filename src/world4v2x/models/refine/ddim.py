"""A short deterministic DDIM schedule for refinement (a plain object, not an nn.Module).

alpha_bar_s for s = 0..S with alpha_bar_0 = 1 and alpha_bar_S = ``alpha_bar_final``: the signal
must survive step S (refinement, not generation). eta = 0 throughout.
"""

from __future__ import annotations

import math

import torch


class DDIMScheduler:
    def __init__(self, num_steps: int = 2, alpha_bar_final: float = 0.5, schedule: str = "linear"):
        if num_steps < 1:
            raise ValueError("num_steps must be >= 1")
        self.num_steps = num_steps
        s = torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
        if schedule == "linear":
            abar = 1.0 - (1.0 - alpha_bar_final) * s
        elif schedule == "cosine":
            abar = alpha_bar_final + (1.0 - alpha_bar_final) * torch.cos(0.5 * math.pi * s) ** 2
        else:
            raise ValueError(f"unknown schedule '{schedule}' (linear, cosine)")
        self.alphas_cumprod = abar  # index s = 0..S
        self.timesteps = list(range(num_steps, 0, -1))

    def set_timesteps(self, start: int | None = None) -> list[int]:
        """Reverse-chain timesteps from ``start`` (default S) down to 1; stored in ``timesteps``."""
        start = self.num_steps if start is None else int(start)
        if not 1 <= start <= self.num_steps:
            raise ValueError(f"start step {start} outside 1..{self.num_steps}")
        self.timesteps = list(range(start, 0, -1))
        return self.timesteps

    def _abar(self, s: int, like: torch.Tensor) -> torch.Tensor:
        return self.alphas_cumprod[s].to(like.dtype)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, s: int) -> torch.Tensor:
        """(eq. 3) F_s = sqrt(abar_s) X^ + sqrt(1 - abar_s) eps."""
        a = self._abar(s, x0)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def step(self, eps: torch.Tensor, s: int, sample: torch.Tensor):
        """One reverse step s -> s-1; returns ``(prev_sample, pred_original_sample)``."""
        a_s = self._abar(s, sample)
        a_prev = self._abar(s - 1, sample)
        # 1. (eq. 8) clean estimate: F0 = (F_s - sqrt(1 - abar_s) eps) / sqrt(abar_s)
        f0 = (sample - (1 - a_s).sqrt() * eps) / a_s.sqrt()
        # 2. (eq. 9) DDIM, eta = 0: F_{s-1} = sqrt(abar_{s-1}) F0 + sqrt(1 - abar_{s-1}) eps
        prev = a_prev.sqrt() * f0 + (1 - a_prev).sqrt() * eps
        return prev, f0
