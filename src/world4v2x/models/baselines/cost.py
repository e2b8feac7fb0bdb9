"""CoST (ICCV 2025) -- REBUILT FROM THE PUBLISHED DESCRIPTION (no model code was available).

What its abstract names, built in this framework (BASELINES.md sec. 8):
- "each static object yields a single observation in the spatio-temporal space, and thus only
  requires transmission once" -> communication ``model.comm.type: cost`` (ego frame): the ego
  keeps, per collaborator, the last map it received (ego-motion warped, like every memory here);
  a collaborator sends only the cells whose feature changed relative to that copy by more than
  ``change_threshold`` (||x - x_prev|| / (||x|| + ||x_prev||) per cell), the ego reuses its copy
  for the others. A new collaborator's first message is every non-zero cell.
- "observations from different agents and different times aggregated into one spatio-temporal
  space in a single step" -> fusion ``model.fusion.type: cost``: per cell, one attention of the ego's
  current feature over the tokens of every agent now AND the ego's own maps of the last
  ``history_frames`` frames, each token tagged with a learned embedding of its age (delay or
  history step) and its source (ego / vehicle / RSU); pre-norm, residual, FFN.
The paper's deformable attention (MADA) and its dynamic/static split by detection are not
reproduced: the change threshold stands in for the static/dynamic decision.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ...interfaces import feature_message, split_by_agent
from ..comm import CommContext, CommResult, register_comm
from ..fusion import FusionContext, register_fusion

MAX_AGE = 16


@register_comm("cost")
class CoSTComm(nn.Module):
    frame = "ego"
    stateful = True
    RANGES = {"change_threshold": (0.0, None, True)}
    SEND_KEYS = ("change_threshold",)
    # a higher threshold sends fewer changed cells: the AP-against-bandwidth curve
    BANDWIDTH = ("change_threshold", (0.1, 0.2, 0.4, 0.6, 0.8))

    def __init__(self, *, channels: int, som: bool, change_threshold: float = 0.2):
        super().__init__()
        self.channels, self.tau = channels, change_threshold

    def forward(self, x, m, is_ego, ctx: CommContext) -> CommResult:
        batch = ctx.batch
        hw = x.shape[-2] * x.shape[-1]
        memory = [dict(mem) for mem in (ctx.memory or [{} for _ in range(batch.batch_size)])]
        rows, msgs = [], []
        row = 0
        for b, n in enumerate(batch.record_len.tolist()):
            ids = batch.agent_ids[b] if batch.agent_ids else list(range(n))
            for j in range(n):
                xi = x[row]
                if j == 0:
                    rows.append(xi)
                    msgs.append(None)
                else:
                    prev = memory[b].get(ids[j])
                    if prev is None:
                        prev = torch.zeros_like(xi)
                    change = (xi - prev).norm(dim=0) / (xi.norm(dim=0) + prev.norm(dim=0) + 1e-6)
                    send = (change > self.tau) & ctx.valid[row, 0]
                    recon = torch.where(send[None], xi, prev)
                    memory[b][ids[j]] = recon
                    rows.append(recon)
                    msgs.append(feature_message(self.channels, int(send.sum()), hw, torch.float32, True))
                row += 1
        return CommResult(torch.stack(rows), m, msgs, memory=memory)


@register_fusion("cost")
class SpatioTemporalFusion(nn.Module):
    uses_context = True
    RANGES = {"heads": (1, None, True), "mlp_dim": (1, None, True), "dropout": (0.0, 1.0, True),
              "history_frames": (0, None, True)}

    def __init__(self, *, channels: int, heads: int = 4, mlp_dim: int = 64, dropout: float = 0.0, history_frames: int = 2):
        super().__init__()
        self.history_frames = int(history_frames)
        self.age = nn.Embedding(MAX_AGE, channels)
        self.source = nn.Embedding(3, channels)  # ego, vehicle, RSU
        self.norm_q, self.norm_kv = nn.LayerNorm(channels), nn.LayerNorm(channels)
        self.attn = nn.MultiheadAttention(channels, heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.LayerNorm(channels), nn.Linear(channels, mlp_dim), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(mlp_dim, channels))

    def forward(self, x, valid, record_len, ctx: FusionContext):
        out = []
        start = 0
        for b, (xs, vs) in enumerate(zip(split_by_agent(x, record_len), split_by_agent(valid, record_len))):
            n, c, h, w = xs.shape
            dl = ctx.delay[start:start + n].long().clamp(0, MAX_AGE - 1)
            src = torch.where(ctx.is_rsu[start:start + n].bool(), 2, 1)
            src[0] = 0
            start += n
            toks, ok, ages, srcs = [xs], [vs], [dl], [src]
            for k in range(self.history_frames):
                hk = ctx.history[k][b:b + 1] if k < len(ctx.history) else xs.new_zeros((1, c, h, w))
                hv = bool(ctx.history_valid[b, k]) if ctx.history_valid is not None and k < ctx.history_valid.shape[1] else False
                toks.append(hk)
                ok.append(torch.full((1, 1, h, w), hv, dtype=torch.bool, device=x.device))
                ages.append(torch.tensor([min(k + 1, MAX_AGE - 1)], device=x.device))
                srcs.append(torch.zeros(1, dtype=torch.long, device=x.device))
            t = torch.cat(toks).flatten(2).permute(2, 0, 1)  # (HW, T, C)
            emb = self.age(torch.cat(ages)) + self.source(torch.cat(srcs))  # (T, C)
            kv = self.norm_kv(t + emb[None])
            q = self.norm_q(t[:, :1] + emb[None, :1])
            mask = ~torch.cat(ok).flatten(2).permute(2, 0, 1)[..., 0]  # (HW, T) True = ignore
            mask[:, 0] = False  # the ego always sees itself
            a, _ = self.attn(q, kv, kv, key_padding_mask=mask, need_weights=False)
            y = t[:, :1] + a
            y = y + self.ffn(y)
            out.append(y[:, 0].permute(1, 0).reshape(c, h, w))
        return torch.stack(out)
