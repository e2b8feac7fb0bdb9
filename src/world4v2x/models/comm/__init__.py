"""Communication: what each non-ego agent transmits, as registered modules with one signature.

``forward(x, m, is_ego, ctx) -> CommResult``: ``x`` (sum N, C, H, W) the per-agent maps, ``m``
(sum N, 1, H, W) their observability (1 without SOM), ``is_ego`` (sum N,) bool. A module with
``frame = "sender"`` runs before the V2X warp, in each sender's own frame (what a real sender
can compute); ``frame = "ego"`` runs after it, in the ego frame, and also gets the validity of
the warped maps (``ctx.valid``) and a receiver memory (``ctx.memory``). The ego's own map is
never changed. Each module reports the ``Message`` of every non-ego row; evaluation counts them.
Register with ``@register_comm("name")``; the module's keyword-only constructor arguments are its
config section ``model.comm: {type: name, ...}`` (``models/registry.py``), ``RANGES`` their value
checks. A module also declares what may change on trained weights: ``SEND_KEYS``, the
keys that change only what is sent (an evaluation may override them), and ``BANDWIDTH``, its
bandwidth setting as (key, levels of the AP-against-bandwidth curve) or None; ``stateful`` when
the receiver keeps state from frame to frame (the training burn-in then applies).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from ...interfaces import CoopBatch, Message, feature_message
from ..registry import config_values, registrar

COMMS: dict = {}


def send_keys() -> tuple:
    """Every registered module's ``SEND_KEYS`` as ``model.comm.<key>`` (what an evaluation may
    override on a trained checkpoint: what is sent, not what the weights mean)."""
    keys = []
    for cls in COMMS.values():
        keys += [f"model.comm.{k}" for k in getattr(cls, "SEND_KEYS", ()) if f"model.comm.{k}" not in keys]
    return tuple(keys)


def bandwidth_knob(method: str, som: bool) -> tuple | None:
    """``(model.comm.<key>, levels)`` of a method's bandwidth setting, or None: the module's
    ``BANDWIDTH`` (the dense map's needs SOM)."""
    cls = COMMS.get(method)
    knob = getattr(cls, "BANDWIDTH", None)
    if knob is None or (method == "dense" and not som):
        return None
    return f"model.comm.{knob[0]}", tuple(knob[1])


register_comm = registrar(COMMS, "communication", "model.comm")


def build_comm(section, *, channels: int, som: bool) -> nn.Module:
    """``section`` is ``model.comm``: the module named by its ``type`` gets its keys, plus
    ``channels`` and ``som``."""
    if section.type not in COMMS:
        raise KeyError(f"model.comm.type '{section.type}' is not registered (known: {', '.join(sorted(COMMS))})")
    return COMMS[section.type](channels=channels, som=som, **config_values(section))


@dataclass
class CommContext:
    """What a communication module may read besides the maps.

    confidence: callable (n, C, H, W) -> (n, 1, H, W) logits of the detection heatmap (the
    single-agent confidence map of Where2comm-style methods); batch: the CoopBatch; valid:
    (sum N, 1, H, W) coverage of the warped maps (``frame = "ego"`` only); memory: per sample a
    dict agent id -> (C, H, W) map the receiver kept (``frame = "ego"``, stateful modules only).
    """

    confidence: Callable
    batch: CoopBatch
    valid: torch.Tensor | None = None
    memory: list | None = None


@dataclass
class CommResult:
    """x / m / valid after communication (ego rows unchanged); messages: per stacked row a
    Message (None for the ego rows); aux: maps for the fusion (e.g. ``confidence``, ``weight``);
    memory: the updated receiver memory (stateful modules); observed: the agents' measured
    observability in the ego frame, warped with x (``model.tce.observed_gates``; set by the model).
    """

    x: torch.Tensor
    m: torch.Tensor
    messages: list
    valid: torch.Tensor | None = None
    aux: dict = field(default_factory=dict)
    memory: list | None = None
    observed: torch.Tensor | None = None


def gaussian_kernel(sigma: float, size: int = 5) -> torch.Tensor:
    """(1, 1, size, size) Gaussian, normalised to sum 1 (Where2comm smooths its map with k5 s1)."""
    r = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-(r[:, None] ** 2 + r[None, :] ** 2) / (2 * sigma**2))
    return (g / g.sum())[None, None]


class ConfidenceMap(nn.Module):
    """sigmoid(heatmap logits), optionally Gaussian-smoothed: the spatial confidence map C_j."""

    def __init__(self, smooth_sigma: float):
        super().__init__()
        self.register_buffer("kernel", gaussian_kernel(smooth_sigma) if smooth_sigma > 0 else torch.ones(1, 1, 1, 1),
                             persistent=False)

    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        c = torch.sigmoid(logits.float())
        if self.kernel.shape[-1] > 1:
            c = F.conv2d(c, self.kernel.to(c.dtype), padding=self.kernel.shape[-1] // 2)
        return c


def select_cells(conf: torch.Tensor, threshold: float, training: bool) -> torch.Tensor:
    """(n, 1, H, W) confidence -> (n, 1, H, W) float 0/1 selection. Inference: conf > threshold.
    Training (Where2comm's proxy, so every bandwidth is seen): per map the top K cells with
    K = floor(H W u), u ~ U(0, 1)."""
    if not training:
        return (conf > threshold).to(conf.dtype)
    n, _, h, w = conf.shape
    flat = conf.flatten(1)
    k = torch.floor(torch.rand(n, device=conf.device) * h * w).long()
    rank = flat.argsort(dim=1, descending=True).argsort(dim=1)
    return (rank < k[:, None]).to(conf.dtype).view(n, 1, h, w)


class ConfidenceSelectComm(nn.Module):
    """Sender-frame selection by the spatial confidence map (sigmoid of the agent's own heatmap,
    Gaussian-smoothed): a non-ego agent sends the cells above ``threshold`` at inference (a random
    top-K in training), with ``send_confidence`` also each sent cell's confidence value. Bytes =
    sent cells x (C [+ 1]) fp32 + a 1-bit occupancy map. ``aux``: the confidence map (zero where
    not sent when it travels with the features) and the selection."""

    frame = "sender"
    RANGES = {"threshold": (0.0, 1.0, True), "smooth_sigma": (0.0, None, True)}
    SEND_KEYS = ("threshold",)
    BANDWIDTH = ("threshold", (0.001, 0.01, 0.05, 0.1, 0.3))
    send_confidence = False

    def __init__(self, *, channels: int, som: bool, threshold: float = 0.01, smooth_sigma: float = 1.0):
        super().__init__()
        self.channels, self.threshold = channels, threshold
        self.conf = ConfidenceMap(smooth_sigma)

    def forward(self, x, m, is_ego, ctx: CommContext) -> CommResult:
        with torch.no_grad():
            conf = self.conf(ctx.confidence(x))
            sel = select_cells(conf, self.threshold, self.training)
            sel[is_ego] = 1.0
        cells = sel.flatten(1).sum(1).long().tolist()
        hw = x.shape[-2] * x.shape[-1]
        c = self.channels + (1 if self.send_confidence else 0)
        msgs = _messages(is_ego, lambda i: feature_message(c, cells[i], hw, torch.float32, True))
        return CommResult(x * sel, m * sel, msgs,
                          aux={"confidence": conf * sel if self.send_confidence else conf, "selected": sel})


def _messages(is_ego: torch.Tensor, make) -> list:
    return [None if bool(e) else make(i) for i, e in enumerate(is_ego.tolist())]


@register_comm("dense")
class DenseComm(nn.Module):
    """Every non-ego agent sends its whole map X_j (with SOM: X_j * M_j and M_j). With
    ``threshold > 0`` only the cells whose M_j exceeds it are sent (World4V2X's bandwidth
    setting), the others arrive as zero."""

    frame = "sender"
    RANGES = {"threshold": (0.0, 1.0, True)}
    SEND_KEYS = ("threshold",)
    BANDWIDTH = ("threshold", (0.0, 0.3, 0.5, 0.7, 0.9))  # needs SOM: without it there is no M to threshold

    def __init__(self, *, channels: int, som: bool, threshold: float = 0.0):
        super().__init__()
        self.channels, self.som, self.threshold = channels, som, threshold

    def forward(self, x, m, is_ego, ctx: CommContext) -> CommResult:
        c = self.channels + (1 if self.som else 0)
        hw = x.shape[-2] * x.shape[-1]
        if self.threshold <= 0:
            return CommResult(x, m, _messages(is_ego, lambda i: feature_message(c, hw, hw, torch.float32, False)))
        keep = (m > self.threshold).to(x.dtype)
        keep[is_ego] = 1.0
        cells = keep.flatten(1).sum(1).long().tolist()
        return CommResult(x * keep, m * keep,
                          _messages(is_ego, lambda i: feature_message(c, cells[i], hw, torch.float32, True)))


__all__ = ["COMMS", "CommContext", "CommResult", "ConfidenceMap", "ConfidenceSelectComm", "DenseComm", "Message", "build_comm",
           "gaussian_kernel", "register_comm", "select_cells"]
