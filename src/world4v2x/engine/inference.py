"""A trained model ready to run: its checkpoint loaded, its config with the overrides that may
change on trained weights, the device and memory format, and its boxes decoded. What ``eval``,
``sweep``, ``bandwidth``, ``export`` and the Python API (``api.StreamingDetector``) share."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from ..config import Config, ConfigError, config_from_dict, config_to_dict, merge_dicts, parse_overrides
from ..eval import postprocess
from ..eval.evidence import EvidenceGate, peak_within
from ..models import build_model
from ..models.compositions import ego_only
from ..precision import use_channels_last
from .checkpoint import checkpoint_config, load_checkpoint, load_model_state


# what may change on a trained checkpoint: the setting it is evaluated in, the protocol, the
# post-processing, how it runs. Anything else (voxel size, ranges of the grid, channels, the
# stages ...) changes what the weights mean and is refused.
# What is sent (each communication module's ``SEND_KEYS``, models/comm) may change too.
EVAL_SAFE = ("wild.", "data.root", "data.eval_range", "data.comm_range", "data.max_agents", "data.protocol",
             "data.use_cache", "data.gt", "data.recent_frames", "post.", "compute.", "model.cdr.inference_noise",
             "model.head.top_k", "train.num_workers")


def eval_overridable() -> tuple:
    """The keys (``a.`` = every key under ``a``) an evaluation may override on a checkpoint."""
    from ..models.comm import send_keys

    return EVAL_SAFE + send_keys()


def _flat_keys(d: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.extend(_flat_keys(v, key + ".") if isinstance(v, dict) else [key])
    return out


def check_eval_overrides(overrides: list[str], where: str) -> dict:
    """Parses ``key=value`` overrides for a trained model; refuses the keys that would change
    what its weights mean (naming them and listing what is allowed)."""
    parsed = parse_overrides(overrides)
    allowed = eval_overridable()
    bad = [k for k in _flat_keys(parsed) if not any(k == a or (a.endswith(".") and k.startswith(a)) for a in allowed)]
    if bad:
        raise ConfigError(f"{where}: override(s) {', '.join(bad)} would change what the trained weights mean; on a "
                          f"checkpoint only these may change: {', '.join(a + '*' if a.endswith('.') else a for a in allowed)}")
    return parsed


def trained_config(ck: dict, overrides: list[str] | None = None, data_root: str | None = None, name: str | None = None):
    """A checkpoint's stored config with eval-safe overrides (``check_eval_overrides``), the data
    root and the row name applied, checked again as a whole."""
    raw = config_to_dict(checkpoint_config(ck))
    if overrides:
        raw = merge_dicts(raw, check_eval_overrides(overrides, f"{ck['path']} + command line"))
    if data_root is not None:
        raw["data"]["root"] = str(data_root)
    if name is not None:
        raw["name"] = name
    return config_from_dict(raw, where=f"{ck['path']} + command line")


def load_trained(path, overrides: list[str] | None = None, data_root: str | None = None, device=None):
    """Checkpoint (file or run folder) -> (model on ``device``, its config with overrides applied)."""
    ck = load_checkpoint(path, map_location="cpu")
    cfg = trained_config(ck, overrides, data_root)
    model = build_model(cfg)
    load_model_state(model, ck)
    dev = torch.device(device) if device is not None else default_device()
    to_memory_format(model.to(dev), cfg, dev).eval()
    return model, cfg, ck


def to_memory_format(model: nn.Module, cfg: Config, device: torch.device) -> nn.Module:
    """Channels-last conv weights where the conv stages run channels-last (``use_channels_last``)."""
    if use_channels_last(cfg.compute.channels_last, cfg.compute.precision, device):
        model.to(memory_format=torch.channels_last)
    return model


def default_device() -> torch.device:
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def _communicating(net, batch):
    """The agents whose evidence reaches the ego: the ego alone where nothing is sent (``single``;
    late fusion's agents send their boxes, so their occupancy grids can travel with them)."""
    comp = getattr(net, "composition", None)  # a World4V2X or its ONNX Runtime backend
    return ego_only(batch) if comp is not None and comp.ego_only and not comp.own_inference else batch


def forget_unobserved(net, gate: EvidenceGate) -> int:
    """``post.evidence_memory``: clears the carried memory (TCE's hidden state and fed-back map,
    ego frame of this frame) in the cells where ``gate`` found no evidence in its window, so that
    the next frame starts there from an empty memory. Returns the cells cleared (all samples)."""
    if not hasattr(net, "_state"):
        raise ValueError("post.evidence_memory: this backend does not expose its memory (the ONNX Runtime "
                         "backend keeps its own); evaluate the checkpoint with the torch backend")
    state = net._state
    if state is None or not state.hidden:
        return 0  # no TCE memory to clear (a frame-wise model, or history fusion only)
    h, w = state.hidden[0].shape[-2:]
    ev = torch.from_numpy(np.stack([gate.evidence_map(i) for i in range(len(state.keys))])).to(state.hidden[0].device)
    # the pillar grid onto the memory's grid: a memory cell keeps where any of its pillar cells has evidence
    keep = torch.nn.functional.adaptive_max_pool2d(ev[:, None].float(), (h, w))
    for t in state.hidden:
        t.mul_(keep.to(t.dtype))
    if state.recon is not None:
        state.recon.mul_(keep.to(state.recon.dtype))
    return int((keep == 0).sum())


def boxes_from_output(out, model, cfg: Config, gate: EvidenceGate | None = None,
                      batch=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """ModelOutput -> per sample post-processed (boxes, scores) in the ego frame (NumPy).

    ``gate``: the stream's ``EvidenceGate`` (``post.evidence_frames`` > 0), fed ``batch`` (the
    frame's input) here, once per frame; the boxes without evidence are dropped. With
    ``post.confirm_score`` > 0 the boxes with evidence in the current frame are kept only where
    the current-frame heatmap (``model.head.current``) reaches it within ``post.confirm_radius``."""
    p = cfg.post
    res = []
    net = model.module if hasattr(model, "module") else model
    raw = net.decode(out)
    confirm = None
    if p.confirm_score > 0:
        if getattr(out, "current", None) is None:
            raise ValueError("post.confirm_score: this model's output has no current-frame heatmap (a checkpoint "
                             "trained with model.head.current: true, run by the torch backend)")
        if gate is None or not gate.enabled:
            raise ValueError("post.confirm_score: the confirmation reads the evidence gate's current frame; "
                             "it needs the stream's enabled gate (post.evidence_frames > 0)")
        confirm = torch.sigmoid(out.current.detach().float())[:, 0].cpu().numpy()
    if gate is not None and gate.enabled:
        if batch is None:
            raise ValueError("boxes_from_output: an enabled evidence gate needs the frame's batch")
        gate.observe(_communicating(net, batch))
        if p.evidence_memory:
            forget_unobserved(net, gate)
    for i, (boxes, scores) in enumerate(raw):
        b, s = postprocess(
            boxes.detach().cpu().double().numpy(), scores.detach().cpu().double().numpy(),
            score_threshold=p.score_threshold, nms_iou=p.nms_iou, nms_pre=p.nms_pre,
            max_detections=p.max_detections, max_box_size=p.max_box_size, eval_range=cfg.data.eval_range,
        )
        if gate is not None and gate.enabled:
            k = gate.keep(i, b)
            b, s = b[k], s[k]
        if confirm is not None:  # the memory's own boxes (no return now) stay
            k = ~gate.keep(i, b, now=True) | (peak_within(confirm[i], net.grid, b[:, :2], p.confirm_radius) >= p.confirm_score)
            b, s = b[k], s[k]
        res.append((b, s))
    return res
