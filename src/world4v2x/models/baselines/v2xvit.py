"""V2X-ViT (ECCV 2022) as a registered fusion module (``model.fusion.type: v2xvit``).

Per agent map (already in the ego frame: our V2X warp with the transmitted delayed pose plays
the role of the spatial-temporal correction module STCM, which in the release warps delayed maps
from the delayed to the current ego pose):
1. prior: [speed / 30 km/h, delay in seconds, RSU flag] broadcast over the map, concatenated and
   projected back to C (a linear map);
2. delay-aware positional encoding: a fixed sinusoidal table (100 rows, divided by sqrt(C)),
   indexed by the delay in 50 ms units (delay frames x 2, the release's RTE ratio), through a
   linear map, added per agent;
3. ``depth`` layers of: HMSA (per-cell attention across agents; Q/K/V/out linears per node
   type vehicle/RSU; per relation type (type_i, type_j) learned attention and message matrices
   per head; masked by coverage) + MSwin (window self-attention inside each agent's map in
   parallel branches of the ``windows`` sizes with a relative-position bias per branch, fused
   by split attention) + FFN, each pre-norm and residual;
4. the ego's slice is the fused map.
Sizes come from its section ``model.fusion`` (the release: 3 layers, 8 heads x 32, windows 4/8/16, FFN
256, dropout 0.3; the demo uses 1 layer, 4 x 16). The last layer computes the ego's
queries only (the other agents' outputs of that layer would be discarded)..
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ...interfaces import split_by_agent
from ..fusion import FusionContext, register_fusion
from .ermvp import pad_to, relative_index


def sinusoid_table(rows: int, dim: int) -> torch.Tensor:
    pos = torch.arange(rows, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    t = torch.zeros(rows, dim)
    t[:, 0::2] = torch.sin(pos * div)
    t[:, 1::2] = torch.cos(pos * div)[:, : dim // 2]
    return t / math.sqrt(dim)


class HeteroAgentAttention(nn.Module):
    """HMSA: per-cell attention across agents with node-type projections and relation matrices."""

    def __init__(self, dim: int, heads: int, dim_head: int, dropout: float):
        super().__init__()
        self.h, self.dh = heads, dim_head
        inner = heads * dim_head
        self.norm = nn.LayerNorm(dim)
        self.q = nn.ModuleList([nn.Linear(dim, inner) for _ in range(2)])
        self.k = nn.ModuleList([nn.Linear(dim, inner) for _ in range(2)])
        self.v = nn.ModuleList([nn.Linear(dim, inner) for _ in range(2)])
        self.o = nn.ModuleList([nn.Linear(inner, dim) for _ in range(2)])
        self.rel_att = nn.Parameter(torch.empty(4, heads, dim_head, dim_head))
        self.rel_msg = nn.Parameter(torch.empty(4, heads, dim_head, dim_head))
        nn.init.xavier_uniform_(self.rel_att.view(-1, dim_head, dim_head))
        nn.init.xavier_uniform_(self.rel_msg.view(-1, dim_head, dim_head))
        self.drop = nn.Dropout(dropout)

    @staticmethod
    def _by_type(layers, x, types):
        out = layers[0](x)
        if bool(types.any()):
            out = torch.where(types[None, :, None], layers[1](x), out)
        return out

    def forward(self, x: torch.Tensor, types: torch.Tensor, valid: torch.Tensor, queries: int | None = None) -> torch.Tensor:
        """x (HW, N, C); types (N,) bool RSU; valid (HW, N) bool -> (HW, Q, C) for the first
        ``queries`` agents (all by default; 1 = the ego only, in the last layer, where nothing
        else reaches the output)."""
        p, n, _ = x.shape
        nq = n if queries is None else queries
        y = self.norm(x)
        split = lambda t: t.view(p, t.shape[1], self.h, self.dh)  # noqa: E731
        q = split(self._by_type(self.q, y[:, :nq], types[:nq]))
        k, v = (split(self._by_type(m, y, types)) for m in (self.k, self.v))
        t = types.long()
        onehot = F.one_hot(t[:nq, None] * 2 + t[None, :], 4).to(x.dtype)  # (N_i, N_j, 4) relation type
        # a_ij = softmax_j(q_i W_att^{r(i,j)} k_j^T / sqrt(d)): project the queries once per relation
        # (q W, 4 small matmuls) instead of every (i, j) pair's keys
        qr = torch.einsum("pihd,rhde->prihe", q, self.rel_att)  # (HW, 4, N, h, dh)
        att = torch.einsum("prihe,pjhe->prhij", qr, k)  # (HW, 4, h, N_i, N_j)
        att = torch.einsum("prhij,ijr->phij", att, onehot) * self.dh**-0.5
        att = att.masked_fill(~valid[:, None, None, :], float("-inf"))
        att = self.drop(torch.nan_to_num(torch.softmax(att, dim=-1), nan=0.0))
        # out_i = sum_j a_ij W_msg^{r(i,j)} v_j = sum_r (sum_j a_ij [r(i,j) = r] v_j) W_msg^r
        agg = torch.einsum("phij,ijr,pjhd->prihd", att, onehot, v)
        msg = torch.einsum("prihd,rhde->pihe", agg, self.rel_msg).reshape(p, nq, -1)
        return x[:, :nq] + self._by_type(self.o, msg, types[:nq])


class PyramidWindowAttention(nn.Module):
    """MSwin: window self-attention inside each agent's map at several window sizes in parallel
    (a relative-position bias table per branch, shared by its heads), fused by split attention."""

    def __init__(self, dim: int, heads: int, windows, dropout: float):
        super().__init__()
        self.windows = [int(w) for w in windows]
        self.norm = nn.LayerNorm(dim)
        self.h = heads
        self.dh = dim // heads
        self.qkv = nn.ModuleList([nn.Linear(dim, 3 * dim, bias=False) for _ in self.windows])
        self.bias = nn.ParameterList([nn.Parameter(torch.zeros((2 * w - 1) ** 2)) for w in self.windows])
        for i, w in enumerate(self.windows):
            self.register_buffer(f"rel{i}", relative_index(w), persistent=False)
        self.split_fc = nn.Sequential(nn.Linear(dim, dim, bias=False), nn.LayerNorm(dim), nn.ReLU(),
                                      nn.Linear(dim, dim * len(self.windows)))
        self.out = nn.Sequential(nn.Linear(dim, dim), nn.Dropout(dropout))

    def _branch(self, y: torch.Tensor, i: int) -> torch.Tensor:
        n, h, w, c = y.shape
        win = self.windows[i]
        yp, _, _ = pad_to(y.permute(0, 3, 1, 2), win)
        hp, wp = yp.shape[-2:]
        nh, nw = hp // win, wp // win
        tok = yp.view(n, c, nh, win, nw, win).permute(0, 2, 4, 3, 5, 1).reshape(n * nh * nw, win * win, c)
        q, k, v = self.qkv[i](tok).chunk(3, dim=-1)
        sp = lambda t: t.view(t.shape[0], win * win, self.h, self.dh).transpose(1, 2)  # noqa: E731
        q, k, v = sp(q), sp(k), sp(v)
        bias = self.bias[i][getattr(self, f"rel{i}")].to(q.dtype)
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=bias).transpose(1, 2).reshape(n, nh, nw, win, win, c)
        o = o.permute(0, 5, 1, 3, 2, 4).reshape(n, c, hp, wp)[:, :, :h, :w]
        return o.permute(0, 2, 3, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, H, W, C) -> (N, H, W, C)."""
        y = self.norm(x)
        branches = torch.stack([self._branch(y, i) for i in range(len(self.windows))], dim=1)  # (N, R, H, W, C)
        n, r, _, _, c = branches.shape
        gate = self.split_fc(branches.sum(1).mean(dim=(1, 2)))  # (N, R*C)
        gate = torch.softmax(gate.view(n, r, c), dim=1)[:, :, None, None, :]
        return x + self.out((branches * gate).sum(1))


@register_fusion("v2xvit")
class V2XViTFusion(nn.Module):
    uses_context = True
    RANGES = {"depth": (1, None, True), "heads": (1, None, True), "dim_head": (1, None, True), "mlp_dim": (1, None, True),
              "dropout": (0.0, 1.0, True), "windows": (1, None, True)}

    def __init__(self, *, channels: int, depth: int = 1, heads: int = 4, dim_head: int = 16, mlp_dim: int = 64,
                 dropout: float = 0.0, windows: list[int] = (4, 8, 16)):
        super().__init__()
        self.prior = nn.Linear(channels + 3, channels)
        self.register_buffer("rte_table", sinusoid_table(100, channels), persistent=False)
        self.rte = nn.Linear(channels, channels)
        self.layers = nn.ModuleList()
        for _ in range(depth):
            self.layers.append(nn.ModuleList([
                HeteroAgentAttention(channels, heads, dim_head, dropout),
                PyramidWindowAttention(channels, heads, windows, dropout),
                nn.Sequential(nn.LayerNorm(channels), nn.Linear(channels, mlp_dim), nn.GELU(), nn.Dropout(dropout),
                              nn.Linear(mlp_dim, channels)),
            ]))

    def forward(self, x, valid, record_len, ctx: FusionContext):
        out, start = [], 0
        for xs, vs in zip(split_by_agent(x, record_len), split_by_agent(valid, record_len)):
            n, c, h, w = xs.shape
            delay = ctx.delay[start:start + n].to(xs.dtype)
            rsu = ctx.is_rsu[start:start + n].bool()
            speed = ctx.speed[start:start + n].to(xs.dtype)
            start += n
            t = xs.permute(0, 2, 3, 1)  # (N, H, W, C)
            prior = torch.stack([speed / 30.0, delay * 0.1, rsu.to(xs.dtype)], dim=1)  # (N, 3)
            t = self.prior(torch.cat([t, prior[:, None, None, :].expand(n, h, w, 3)], dim=-1))
            idx = (delay * 2).long().clamp(0, self.rte_table.shape[0] - 1)
            t = t + self.rte(self.rte_table[idx].to(t.dtype))[:, None, None, :]
            ok = vs[:, 0].flatten(1).t()  # (HW, N)
            for li, (hmsa, mswin, ffn) in enumerate(self.layers):
                # the last layer updates the ego only: no other agent's output is used after it
                nq = 1 if li == len(self.layers) - 1 else n
                t = hmsa(t.flatten(1, 2).transpose(0, 1), rsu, ok, nq).transpose(0, 1).reshape(nq, h, w, c)
                t = mswin(t)
                t = t + ffn(t)
            out.append(t[0].permute(2, 0, 1))
        return torch.stack(out)
