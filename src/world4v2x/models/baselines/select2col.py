"""Select2Col (IEEE TVT 2024): collaborator selection by semantic overlap and delay, the ego's own
history as extra agents, hierarchical attention fusion (HPHA).

Communication (``model.comm.type: select2col``, ego frame, after the warp):
- every agent's sparse confidence map (Where2comm's: heatmap sigmoid, Gaussian k5, threshold
  ``threshold`` at inference, random top-K in training) is shared first (1 bit per cell);
- the overlap with the ego's, s_j = mean(mask_j * mask_ego) / (dt_j + 0.1) with dt_j the delay in
  100 ms, gives the collaborator weight w_j = tanh(a s_j + b) + 1 in (0, 2) (the released graph
  convolution with an identity adjacency is exactly this learned affine map);
- a collaborator whose weight is not above ``min_weight`` is not asked for its map (it sends only
  its confidence map); the others send their dense map, which the ego multiplies by w_j.
  (The released code computes the masks only for the weights and never drops an agent: with
  ``min_weight: 0`` that is what runs here too.)
Fusion (``model.fusion.type: select2col``): the weighted current maps are fused by the multi-scale
per-cell attention; the ego's own maps of the last ``history_frames`` frames (ego-motion warped)
join as extra inputs, concatenated with the fused map, reweighted per channel by a CBAM-style
channel attention (shared MLP on average- and max-pooled channels) and merged by a 1x1 conv.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ...interfaces import Message, feature_message
from ..comm import CommContext, CommResult, ConfidenceMap, register_comm, select_cells
from ..fusion import FusionContext, register_fusion
from .where2comm import MultiScaleAttentionFusion, identity_merge


@register_comm("select2col")
class Select2ColComm(nn.Module):
    frame = "ego"
    RANGES = {"threshold": (0.0, 1.0, True), "smooth_sigma": (0.0, None, True), "min_weight": (0.0, 2.0, True)}
    SEND_KEYS = ("threshold", "min_weight")
    BANDWIDTH = None

    def __init__(self, *, channels: int, som: bool, threshold: float = 0.01, smooth_sigma: float = 1.0,
                 min_weight: float = 0.0):
        super().__init__()
        self.channels, self.threshold, self.min_weight = channels, threshold, min_weight
        self.conf = ConfidenceMap(smooth_sigma)
        self.a = nn.Parameter(torch.ones(()))
        self.b = nn.Parameter(torch.zeros(()))

    def forward(self, x, m, is_ego, ctx: CommContext) -> CommResult:
        batch = ctx.batch
        with torch.no_grad():
            sel = select_cells(self.conf(ctx.confidence(x)), self.threshold, self.training) * ctx.valid.to(x.dtype)
        dt = batch.agent_rows("delay").to(x.device, x.dtype)
        starts = (torch.cumsum(batch.record_len, 0) - batch.record_len).tolist()
        ego_row = torch.repeat_interleave(torch.tensor(starts, device=x.device), batch.record_len.to(x.device))
        overlap = (sel * sel[ego_row]).flatten(1).mean(1) / (dt + 0.1)
        weight = torch.tanh(self.a * overlap + self.b) + 1.0
        weight = torch.where(is_ego, torch.ones_like(weight), weight)
        asked = is_ego | (weight > self.min_weight)
        w = (weight * asked.to(x.dtype))[:, None, None, None]
        hw = x.shape[-2] * x.shape[-1]
        msgs = []
        for i, e in enumerate(is_ego.tolist()):
            if e:
                msgs.append(None)
            elif bool(asked[i]):
                f = feature_message(self.channels, hw, hw, torch.float32, False)
                msgs.append(Message("features+mask", f.values, f.itemsize, index_bits=hw))
            else:
                msgs.append(Message("mask", 0, 4, index_bits=hw))
        valid = ctx.valid & asked[:, None, None, None]
        return CommResult(x * w, m, msgs, valid=valid, aux={"weight": weight.detach(), "asked": asked})


class ChannelAttention(nn.Module):
    """CBAM channel attention: sigmoid(MLP(avgpool) + MLP(maxpool)) per channel."""

    def __init__(self, channels: int, reduction: int = 16):
        super().__init__()
        mid = max(1, channels // reduction)
        self.mlp = nn.Sequential(nn.Conv2d(channels, mid, 1), nn.ReLU(), nn.Conv2d(mid, channels, 1))
        # starts open (about sigmoid(2 x 3) = 0.998 on every channel) rather than halving every
        # feature; tiny (not zero) weights so that the first layer learns from the first step
        nn.init.normal_(self.mlp[2].weight, std=1e-4)
        nn.init.constant_(self.mlp[2].bias, 3.0)

    def forward(self, x):
        a = self.mlp(x.mean(dim=(2, 3), keepdim=True)) + self.mlp(x.amax(dim=(2, 3), keepdim=True))
        return x * torch.sigmoid(a)


@register_fusion("select2col")
class Select2ColFusion(nn.Module):
    uses_context = True
    RANGES = {"scales": (1, None, True), "history_frames": (0, None, True)}

    def __init__(self, *, channels: int, scales: list[int] = (1, 2, 4), history_frames: int = 2):
        super().__init__()
        self.history_frames = int(history_frames)
        self.current = MultiScaleAttentionFusion(channels=channels, scales=scales)
        total = channels * (1 + self.history_frames)
        self.short_term = ChannelAttention(total)
        self.merge = nn.Conv2d(total, channels, 1)
        identity_merge(self.merge, channels)  # starts as the current-frame fusion, the history silent

    def forward(self, x, valid, record_len, ctx: FusionContext):
        fused = self.current(x, valid, record_len)
        hist = list(ctx.history[: self.history_frames])
        while len(hist) < self.history_frames:
            hist.append(torch.zeros_like(fused))
        return self.merge(self.short_term(torch.cat([fused, *hist], dim=1)))
