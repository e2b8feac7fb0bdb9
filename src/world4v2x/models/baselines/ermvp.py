"""ERMVP (CVPR 2024): feature sampling and clustering to cut what is sent, window-attention fusion.

Communication (``model.comm.type: ermvp``, sender frame). FMS, as the paper describes it -- the
released code builds the sparse map and then fuses the dense features (BASELINES.md sec. 7); here
the sparse map is what is sent and what the ego fuses:
1. a score net (1x1 conv, ReLU, 1x1 conv, sigmoid) rates every cell; the top ``sample_ratio`` of
   the cells are kept; their features are layer-normalised (no affine) and multiplied by the score;
2. the kept tokens are merged by DPC-kNN clustering (density from the ``cluster_k`` nearest
   neighbours, distance to a denser token, the ceil(``cluster_ratio`` x kept) highest
   density x distance tokens as centres, every token to its nearest centre) into score-weighted
   cluster means;
3. the agent sends the cluster means, the kept cells' occupancy map and each kept cell's
   cluster index; the ego scatters the cluster mean back to every kept cell.
Fusion (``model.fusion.type: ermvp``): blocks of local window attention over the tokens of all agents
in a w x w window (learned relative-position bias over the window offsets, plus a bias per
agent pair (ego/other)), then a global branch (window summaries attend to each other, the result
added back to every cell of the window), each with an FFN, pre-norm and residual; the output is
the valid-weighted mean over agents, a LayerNorm and a linear map.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ...interfaces import Message, split_by_agent
from ..comm import CommContext, CommResult, register_comm
from ..fusion import register_fusion


def dpc_knn(tokens: torch.Tensor, n_centres: int, k: int) -> torch.Tensor:
    """DPC-kNN clustering of (n, C) tokens -> (n,) cluster index in [0, n_centres)."""
    n = tokens.shape[0]
    if n <= n_centres:
        return torch.arange(n, device=tokens.device)
    d = torch.cdist(tokens.float(), tokens.float())  # (n, n)
    kk = min(k, n - 1)
    knn = d.topk(kk + 1, dim=1, largest=False).values[:, 1:]
    density = torch.exp(-(knn**2).mean(dim=1))
    density = density + 1e-6 * torch.arange(n, device=tokens.device, dtype=density.dtype) / n  # no ties
    higher = density[None, :] > density[:, None]  # (i, j): j denser than i
    dist_higher = torch.where(higher, d, torch.full_like(d, float("inf"))).amin(dim=1)
    dist_higher = torch.where(torch.isinf(dist_higher), d.amax(dim=1), dist_higher)
    centres = (density * dist_higher).topk(n_centres).indices
    assign = d[:, centres].argmin(dim=1)
    assign[centres] = torch.arange(n_centres, device=tokens.device)
    return assign


@register_comm("ermvp")
class ERMVPComm(nn.Module):
    frame = "sender"
    RANGES = {"sample_ratio": (0.0, 1.0, False), "cluster_ratio": (0.0, 1.0, False), "cluster_k": (1, None, True)}
    SEND_KEYS = ("sample_ratio", "cluster_ratio")
    BANDWIDTH = ("sample_ratio", (0.02, 0.05, 0.1, 0.2, 0.5))

    def __init__(self, *, channels: int, som: bool, sample_ratio: float = 0.2, cluster_ratio: float = 0.2,
                 cluster_k: int = 10):
        super().__init__()
        self.channels, self.sample_ratio, self.cluster_ratio, self.k = channels, sample_ratio, cluster_ratio, cluster_k
        self.score = nn.Sequential(nn.Conv2d(channels, channels, 1), nn.ReLU(), nn.Conv2d(channels, 1, 1))

    def forward(self, x, m, is_ego, ctx: CommContext) -> CommResult:
        n, c, h, w = x.shape
        hw = h * w
        score = torch.sigmoid(self.score(x).float())  # (n, 1, H, W)
        out, sent, msgs = [], torch.ones_like(score), []
        for i in range(n):
            if bool(is_ego[i]):
                out.append(x[i])
                msgs.append(None)
                continue
            flat, s = x[i].flatten(1).t(), score[i].flatten()  # (HW, C), (HW,)
            kept = max(1, int(round(self.sample_ratio * hw)))
            idx = s.topk(kept).indices
            tok = F.layer_norm(flat[idx].float(), (c,)) * s[idx, None]
            n_c = max(1, math.ceil(self.cluster_ratio * kept))
            assign = dpc_knn(tok.detach(), n_c, self.k)
            n_c = int(assign.max()) + 1
            wgt = s[idx]
            sums = tok.new_zeros((n_c, c)).index_add(0, assign, tok * wgt[:, None])
            norm = wgt.new_zeros(n_c).index_add(0, assign, wgt).clamp(min=1e-6)
            merged = (sums / norm[:, None])[assign]  # every kept cell carries its cluster mean
            dense = flat.new_zeros((hw, c)).index_copy(0, idx, merged.to(flat.dtype))
            out.append(dense.t().reshape(c, h, w))
            mask = torch.zeros(hw, device=x.device, dtype=score.dtype)
            mask[idx] = 1.0
            sent[i] = mask.view(1, h, w)
            msgs.append(Message("features", n_c * c, 4, index_bits=hw + kept * max(1, math.ceil(math.log2(max(n_c, 2))))))
        return CommResult(torch.stack(out), m * sent, msgs, aux={"selected": sent})


class _PreNormFFN(nn.Module):
    def __init__(self, dim: int, hidden: int, dropout: float):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, dim))

    def forward(self, x):
        return x + self.net(x)


def pad_to(x: torch.Tensor, mult: int) -> tuple[torch.Tensor, int, int]:
    """(..., H, W) zero-padded at the bottom/right to multiples of ``mult``; returns the pads."""
    h, w = x.shape[-2:]
    ph, pw = (-h) % mult, (-w) % mult
    return (F.pad(x, (0, pw, 0, ph)) if ph or pw else x), ph, pw


def relative_index(w: int) -> torch.Tensor:
    """(w*w, w*w) index into a (2w-1)^2 relative-position table."""
    ys, xs = torch.meshgrid(torch.arange(w), torch.arange(w), indexing="ij")
    pos = torch.stack([ys.flatten(), xs.flatten()], 1)
    rel = pos[:, None, :] - pos[None, :, :] + (w - 1)
    return rel[..., 0] * (2 * w - 1) + rel[..., 1]


class AgentWindowAttention(nn.Module):
    """Multi-head attention among all agents' tokens of each w x w window, with a relative
    position bias over the window offsets and one per (query is ego, key is ego) pair."""

    def __init__(self, dim: int, heads: int, dim_head: int, window: int, dropout: float):
        super().__init__()
        self.heads, self.dh, self.w = heads, dim_head, window
        inner = heads * dim_head
        self.norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(dropout))
        self.pos_bias = nn.Parameter(torch.zeros((2 * window - 1) ** 2, heads))
        self.agent_bias = nn.Parameter(torch.zeros(2, 2, heads))
        self.register_buffer("rel", relative_index(window), persistent=False)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """x (N, H, W, C) one sample's agents; valid (N, H, W) bool -> (N, H, W, C)."""
        n, h, w, c = x.shape
        win = self.w
        xp, ph, pw = pad_to(x.permute(0, 3, 1, 2), win)
        vp, _, _ = pad_to(valid[:, None].float(), win)
        hp, wp = xp.shape[-2:]
        nh, nw = hp // win, wp // win
        tok = xp.view(n, c, nh, win, nw, win).permute(2, 4, 0, 3, 5, 1).reshape(nh * nw, n * win * win, c)
        key_ok = vp.view(n, nh, win, nw, win).permute(1, 3, 0, 2, 4).reshape(nh * nw, n * win * win) > 0
        q, k, v = self.qkv(self.norm(tok)).chunk(3, dim=-1)
        split = lambda t: t.view(t.shape[0], t.shape[1], self.heads, self.dh).transpose(1, 2)  # noqa: E731
        q, k, v = split(q), split(k), split(v)
        att = (q @ k.transpose(-1, -2)) * self.dh**-0.5  # (nwin, heads, T, T)
        pos = self.pos_bias[self.rel].permute(2, 0, 1)  # (heads, ww, ww)
        is_ego = torch.zeros(n, dtype=torch.long, device=x.device)
        is_ego[0] = 1
        ag = self.agent_bias[is_ego[:, None], is_ego[None, :]].permute(2, 0, 1)  # (heads, N, N)
        bias = ag[:, :, None, :, None] + pos[:, None, :, None, :]  # (heads, N, ww, N, ww)
        att = att + bias.reshape(self.heads, n * win * win, n * win * win)
        att = att.masked_fill(~key_ok[:, None, None, :], float("-inf"))
        att = torch.nan_to_num(torch.softmax(att, dim=-1), nan=0.0)
        o = (att @ v).transpose(1, 2).reshape(nh * nw, n * win * win, -1)
        tok = tok + self.out(o)
        y = tok.view(nh, nw, n, win, win, c).permute(2, 5, 0, 3, 1, 4).reshape(n, c, hp, wp)
        return y[:, :, :h, :w].permute(0, 2, 3, 1)


class GlobalWindowAttention(nn.Module):
    """GCViT-style global context: each window's mean token attends to every window's mean;
    the result is added to every cell of the window."""

    def __init__(self, dim: int, heads: int, window: int, dropout: float):
        super().__init__()
        self.w = window
        self.norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, h, w, c = x.shape
        xp, ph, pw = pad_to(x.permute(0, 3, 1, 2), self.w)
        summ = F.avg_pool2d(xp, self.w)  # (N, C, nh, nw)
        nh, nw = summ.shape[-2:]
        t = self.norm(summ.flatten(2).transpose(1, 2))  # (N, nh*nw, C)
        g, _ = self.attn(t, t, t, need_weights=False)
        g = g.transpose(1, 2).reshape(n, c, nh, nw)
        up = F.interpolate(g, scale_factor=self.w, mode="nearest")[:, :, :h, :w]
        return x + up.permute(0, 2, 3, 1)


@register_fusion("ermvp")
class ERMVPFusion(nn.Module):
    RANGES = {"depth": (1, None, True), "heads": (1, None, True), "dim_head": (1, None, True), "mlp_dim": (1, None, True),
              "dropout": (0.0, 1.0, True), "windows": (1, None, True)}

    def __init__(self, *, channels: int, depth: int = 1, heads: int = 4, dim_head: int = 16, mlp_dim: int = 64,
                 dropout: float = 0.0, windows: list[int] = (4,)):
        super().__init__()
        win = int(windows[0])
        self.blocks = nn.ModuleList()
        for _ in range(depth):
            self.blocks.append(nn.ModuleList([
                AgentWindowAttention(channels, heads, dim_head, win, dropout), _PreNormFFN(channels, mlp_dim, dropout),
                GlobalWindowAttention(channels, heads, win, dropout), _PreNormFFN(channels, mlp_dim, dropout),
            ]))
        self.norm = nn.LayerNorm(channels)
        self.out = nn.Linear(channels, channels)

    def forward(self, x, valid, record_len):
        res = []
        for xs, vs in zip(split_by_agent(x, record_len), split_by_agent(valid, record_len)):
            t = xs.permute(0, 2, 3, 1)  # (N, H, W, C)
            v = vs[:, 0]
            for local, ffn1, glob, ffn2 in self.blocks:
                t = ffn1(local(t, v))
                t = ffn2(glob(t))
            wgt = v.to(t.dtype)[..., None]
            mean = (t * wgt).sum(0) / wgt.sum(0).clamp(min=1.0)
            res.append(self.out(self.norm(mean)).permute(2, 0, 1))
        return torch.stack(res)
