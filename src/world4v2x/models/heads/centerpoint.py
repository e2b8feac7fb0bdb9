"""CenterPoint head (vehicle class): heatmap, sub-cell offset, z, log-size, sin/cos yaw. The head
owns its method: it assigns its targets and returns its loss (``get_loss``, OpenPCDet's shape) and
decodes its boxes (``decode``)."""

from __future__ import annotations

import torch
import torch.nn as nn

from ...losses import detection_loss, gaussian_focal_loss
from .decode import decode_boxes
from .targets import BEVGrid, batch_targets

HEAD_CHANNELS = {"heatmap": 1, "offset": 2, "z": 1, "size": 3, "rot": 2}


class CenterPointHead(nn.Module):
    def __init__(self, *, in_channels: int, channels: int = 64, min_overlap: float = 0.1, min_radius: int = 2,
                 loss_weights: dict | None = None, top_k: int = 100):
        super().__init__()
        self.min_overlap, self.min_radius, self.top_k = min_overlap, min_radius, top_k
        self.loss_weights = dict(loss_weights or {"heatmap_weight": 1.0, "offset_weight": 1.0, "z_weight": 1.0,
                                                  "size_weight": 1.0, "rot_weight": 1.0})
        # ``loss.hidden_weight``: a weight of the targets, not of a term (``assign`` applies it)
        self.hidden_weight = float(self.loss_weights.pop("hidden_weight", 1.0))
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

    def assign(self, gt_boxes: torch.Tensor, gt_mask: torch.Tensor, grid: BEVGrid,
               dc_boxes: torch.Tensor | None = None, dc_mask: torch.Tensor | None = None,
               gt_age: torch.Tensor | None = None) -> dict:
        """Targets of padded GT boxes (B, G, 7) with mask (B, G) on ``grid`` (CornerNet radius,
        ``min_overlap`` / ``min_radius``). Don't-care boxes (``dc_boxes`` (B, K, 7), ``dc_mask``)
        take their heatmap footprint out of the negatives. With ``hidden_weight`` other than 1 the
        boxes out of sight now (``gt_age`` (B, G) > 0) carry that weight in the loss."""
        weights = None
        if self.hidden_weight != 1.0:
            if gt_age is None:
                raise ValueError("loss.hidden_weight needs the ground truth's occlusion ages (data.gt=recent)")
            weights = 1.0 + (self.hidden_weight - 1.0) * (gt_age > 0).float()
        return batch_targets(gt_boxes, gt_mask, grid, gt_boxes.shape[1] + 1, self.min_overlap, self.min_radius,
                             dc_boxes, dc_mask, weights)

    def get_loss(self, maps: dict, gt_boxes: torch.Tensor, gt_mask: torch.Tensor, grid: BEVGrid,
                 dc_boxes: torch.Tensor | None = None, dc_mask: torch.Tensor | None = None,
                 targets: dict | None = None) -> dict:
        """The CenterPoint loss of ``maps`` against the GT (``assign``; or ``targets`` assigned
        already): the weighted focal + L1 terms, a dict of terms with ``total``."""
        tg = targets if targets is not None else self.assign(gt_boxes, gt_mask, grid, dc_boxes, dc_mask)
        return detection_loss(maps, tg, **self.loss_weights)

    def heatmap_loss(self, logits: torch.Tensor, targets: dict) -> torch.Tensor:
        """The weighted focal term alone, for another heatmap (B, 1, H, W) on the same targets."""
        ignore = targets["ignore"][:, None] if "ignore" in targets else None
        return self.loss_weights["heatmap_weight"] * gaussian_focal_loss(logits, targets["heatmap"][:, None], ignore=ignore)

    def decode(self, maps: dict, grid: BEVGrid) -> list:
        """Raw maps -> per sample (boxes (K, 7), scores (K,)): the ``top_k`` heatmap peaks."""
        return decode_boxes(maps, grid, self.top_k)


def heatmap_branch(in_channels: int, channels: int) -> nn.Sequential:
    """A heatmap alone (the head's heatmap branch behind its shared conv): (B, D, H, W) -> (B, 1,
    H, W) logits, with the focal-loss prior."""
    net = nn.Sequential(nn.Conv2d(in_channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels), nn.ReLU(),
                        nn.Conv2d(channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels), nn.ReLU(),
                        nn.Conv2d(channels, 1, 1))
    nn.init.constant_(net[-1].bias, -2.19)
    return net
