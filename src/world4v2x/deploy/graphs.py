"""The two graphs a deployment runs, as PyTorch modules over a trained ``World4V2X``.

A deployment splits the work where the radio splits it:

- **agent graph** (every agent, the ego too, on its own cloud in its own frame): pillars ->
  PointPillars -> SOM -> what it sends. Inputs ``pillars`` (P, T, 4), ``coords`` (P, 2)
  (iy, ix) int64, ``counts`` (P,) int64 (the voxeliser's output for one agent,
  ``data.voxelize``) and ``send_threshold`` (1,) float (the dense message keeps the cells whose
  M_j exceeds it; the ego passes -1, it keeps everything). Outputs ``x`` (1, D, H, W) = X_j M_j
  and ``m`` (1, 1, H, W) = M_j, zero where not sent.
- **ego graph**: row 0 the ego's own ``x`` / ``m``, rows 1.. what each other agent sent, ``t``
  (N, 4, 4) T(j -> ego) from the transmitted poses (row 0 the identity), ``motion`` (1, 4, 4)
  T(ego t-1 -> ego t) and the memory of the previous frame (``hidden_<l>`` (1, Ch, H, W) per
  ConvGRU layer and ``recon`` (1, D, H, W), zeros at a scene start) -> the V2X warp,
  validity-aware aggregation, TCE, CDR, the CenterPoint head and its top-k decoding: ``boxes``
  (K, 7), ``scores`` (K,) before NMS, and the memory out (same names with ``_out``).

An input a model does not use is left out of its graph by the exporter (without TCE the ego motion,
without TCE and CDR also ``m``); the manifest lists the inputs each graph kept, and the runtime
feeds only those.

Both graphs call the model's own stages (``aggregate_and_refine`` is the same method the PyTorch
forward runs), so the composition is written once. The number of agents and of pillars is free.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from ..geometry.warp import warp_bev, warp_with_validity
from ..models.encoder import scatter_to_bev
from ..models.heads.decode import decode_boxes


class ExportError(ValueError):
    """A model (or setting) the exported graphs do not cover; the message names the key."""


def check_exportable(model, cfg) -> None:
    """Refuses what the two graphs do not compute, naming the config key and what is covered."""
    m = cfg.model
    covered = "World4V2X and its ablations (dense communication, a fusion without context, any of SOM/TCE/CDR), single and early"
    if m.mode not in ("cooperative", "single", "early"):
        raise ExportError(f"model.mode={m.mode}: the ONNX export covers {covered}")
    if m.comm.type != "dense":
        raise ExportError(f"model.comm.type={m.comm.type}: the ONNX export covers {covered}")
    if getattr(model.fusion, "uses_context", False) or model.history_frames > 0:
        raise ExportError(f"model.fusion.type={m.fusion.type}: it reads delays, history or side maps; the ONNX export covers {covered}")
    if m.tce.enabled and m.tce.observed_gates:
        raise ExportError("model.tce.observed_gates=true: the agent graph sends no measured observability for the "
                          f"memory's gates; the ONNX export covers {covered} with the paper's gates")
    if m.cdr.enabled and m.cdr.inference_noise:
        raise ExportError("model.cdr.inference_noise=true: the seeded start noise is not part of the exported graph; "
                          "export with model.cdr.inference_noise=false (the shipped setting)")


class AgentGraph(nn.Module):
    """One agent: pillars -> encoder -> SOM -> the message (see the module text)."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, pillars, coords, counts, send_threshold):
        enc = self.model.encoder
        rows = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1)  # (P, 3): row 0, iy, ix
        feats = enc.vfe.forward_dense(pillars, counts, rows)
        x = enc.backbone(scatter_to_bev(feats, rows, 1, enc.nx, enc.ny)).float()
        x, m, _ = self.model.apply_som(x, rows, 1)
        # DenseComm's selection: everything at threshold 0 (also the cells a measured mask zeroes)
        keep = torch.where(send_threshold > 0, (m > send_threshold).to(x.dtype), torch.ones_like(m))
        return x * keep, m * keep


class EgoGraph(nn.Module):
    """The ego: what arrived + its own map + the memory -> boxes before NMS + the memory."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, x, m, t, motion, *memory):
        net = self.model
        rng = net.bev_range
        # every row through one warp (ONNX Runtime's GridSample refuses an empty batch, so the
        # ego's own row is warped by the identity and then replaced by itself)
        warped, ok = warp_with_validity([x, m], t, rng)
        xw = torch.cat([x[:1], warped[0][1:]])
        mw = torch.cat([m[:1], warped[1][1:]])
        valid = torch.cat([torch.ones_like(ok[:1]), ok[1:]])
        hidden = recon = None
        if net.tce is not None:
            hidden = [warp_bev(h, motion, rng) for h in memory[:-1]]
            recon = warp_bev(memory[-1], motion, rng)
        x_hat, _, _, hidden, f, maps, _ = net.aggregate_and_refine(xw, mw, valid, None, hidden, recon, None, None)
        (boxes, scores), = decode_boxes(maps, net.grid, net.top_k)
        if net.tce is None:
            return boxes, scores
        return (boxes, scores, *hidden, net.fed_back(x_hat, f))


def memory_names(model) -> list[str]:
    """The ego graph's memory inputs in order (empty without TCE)."""
    if model.tce is None:
        return []
    return [f"hidden_{i}" for i in range(model.tce.gru_layers)] + ["recon"]


def zero_memory(model, shape_hw) -> list[torch.Tensor]:
    """The memory at a scene start: zeros of each memory input's shape."""
    if model.tce is None:
        return []
    h, w = shape_hw
    return ([torch.zeros(1, model.cond_channels, h, w) for _ in range(model.tce.gru_layers)]
            + [torch.zeros(1, model.channels, h, w)])
