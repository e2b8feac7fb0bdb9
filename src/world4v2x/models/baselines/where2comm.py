"""Where2comm (NeurIPS 2022): spatial-confidence-aware communication + multi-scale attention fusion.

Communication (``model.comm.type: where2comm``, sender frame): the confidence map is the
detection heatmap of each agent's own map (the single-agent head, shared with the fused head as
in OpenCOOD's port), sigmoid, Gaussian-smoothed (k5, sigma ``smooth_sigma``); a non-ego agent sends
only the cells above ``threshold`` (inference) or a random top-K of them (training, the
released code's proxy). Bytes = selected cells x C fp32 + a 1-bit occupancy map.
Fusion (``model.fusion.type: where2comm``): AttFuse's per-cell attention at several scales of the
warped maps (average-pooled by ``model.fusion.scales``), upsampled and merged by a 1x1 conv. The
released code fuses at the backbone's three levels; here the levels are poolings of the one
shared encoder output, so that every row of Table 1 has the same encoder.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ...interfaces import split_by_agent
from ..comm import ConfidenceSelectComm, register_comm
from ..fusion import attention_over_agents, register_fusion


@register_comm("where2comm")
class Where2commComm(ConfidenceSelectComm):
    """Where2comm's selection: the confidence map itself is not sent."""


def identity_merge(conv: nn.Conv2d, channels: int) -> None:
    """A 1x1 merge conv over concatenated maps initialised to pass the first ``channels`` input
    channels through unchanged and to ignore the rest (zero bias): the new branches start silent."""
    with torch.no_grad():
        conv.weight.zero_()
        conv.weight[:, :channels, 0, 0] = torch.eye(channels)
        if conv.bias is not None:
            conv.bias.zero_()


@register_fusion("where2comm")
class MultiScaleAttentionFusion(nn.Module):
    RANGES = {"scales": (1, None, True)}

    def __init__(self, *, channels: int, scales: list[int] = (1, 2, 4)):
        super().__init__()
        self.scales = [int(s) for s in scales]
        self.scale = channels**-0.5
        self.merge = nn.Conv2d(channels * len(self.scales), channels, 1)
        # starts as the single-scale attention fusion (identity on the first scale's channels,
        # zero on the others), so a warm start keeps what the encoder and head already learned
        identity_merge(self.merge, channels)

    def forward(self, x, valid, record_len):
        h, w = x.shape[-2:]
        outs = []
        for s in self.scales:
            xs = F.avg_pool2d(x, s, ceil_mode=True) if s > 1 else x
            vs = F.max_pool2d(valid.float(), s, ceil_mode=True).bool() if s > 1 else valid
            fused = torch.stack([attention_over_agents(a, v, self.scale)
                                 for a, v in zip(split_by_agent(xs, record_len), split_by_agent(vs, record_len))])
            outs.append(F.interpolate(fused, size=(h, w), mode="nearest") if s > 1 else fused)
        return self.merge(torch.cat(outs, dim=1))
