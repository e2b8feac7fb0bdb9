"""AttFuse (OPV2V's attentive fusion) as a registered fusion module: config `model.fusion: attention`."""

from __future__ import annotations

import torch
import torch.nn as nn

from ...data.batch import split_by_agent
from ..fusion import register_fusion


@register_fusion("attention")
class AttentionFusion(nn.Module):
    """AttFuse-style per-cell scaled dot-product self-attention across agents; the ego's row is kept."""

    def __init__(self, *, channels: int):
        super().__init__()
        self.scale = channels**-0.5

    def forward(self, x, valid, record_len):
        out = []
        for xs, vs in zip(split_by_agent(x, record_len), split_by_agent(valid, record_len)):
            n, c, h, w = xs.shape
            v = xs.flatten(2).permute(2, 0, 1)  # (HW, N, C)
            score = torch.bmm(v[:, :1], v.transpose(1, 2)) * self.scale  # ego query: (HW, 1, N)
            mask = vs.flatten(2).permute(2, 1, 0)  # (HW, 1, N)
            score = score.masked_fill(~mask, float("-inf"))
            att = torch.softmax(score, dim=-1)
            att = torch.nan_to_num(att, nan=0.0)
            out.append(torch.bmm(att, v)[:, 0].permute(1, 0).reshape(c, h, w))
        return torch.stack(out)
