"""SOM: the spatial observability mask (each agent marks which of its cells it can trust)."""

from __future__ import annotations

import torch
import torch.nn as nn


def normalise_and_scale(c: torch.Tensor, m_min: float, eps: float = 1e-6) -> torch.Tensor:
    """S(C): per-map min-max normalisation to [0, 1], then M = m_min + (1 - m_min) C_norm.

    A constant map (no contrast) becomes M = 1 everywhere. The floor m_min keeps every cell
    alive ("prevents mask degradation"). ``c``: (N, 1, H, W).
    """
    lo = c.amin(dim=(-2, -1), keepdim=True)
    hi = c.amax(dim=(-2, -1), keepdim=True)
    span = hi - lo
    norm = torch.where(span > eps, (c - lo) / span.clamp(min=eps), torch.ones_like(c))
    return m_min + (1.0 - m_min) * norm


class SpatialObservabilityMask(nn.Module):
    """C = sigmoid(conv(X)); M = S(C); returns (X * M, M, C). ``enabled=False`` gives M = 1."""

    def __init__(self, *, channels: int, m_min: float = 0.1, kernel_size: int = 3, enabled: bool = True):
        super().__init__()
        self.enabled = enabled
        self.m_min = m_min
        # without the stage there is nothing to learn: no parameters are created
        self.conv = nn.Conv2d(channels, 1, kernel_size, padding=kernel_size // 2) if enabled else None

    def forward(self, x: torch.Tensor):
        if not self.enabled:
            ones = x.new_ones((x.shape[0], 1, *x.shape[-2:]))
            return x, ones, ones
        c = torch.sigmoid(self.conv(x).float())  # the normalisation S(.) in fp32 (also under bf16)
        m = normalise_and_scale(c, self.m_min)
        return x * m, m, c
