"""TCE: the temporal consistency encoder (consistency operator Phi + multi-layer ConvGRU)."""

from __future__ import annotations

import torch
import torch.nn as nn

from ...precision import compute_dtype


class ConvGRUCell(nn.Module):
    """Spatial GRU: gates and candidate from 3x3 convolutions of [input, hidden]."""

    def __init__(self, *, in_channels: int, hidden_channels: int, kernel_size: int = 3):
        super().__init__()
        p = kernel_size // 2
        self.gates = nn.Conv2d(in_channels + hidden_channels, 2 * hidden_channels, kernel_size, padding=p)
        self.cand = nn.Conv2d(in_channels + hidden_channels, hidden_channels, kernel_size, padding=p)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, dim=1)
        n = torch.tanh(self.cand(torch.cat([x, r * h], 1)))
        return (1 - z) * h + z * n


class ConsistencyOperator(nn.Module):
    """Phi(H(t-1), X^, F(t-1)) -> h: stacked convolutions with a gating mechanism.

    a = convs([H, X^, F]);  g = sigmoid(conv([H, X^, F]));  h = g * a + (1 - g) * proj(X^).
    The gate decides, per cell, how much of the history-consistent evidence replaces the
    current observation; at a scene start (zero memory) h falls back to the observation.
    """

    def __init__(self, *, feat_channels: int, hidden_channels: int, layers: int = 2):
        super().__init__()
        cin = hidden_channels + 2 * feat_channels
        convs = []
        for i in range(layers):
            convs += [nn.Conv2d(cin if i == 0 else hidden_channels, hidden_channels, 3, padding=1, bias=False),
                      nn.BatchNorm2d(hidden_channels), nn.ReLU()]
        self.body = nn.Sequential(*convs)
        self.gate = nn.Conv2d(cin, hidden_channels, 3, padding=1)
        self.proj = nn.Conv2d(feat_channels, hidden_channels, 1)

    def forward(self, hidden: torch.Tensor, x_hat: torch.Tensor, recon: torch.Tensor) -> torch.Tensor:
        z = compute_dtype(torch.cat([hidden, x_hat, recon], dim=1))  # feeds two convolutions: cast once
        g = torch.sigmoid(self.gate(z))
        return g * self.body(z) + (1 - g) * self.proj(x_hat)


class TemporalConsistencyEncoder(nn.Module):
    """h = Phi(H_top(t-1), X^, F(t-1));  H_l(t) = ConvGRU_l(input_l, H_l(t-1)), input_0 = h.

    Returns (h, new hidden list). The caller has already warped the state by the ego motion.
    """

    def __init__(self, *, feat_channels: int, hidden_channels: int = 64, phi_layers: int = 2, gru_layers: int = 2):
        super().__init__()
        self.hidden_channels = hidden_channels
        self.gru_layers = gru_layers
        self.phi = ConsistencyOperator(feat_channels=feat_channels, hidden_channels=hidden_channels, layers=phi_layers)
        self.grus = nn.ModuleList(
            ConvGRUCell(in_channels=hidden_channels, hidden_channels=hidden_channels) for _ in range(gru_layers)
        )

    def forward(self, hidden: list[torch.Tensor], x_hat: torch.Tensor, recon: torch.Tensor):
        h = self.phi(hidden[-1], x_hat, recon)
        new, inp = [], h
        for cell, hl in zip(self.grus, hidden):
            hl = cell(inp, hl)
            new.append(hl)
            inp = hl
        return h, new
