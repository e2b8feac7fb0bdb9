"""SOM: the spatial observability mask (each agent marks which of its cells it can trust)."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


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


def measured_observability(coords: torch.Tensor, rows: int, grid: tuple[int, int], size: tuple[int, int],
                           dilation: int = 1) -> torch.Tensor:
    """O_j: 1 where agent j's LiDAR returned a point (a pillar: ground or object) in the cell of the
    (rows, 1, H, W) feature map or within ``dilation`` cells of it, 0 elsewhere (what no ray
    reached: the shadow of a building or of a bus). ``coords``: (P, 3) pillars (row, iy, ix) on the
    (ny, nx) pillar ``grid``; ``size``: the feature map's (H, W)."""
    ny, nx = grid
    occ = torch.zeros(rows * ny * nx, device=coords.device)
    if len(coords):
        occ[coords[:, 0].long() * (ny * nx) + coords[:, 1].long() * nx + coords[:, 2].long()] = 1.0
    occ = occ.view(rows, 1, ny, nx)
    if (ny, nx) != tuple(size):
        occ = F.adaptive_max_pool2d(occ, tuple(size))
    if dilation > 0:
        occ = F.max_pool2d(occ, 2 * dilation + 1, stride=1, padding=dilation)
    return occ


class SpatialObservabilityMask(nn.Module):
    """C = sigmoid(conv(X)); M = S(C); returns (X * M, M, C). ``enabled=False`` gives M = 1.

    ``measured`` (``model.som.measured``): the mask returned (sent, fused into M^, and mixing the
    CDR's two noise predictions, eq. 7) is M * O with O the measured observability of the
    agent's LiDAR (``measured_observability``, passed to ``forward``), so that U^ = 1 - M^ is 1
    in a cell no agent's ray reached; the features stay X * M."""

    def __init__(self, *, channels: int, m_min: float = 0.1, kernel_size: int = 3, enabled: bool = True,
                 measured: bool = False):
        super().__init__()
        self.enabled = enabled
        self.m_min = m_min
        self.measured = measured
        # without the stage there is nothing to learn: no parameters are created
        self.conv = nn.Conv2d(channels, 1, kernel_size, padding=kernel_size // 2) if enabled else None

    def forward(self, x: torch.Tensor, observed: torch.Tensor | None = None):
        if not self.enabled:
            ones = x.new_ones((x.shape[0], 1, *x.shape[-2:]))
            return x, ones, ones
        c = torch.sigmoid(self.conv(x).float())  # the normalisation S(.) in fp32 (also under bf16)
        m = normalise_and_scale(c, self.m_min)
        if not self.measured:
            return x * m, m, c
        if observed is None:
            raise ValueError("model.som.measured: the SOM needs the measured observability (the agents' pillars)")
        return x * m, m * observed, c
