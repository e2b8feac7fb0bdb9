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
