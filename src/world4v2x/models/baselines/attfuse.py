"""AttFuse (OPV2V's attentive fusion) as a registered fusion module: config `model.fusion: {type: attention}`."""

from __future__ import annotations

import torch
import torch.nn as nn

from ...interfaces import split_by_agent
from ..fusion import attention_over_agents, register_fusion


@register_fusion("attention")
class AttentionFusion(nn.Module):
    """AttFuse-style per-cell scaled dot-product self-attention across agents; the ego's row is
    kept. No parameters (as in OpenCOOD's ``AttFusion``); single scale on the shrunk map (the
    V2X-ViT repository's AttFuse variant)."""

    def __init__(self, *, channels: int):
        super().__init__()
        self.scale = channels**-0.5

    def forward(self, x, valid, record_len):
        return torch.stack([attention_over_agents(xs, vs, self.scale)
                            for xs, vs in zip(split_by_agent(x, record_len), split_by_agent(valid, record_len))])
