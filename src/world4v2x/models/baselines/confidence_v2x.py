"""Confidence-V2X (Adv. Eng. Informatics 2026) -- REBUILT FROM A ONE-LINE DESCRIPTION.

No code and no paper text were available (BASELINES.md sec. 9: "communication-efficiency paper
(sparse feature gating)"). What is built is the mechanism that description names, a design
guess, labelled so wherever the row appears:
- communication (``model.comm.type: confidence``, sender frame): each non-ego agent sends the
  cells whose confidence (sigmoid of its own detection heatmap, Gaussian-smoothed) exceeds
  ``threshold`` -- the features and the confidence value of each sent cell, plus an occupancy map;
- fusion (``model.fusion.type: confidence_v2x``): an information gate per agent and cell,
  g_j = sigmoid(conv3x3([X_ego, X_j, C_j])), and F = X_ego + W * sum_j g_j X_j (1x1 conv W).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ...interfaces import split_by_agent
from ..comm import ConfidenceSelectComm, register_comm
from ..fusion import FusionContext, register_fusion


@register_comm("confidence")
class ConfidenceComm(ConfidenceSelectComm):
    """The sent cells carry their confidence value too (the receiver's gate reads it)."""

    send_confidence = True
    BANDWIDTH = ("threshold", (0.01, 0.05, 0.1, 0.2, 0.4))

    def __init__(self, *, channels: int, som: bool, threshold: float = 0.05, smooth_sigma: float = 1.0):
        super().__init__(channels=channels, som=som, threshold=threshold, smooth_sigma=smooth_sigma)


@register_fusion("confidence_v2x")
class GatedConfidenceFusion(nn.Module):
    uses_context = True

    def __init__(self, *, channels: int):
        super().__init__()
        self.gate = nn.Sequential(nn.Conv2d(2 * channels + 1, channels // 2, 3, padding=1), nn.ReLU(),
                                  nn.Conv2d(channels // 2, 1, 3, padding=1))
        self.proj = nn.Conv2d(channels, channels, 1)

    def forward(self, x, valid, record_len, ctx: FusionContext):
        conf = ctx.aux.get("confidence")
        if conf is None:
            conf = torch.ones_like(x[:, :1])
        out = []
        for xs, vs, cs in zip(split_by_agent(x, record_len), split_by_agent(valid, record_len),
                              split_by_agent(conf, record_len)):
            ego = xs[:1]
            if len(xs) == 1:
                out.append(ego[0] + self.proj(torch.zeros_like(ego))[0])
                continue
            others = xs[1:]
            g = torch.sigmoid(self.gate(torch.cat([ego.expand_as(others), others, cs[1:]], dim=1))) * vs[1:].to(x.dtype)
            out.append(ego[0] + self.proj((g * others).sum(0, keepdim=True))[0])
        return torch.stack(out)
