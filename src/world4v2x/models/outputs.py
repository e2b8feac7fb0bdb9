"""What the model carries between frames (``WorldState``) and returns (``ModelOutput``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class WorldState:
    """Recurrent state carried between frames, in the ego frame of the last frame.

    hidden: per ConvGRU layer (B, Ch, H, W) (TCE); recon: F(t-1) (B, D, H, W) (TCE); keys:
    (scenario, ego) per sample, to reset when either changes; history: the ego's own maps of the
    previous frames, newest first, (B, D, H, W) each, with history_valid (B, K) (fusions with
    ``history_frames``); memory: per sample, agent id -> (D, H, W) the last map received from it
    (stateful communication, e.g. CoST); evidence: per sample (N, 3) [x, y, age in frames] the
    remembered car-height returns, cell centres in the ego frame (``model.tce.evidence_frames``),
    None otherwise.
    """

    hidden: list
    recon: torch.Tensor | None
    keys: list = field(default_factory=list)
    history: list = field(default_factory=list)
    history_valid: torch.Tensor | None = None
    memory: list | None = None
    evidence: torch.Tensor | None = None

    def to_dict(self) -> dict:
        """Plain tensors, lists and dicts (what a ``weights_only`` checkpoint can hold)."""
        return {"hidden": list(self.hidden), "recon": self.recon, "keys": [list(k) for k in self.keys],
                "history": list(self.history), "history_valid": self.history_valid,
                "memory": None if self.memory is None else [dict(d) for d in self.memory], "evidence": None if self.evidence is None else list(self.evidence)}

    @classmethod
    def from_dict(cls, d: dict, device=None) -> "WorldState":
        state = cls(list(d["hidden"]), d["recon"], [tuple(k) for k in d["keys"]], list(d["history"]), d["history_valid"],
                    None if d["memory"] is None else [dict(m) for m in d["memory"]],
                    None if d.get("evidence") is None else list(d["evidence"]))
        return state if device is None else state.map_tensors(lambda t: t.to(device))

    def map_tensors(self, fn) -> "WorldState":
        """The same state with ``fn`` applied to every tensor it holds (the keys are shared)."""
        def opt(t):
            return None if t is None else fn(t)

        return WorldState([fn(h) for h in self.hidden], opt(self.recon), list(self.keys), [fn(h) for h in self.history],
                          opt(self.history_valid),
                          None if self.memory is None else [{k: fn(v) for k, v in d.items()} for d in self.memory],
                          None if self.evidence is None else [fn(e) for e in self.evidence])

    def detach(self) -> "WorldState":
        return self.map_tensors(lambda t: t.detach())


@dataclass
class ModelOutput:
    """Raw head maps plus what evaluation and the figures need (all in the ego frame)."""

    maps: dict
    x_hat: torch.Tensor  # (B, D, H, W) aggregated map
    m_hat: torch.Tensor  # (B, 1, H, W) aggregated observability
    belief: torch.Tensor | None  # (B, Ch, H, W) temporal belief h (None without TCE)
    recon: torch.Tensor  # (B, D, H, W) what the head saw: F(t) (or X^ without CDR)
    messages: list  # per sample: the Message of every non-ego agent (eval.comm counts the bytes)
    state: WorldState | None  # None for models without memory
    # training only, with model.cdr.denoise_loss_weight > 0: the denoising loss of this frame
    denoise_loss: torch.Tensor | None = None
    # late fusion only: per sample (boxes (K, 7), scores (K,)) of all agents in the ego frame,
    # before NMS; evaluation post-processes these instead of decoding ``maps``
    boxes: list | None = None
    # with model.head.current: the current-frame heatmap logits (B, 1, H, W) on X^ (post.confirm_score)
    current: torch.Tensor | None = None
