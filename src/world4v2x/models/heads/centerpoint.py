"""CenterPoint head (vehicle class): heatmap, sub-cell offset, z, log-size, sin/cos yaw."""

from __future__ import annotations

import torch
import torch.nn as nn

HEAD_CHANNELS = {"heatmap": 1, "offset": 2, "z": 1, "size": 3, "rot": 2}


class CenterPointHead(nn.Module):
    def __init__(self, *, in_channels: int, channels: int = 64):
        super().__init__()
        self.shared = nn.Sequential(nn.Conv2d(in_channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels), nn.ReLU())
        self.heads = nn.ModuleDict()
        for name, out in HEAD_CHANNELS.items():
            self.heads[name] = nn.Sequential(
                nn.Conv2d(channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels), nn.ReLU(),
                nn.Conv2d(channels, out, 1),
            )
        # focal-loss prior: initial foreground probability ~0.1
        nn.init.constant_(self.heads["heatmap"][-1].bias, -2.19)

    def forward(self, x: torch.Tensor) -> dict:
        """(B, D, H, W) -> dict of raw maps (B, k, H, W); the heatmap as logits."""
        y = self.shared(x)
        return {name: head(y) for name, head in self.heads.items()}

    def heatmap(self, x: torch.Tensor) -> torch.Tensor:
        """(n, D, H, W) -> (n, 1, H, W) heatmap logits only: the single-agent confidence map
        that Where2comm-style communication computes on each agent's own map."""
        return self.heads["heatmap"](self.shared(x))
