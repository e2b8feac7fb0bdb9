"""eps_theta(F_s, h, s): one shared body, two output heads (observed, occluded)."""

from __future__ import annotations

import math

import torch
import torch.nn as nn


def timestep_embedding(s: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of integer steps (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=s.device) / max(half, 1))
    ang = s.float()[:, None] * freqs[None]
    emb = torch.cat([torch.sin(ang), torch.cos(ang)], dim=1)
    return emb if dim % 2 == 0 else torch.cat([emb, emb.new_zeros(len(s), 1)], dim=1)


class FiLMBlock(nn.Module):
    """conv -> norm -> (1 + scale) * x + shift from the timestep embedding -> ReLU."""

    def __init__(self, cin: int, cout: int, emb_dim: int):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, padding=1, bias=False)
        self.norm = nn.GroupNorm(min(8, cout), cout)
        self.film = nn.Linear(emb_dim, 2 * cout)

    def forward(self, x, emb):
        scale, shift = self.film(emb)[..., None, None].chunk(2, dim=1)
        return torch.relu(self.norm(self.conv(x)) * (1 + scale) + shift)


class ConditionalDenoiser(nn.Module):
    """Predicts (eps_obs, eps_occ) from the noisy map F_s, the temporal belief h and the step s."""

    def __init__(self, *, feat_channels: int, cond_channels: int, hidden_channels: int = 64, body_layers: int = 3,
                 time_embed_dim: int = 32):
        super().__init__()
        self.time_embed_dim = time_embed_dim
        self.time_mlp = nn.Sequential(nn.Linear(time_embed_dim, time_embed_dim), nn.SiLU(), nn.Linear(time_embed_dim, time_embed_dim))
        cin = feat_channels + cond_channels
        self.blocks = nn.ModuleList(
            FiLMBlock(cin if i == 0 else hidden_channels, hidden_channels, time_embed_dim) for i in range(body_layers)
        )
        self.head_obs = nn.Conv2d(hidden_channels, feat_channels, 1)
        self.head_occ = nn.Conv2d(hidden_channels, feat_channels, 1)

    def forward(self, f_s: torch.Tensor, cond: torch.Tensor, s: torch.Tensor):
        emb = self.time_mlp(timestep_embedding(s, self.time_embed_dim))
        x = torch.cat([f_s, cond], dim=1)
        for blk in self.blocks:
            x = blk(x, emb)
        return self.head_obs(x), self.head_occ(x)


class FiLMResBlock(nn.Module):
    """Residual block: GN -> SiLU -> conv, FiLM by the step embedding, GN -> SiLU -> conv, + skip."""

    def __init__(self, cin: int, cout: int, emb_dim: int):
        super().__init__()
        self.norm1 = nn.GroupNorm(min(8, cin), cin)
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1)
        self.film = nn.Linear(emb_dim, 2 * cout)
        self.norm2 = nn.GroupNorm(min(8, cout), cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, emb):
        y = self.conv1(torch.nn.functional.silu(self.norm1(x)))
        scale, shift = self.film(emb)[..., None, None].chunk(2, dim=1)
        y = self.norm2(y) * (1 + scale) + shift
        y = self.conv2(torch.nn.functional.silu(y))
        return y + self.skip(x)


class UNetDenoiser(nn.Module):
    """eps_theta as a small U-Net: ``levels`` scales (channels c, 2c, 2c, ...), one FiLM residual
    block per scale on the way down and on the way up with skip connections, the step embedding in
    every block and the temporal belief h (average-pooled, 1x1-projected) added at every scale.

    The two output heads (observed, occluded) start at zero: an untrained denoiser predicts no
    noise, so with a noise-free start of the chain the refinement begins as the identity on X^.
    Any H and W: each scale is ceil(H / 2) x ceil(W / 2) of the one above (the strided conv of x
    and the ceil-mode pooling of h agree), and the way up resizes to the skip's size.
    """

    def __init__(self, *, feat_channels: int, cond_channels: int, hidden_channels: int = 48, levels: int = 3,
                 time_embed_dim: int = 32):
        super().__init__()
        if levels < 1:
            raise ValueError("levels must be >= 1")
        self.levels = levels
        self.time_embed_dim = time_embed_dim
        self.time_mlp = nn.Sequential(nn.Linear(time_embed_dim, time_embed_dim), nn.SiLU(), nn.Linear(time_embed_dim, time_embed_dim))
        chans = [hidden_channels * (1 if i == 0 else 2) for i in range(levels)]
        self.inp = nn.Conv2d(feat_channels, chans[0], 3, padding=1)
        self.cond = nn.ModuleList(nn.Conv2d(cond_channels, c, 1) for c in chans)
        self.down = nn.ModuleList(FiLMResBlock(chans[max(i - 1, 0)], c, time_embed_dim) for i, c in enumerate(chans))
        self.pool = nn.ModuleList(nn.Conv2d(chans[i], chans[i], 3, stride=2, padding=1) for i in range(levels - 1))
        self.up = nn.ModuleList(FiLMResBlock(chans[i + 1] + chans[i], chans[i], time_embed_dim) for i in range(levels - 1))
        self.out_norm = nn.GroupNorm(min(8, chans[0]), chans[0])
        self.head_obs = nn.Conv2d(chans[0], feat_channels, 1)
        self.head_occ = nn.Conv2d(chans[0], feat_channels, 1)
        for head in (self.head_obs, self.head_occ):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def forward(self, f_s: torch.Tensor, cond: torch.Tensor, s: torch.Tensor):
        emb = self.time_mlp(timestep_embedding(s, self.time_embed_dim))
        x = self.inp(f_s)
        skips, c = [], cond
        for i in range(self.levels):
            if i > 0:
                x = self.pool[i - 1](x)
                c = nn.functional.avg_pool2d(c, 2, ceil_mode=True)
            x = self.down[i](x, emb) + self.cond[i](c)
            skips.append(x)
        for i in range(self.levels - 2, -1, -1):
            x = nn.functional.interpolate(x, size=skips[i].shape[-2:], mode="nearest")
            x = self.up[i](torch.cat([x, skips[i]], dim=1), emb)
        x = nn.functional.silu(self.out_norm(x))
        return self.head_obs(x), self.head_occ(x)


def build_denoiser(kind: str, *, feat_channels: int, cond_channels: int, hidden_channels: int, body_layers: int,
                   levels: int, time_embed_dim: int) -> nn.Module:
    """``film`` (single scale, ``body_layers`` blocks) or ``unet`` (``levels`` scales)."""
    if kind == "film":
        return ConditionalDenoiser(feat_channels=feat_channels, cond_channels=cond_channels, hidden_channels=hidden_channels,
                                   body_layers=body_layers, time_embed_dim=time_embed_dim)
    if kind == "unet":
        return UNetDenoiser(feat_channels=feat_channels, cond_channels=cond_channels, hidden_channels=hidden_channels,
                            levels=levels, time_embed_dim=time_embed_dim)
    raise ValueError(f"unknown denoiser '{kind}' (film, unet)")
