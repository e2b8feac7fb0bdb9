"""Confidence-V2X (Adv. Eng. Informatics 2026) -- REBUILT FROM A ONE-LINE DESCRIPTION.

No code and no paper text were available (BASELINES.md sec. 9: "communication-efficiency paper
(sparse feature gating)"). What is built is the mechanism that description names, a design
guess, labelled so wherever the row appears:
- communication (``model.comm.method: confidence``, sender frame): each non-ego agent sends the
  cells whose confidence (sigmoid of its own detection heatmap, Gaussian-smoothed) exceeds
  ``threshold`` -- the features and the confidence value of each sent cell, plus an occupancy map;
- fusion (``model.fusion: confidence_v2x``): an information gate per agent and cell,
  g_j = sigmoid(conv3x3([X_ego, X_j, C_j])), and F = X_ego + W * sum_j g_j X_j (1x1 conv W).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ...interfaces import feature_message, split_by_agent
from ..comm import CommContext, CommResult, ConfidenceMap, register_comm, select_cells
from ..fusion import FusionContext, register_fusion


@register_comm("confidence")
class ConfidenceComm(nn.Module):
    frame = "sender"
    CONFIG_KEYS = ("threshold", "smooth_sigma")

    def __init__(self, *, channels: int, som: bool, threshold: float = 0.05, smooth_sigma: float = 1.0):
        super().__init__()
        self.channels, self.threshold = channels, threshold
        self.conf = ConfidenceMap(smooth_sigma)

    def forward(self, x, m, is_ego, ctx: CommContext) -> CommResult:
        with torch.no_grad():
            conf = self.conf(ctx.confidence(x))
            sel = select_cells(conf, self.threshold, self.training)
            sel[is_ego] = 1.0
        cells = sel.flatten(1).sum(1).long().tolist()
        hw = x.shape[-2] * x.shape[-1]
        msgs = [None if bool(e) else feature_message(self.channels + 1, cells[i], hw, torch.float32, True)
                for i, e in enumerate(is_ego.tolist())]
        return CommResult(x * sel, m * sel, msgs, aux={"confidence": conf * sel})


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
