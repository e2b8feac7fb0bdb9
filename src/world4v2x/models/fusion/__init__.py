"""Aggregation of the warped agent maps into one ego map; one signature for every method.

``forward(x, valid, record_len) -> (B, C, H, W)`` with ``x`` (sum N, C, H, W) already in the ego
frame, ``valid`` (sum N, 1, H, W) bool (cells the agent's map covers), agent 0 of each sample the
ego. A module that also needs the agents' delay / type / speed, the ego's history or what the
communication stage produced sets ``uses_context = True`` and gets ``ctx=FusionContext``; one
that keeps the ego's past maps sets ``history_frames``. Register new methods with
``@register_fusion("name")``; the module's keyword-only constructor arguments (besides
``channels``) are its config section ``model.fusion: {type: name, ...}`` (``models/registry.py``),
``RANGES`` their value checks.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from dataclasses import dataclass, field

from ...interfaces import split_by_agent
from ..registry import config_values, registrar

FUSIONS: dict = {}


@dataclass
class FusionContext:
    """Per stacked agent row (sum N,): delay (frames), is_rsu (bool), speed (km/h); history: the
    ego's own maps of the previous frames, newest first, each (B, C, H, W) in the current ego
    frame, with history_valid (B, K) (False before the scenario had that many frames); aux: maps
    of the communication stage (``confidence`` (sum N, 1, H, W), ``weight`` (sum N,), ...)."""

    delay: torch.Tensor
    is_rsu: torch.Tensor
    speed: torch.Tensor
    history: list = field(default_factory=list)
    history_valid: torch.Tensor | None = None
    aux: dict = field(default_factory=dict)


register_fusion = registrar(FUSIONS, "fusion", "model.fusion")


def build_fusion(section, channels: int) -> nn.Module:
    """``section`` is ``model.fusion``: the module named by its ``type`` gets its keys."""
    if section.type not in FUSIONS:
        raise KeyError(f"model.fusion.type '{section.type}' is not registered (known: {', '.join(sorted(FUSIONS))})")
    return FUSIONS[section.type](channels=channels, **config_values(section))


def attention_over_agents(xs: torch.Tensor, vs: torch.Tensor, scale: float) -> torch.Tensor:
    """AttFuse's parameter-free per-cell attention of one sample: (N, C, H, W) maps and (N, 1,
    H, W) validity -> (C, H, W), the ego's row of softmax(Q K^T / sqrt(C)) V with Q = K = V."""
    n, c, h, w = xs.shape
    v = xs.flatten(2).permute(2, 0, 1)  # (HW, N, C)
    score = torch.bmm(v[:, :1], v.transpose(1, 2)) * scale  # ego query: (HW, 1, N)
    mask = vs.flatten(2).permute(2, 1, 0)  # (HW, 1, N)
    att = torch.nan_to_num(torch.softmax(score.masked_fill(~mask, float("-inf")), dim=-1), nan=0.0)
    return torch.bmm(att, v)[:, 0].permute(1, 0).reshape(c, h, w)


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
