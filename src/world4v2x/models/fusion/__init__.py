"""Aggregation of the warped agent maps into one ego map; one signature for every method.

``forward(x, valid, record_len) -> (B, C, H, W)`` with ``x`` (sum N, C, H, W) already in the ego
frame, ``valid`` (sum N, 1, H, W) bool (cells the agent's map covers), agent 0 of each sample the
ego. Register new methods with ``@register_fusion("name")``.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ...data.batch import split_by_agent

FUSIONS: dict = {}


def register_fusion(name: str):
    def deco(cls):
        if name in FUSIONS:
            raise ValueError(f"fusion '{name}' registered twice")
        FUSIONS[name] = cls
        return cls

    return deco


def build_fusion(name: str, channels: int) -> nn.Module:
    if name not in FUSIONS:
        raise KeyError(f"unknown fusion '{name}' (registered: {', '.join(sorted(FUSIONS))})")
    return FUSIONS[name](channels=channels)


@register_fusion("max")
class MaxFusion(nn.Module):
    """Validity-aware element-wise max over agents (World4V2X's X^, F-Cooper's maxout)."""

    def __init__(self, *, channels: int):
        super().__init__()
        self.channels = channels

    def forward(self, x, valid, record_len):
        out = []
        for xs, vs in zip(split_by_agent(x, record_len), split_by_agent(valid, record_len)):
            filled = xs.masked_fill(~vs, float("-inf")).amax(dim=0)
            out.append(torch.where(torch.isfinite(filled), filled, torch.zeros_like(filled)))
        return torch.stack(out)


@register_fusion("mean")
class MeanFusion(nn.Module):
    """Average over the agents that cover a cell."""

    def __init__(self, *, channels: int):
        super().__init__()

    def forward(self, x, valid, record_len):
        out = []
        for xs, vs in zip(split_by_agent(x, record_len), split_by_agent(valid, record_len)):
            w = vs.to(xs.dtype)
            out.append((xs * w).sum(0) / w.sum(0).clamp(min=1.0))
        return torch.stack(out)
