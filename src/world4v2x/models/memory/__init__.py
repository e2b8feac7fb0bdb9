"""TCE: the temporal consistency encoder (consistency operator Phi + multi-layer ConvGRU)."""

from __future__ import annotations

import torch
import torch.nn as nn

from ...precision import compute_dtype


def observed_gate(channels: int, prior: list[float] | None = None, free: bool = False, recent: bool = False) -> nn.Conv2d:
    """A 3x3 convolution from the measured observability to a gate's logits: O^ (1 channel), then
    Fr^ with ``free`` (``model.tce.free_space``: the cells seen to be empty, 0 where O^ is 1), then
    R^ with ``recent`` (``model.tce.evidence_frames``: where something car-high stood lately and
    nobody sees now).

    Zero-initialised (``prior`` None): a model given it starts as the one without it
    (``model.tce.observed_gates``). ``prior``: per output channel, an offset the gate starts with
    (``model.tce.observed_prior``; only centre taps and the bias, the other taps 0). Without
    ``recent``, at a cell no agent observes (O^ = 0, Fr^ = 0): bias ``prior`` and centre weight
    ``-prior`` on O^, so an observed cell (O^ = 1) starts as without it; with ``free`` also centre
    weight ``-2 prior`` on Fr^, so a cell seen empty starts with the opposite offset, ``-prior``.
    With ``recent``, the offset sits on R^ alone: centre weight ``prior`` on R^, bias and O^ 0, and
    with ``free`` ``-prior`` on Fr^ (a cell seen empty starts with the opposite offset here too)."""
    conv = nn.Conv2d(1 + int(free) + int(recent), channels, 3, padding=1)
    nn.init.zeros_(conv.weight)
    nn.init.zeros_(conv.bias)
    if prior is not None:
        if len(prior) != channels:
            raise ValueError(f"observed_gate: {len(prior)} prior offsets for {channels} gate channels")
        with torch.no_grad():
            offset = torch.tensor(prior, dtype=conv.bias.dtype)
            if recent:
                conv.weight[:, -1, 1, 1] = offset
                if free:
                    conv.weight[:, 1, 1, 1] = -offset
            else:
                conv.bias.copy_(offset)
                conv.weight[:, 0, 1, 1] = -offset
                if free:
                    conv.weight[:, 1, 1, 1] = -2.0 * offset
    return conv


class ConvGRUCell(nn.Module):
    """Spatial GRU: gates and candidate from 3x3 convolutions of [input, hidden].

    ``observed_gates``: the update and reset gates also read the measured observability O^
    (``observed_gate``), so that a cell no ray reached can keep its memory where observed empty
    ground would overwrite it. ``observed_prior`` p: at an unobserved cell the update gate z starts
    with its logit lowered by p (more of the state kept), the reset gate as without it; ``free_space``:
    the gates also read Fr^, and where it is 1 the update gate starts p higher (the state replaced)."""

    def __init__(self, *, in_channels: int, hidden_channels: int, kernel_size: int = 3, observed_gates: bool = False,
                 observed_prior: float = 0.0, free_space: bool = False, recent: bool = False):
        super().__init__()
        p = kernel_size // 2
        self.gates = nn.Conv2d(in_channels + hidden_channels, 2 * hidden_channels, kernel_size, padding=p)
        self.cand = nn.Conv2d(in_channels + hidden_channels, hidden_channels, kernel_size, padding=p)
        prior = [-observed_prior] * hidden_channels + [0.0] * hidden_channels if observed_prior else None
        self.gates_observed = observed_gate(2 * hidden_channels, prior, free_space, recent) if observed_gates else None

    def forward(self, x: torch.Tensor, h: torch.Tensor, observed: torch.Tensor | None = None) -> torch.Tensor:
        logits = self.gates(torch.cat([x, h], 1))
        if self.gates_observed is not None:
            logits = logits + self.gates_observed(_needed(observed, x))
        z, r = torch.sigmoid(logits).chunk(2, dim=1)
        n = torch.tanh(self.cand(torch.cat([x, r * h], 1)))
        return (1 - z) * h + z * n


def _needed(observed: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    if observed is None:
        raise ValueError("model.tce.observed_gates: the memory's gates need the measured observability O^ "
                         "(the agents' pillars), and none was passed")
    return observed.to(like.dtype)


class ConsistencyOperator(nn.Module):
    """Phi(H(t-1), X^, F(t-1)) -> h: stacked convolutions with a gating mechanism.

    a = convs([H, X^, F]);  g = sigmoid(conv([H, X^, F]));  h = g * a + (1 - g) * proj(X^).
    The gate decides, per cell, how much of the history-consistent evidence replaces the
    current observation; at a scene start (zero memory) h falls back to the observation.
    ``observed_gates``: g also reads the measured observability O^ (``observed_gate``);
    ``observed_prior`` p: at an unobserved cell g starts with its logit raised by p (more history);
    ``free_space``: g also reads Fr^, and at a cell seen empty starts p lower (more of the observation).
    """

    def __init__(self, *, feat_channels: int, hidden_channels: int, layers: int = 2, observed_gates: bool = False,
                 observed_prior: float = 0.0, free_space: bool = False, recent: bool = False):
        super().__init__()
        cin = hidden_channels + 2 * feat_channels
        convs = []
        for i in range(layers):
            convs += [nn.Conv2d(cin if i == 0 else hidden_channels, hidden_channels, 3, padding=1, bias=False),
                      nn.BatchNorm2d(hidden_channels), nn.ReLU()]
        self.body = nn.Sequential(*convs)
        self.gate = nn.Conv2d(cin, hidden_channels, 3, padding=1)
        self.proj = nn.Conv2d(feat_channels, hidden_channels, 1)
        prior = [observed_prior] * hidden_channels if observed_prior else None
        self.gate_observed = observed_gate(hidden_channels, prior, free_space, recent) if observed_gates else None

    def forward(self, hidden: torch.Tensor, x_hat: torch.Tensor, recon: torch.Tensor,
                observed: torch.Tensor | None = None) -> torch.Tensor:
        z = compute_dtype(torch.cat([hidden, x_hat, recon], dim=1))  # feeds two convolutions: cast once
        g = self._gate(z, observed)
        return g * self.body(z) + (1 - g) * self.proj(x_hat)

    def gate_of(self, hidden: torch.Tensor, x_hat: torch.Tensor, recon: torch.Tensor,
                observed: torch.Tensor | None = None) -> torch.Tensor:
        """g of ``forward`` for the same inputs (what a probe reads)."""
        return self._gate(compute_dtype(torch.cat([hidden, x_hat, recon], dim=1)), observed)

    def _gate(self, z: torch.Tensor, observed: torch.Tensor | None) -> torch.Tensor:
        logits = self.gate(z)
        if self.gate_observed is not None:
            logits = logits + self.gate_observed(_needed(observed, z))
        return torch.sigmoid(logits)


class TemporalConsistencyEncoder(nn.Module):
    """h = Phi(H_top(t-1), X^, F(t-1));  H_l(t) = ConvGRU_l(input_l, H_l(t-1)), input_0 = h.

    Returns (h, new hidden list). The caller has already warped the state by the ego motion.
    ``observed_gates``: every gate (Phi's and the GRUs') also reads ``observed``, the measured
    observability O^ = max_j O_j in the ego frame (B, 1, H, W), which ``forward`` then needs;
    ``free_space``: [O^, Fr^] with Fr^ the free space seen by no hit, ``recent``: then R^ (where a car
    was and nobody sees now): (B, 1 + free_space + recent, H, W) (``observed_gate``).
    """

    def __init__(self, *, feat_channels: int, hidden_channels: int = 64, phi_layers: int = 2, gru_layers: int = 2,
                 observed_gates: bool = False, observed_prior: float = 0.0, free_space: bool = False,
                 recent: bool = False):
        super().__init__()
        self.hidden_channels = hidden_channels
        self.gru_layers = gru_layers
        self.observed_gates = observed_gates
        self.free_space = free_space
        self.recent = recent
        self.phi = ConsistencyOperator(feat_channels=feat_channels, hidden_channels=hidden_channels, layers=phi_layers,
                                       observed_gates=observed_gates, observed_prior=observed_prior, free_space=free_space,
                                       recent=recent)
        self.grus = nn.ModuleList(
            ConvGRUCell(in_channels=hidden_channels, hidden_channels=hidden_channels, observed_gates=observed_gates,
                        observed_prior=observed_prior, free_space=free_space, recent=recent)
            for _ in range(gru_layers)
        )

    def forward(self, hidden: list[torch.Tensor], x_hat: torch.Tensor, recon: torch.Tensor,
                observed: torch.Tensor | None = None):
        h = self.phi(hidden[-1], x_hat, recon, observed)
        new, inp = [], h
        for cell, hl in zip(self.grus, hidden):
            hl = cell(inp, hl, observed)
            new.append(hl)
            inp = hl
        return h, new
