"""Decoding of CenterPoint maps into boxes: 3x3 max-pool peaks, top-K (pure)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .targets import BEVGrid


def decode_boxes(maps: dict, grid: BEVGrid, top_k: int = 100) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Raw head maps (B, k, H, W) -> per sample ``(boxes (K, 7), scores (K,))`` in the ego frame."""
    heat = torch.sigmoid(maps["heatmap"])
    b, _, h, w = heat.shape
    peak = F.max_pool2d(heat, 3, stride=1, padding=1)
    heat = heat * (peak == heat)
    k = min(top_k, h * w)
    scores, idx = heat.view(b, -1).topk(k, dim=1)
    ys = torch.div(idx, w, rounding_mode="floor").to(heat.dtype)
    xs = (idx % w).to(heat.dtype)

    def gather(name):
        m = maps[name]
        return m.view(b, m.shape[1], -1).gather(2, idx[:, None].expand(-1, m.shape[1], -1)).transpose(1, 2)

    off, z, size, rot = gather("offset"), gather("z"), gather("size"), gather("rot")
    x = (xs + off[..., 0]) * grid.cell_x + grid.xmin
    y = (ys + off[..., 1]) * grid.cell_y + grid.ymin
    dims = torch.exp(size.clamp(max=4.0))
    yaw = torch.atan2(rot[..., 0], rot[..., 1])
    boxes = torch.cat([x[..., None], y[..., None], z, dims, yaw[..., None]], dim=-1)
    return [(boxes[i], scores[i]) for i in range(b)]
