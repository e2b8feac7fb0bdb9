"""Detection losses (inputs as arguments): Gaussian focal loss on the heatmap, L1 on regressions."""

from __future__ import annotations

import torch


def gaussian_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0,
                        ignore: torch.Tensor | None = None, pos_weight: torch.Tensor | None = None) -> torch.Tensor:
    """CenterNet focal loss; ``logits`` and ``target`` (B, 1, H, W); normalised by the positives.
    ``ignore`` (B, 1, H, W) bool: cells that are no negatives (don't-care footprints);
    ``pos_weight`` (B, 1, H, W): each positive cell's weight (the normaliser stays their count)."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).to(p.dtype)
    neg = 1 - pos
    if ignore is not None:
        neg = neg * (~ignore).to(p.dtype)
    pos_loss = -torch.log(p) * (1 - p) ** alpha * pos
    if pos_weight is not None:
        pos_loss = pos_loss * pos_weight.to(p.dtype)
    neg_loss = -torch.log(1 - p) * p**alpha * (1 - target) ** beta * neg
    n = pos.sum().clamp(min=1.0)
    return (pos_loss.sum() + neg_loss.sum()) / n


def gather_regression(pred: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(B, k, H, W) maps, (B, K) flat indices -> (B, K, k)."""
    b, k = pred.shape[:2]
    flat = pred.view(b, k, -1)
    return flat.gather(2, index[:, None].expand(-1, k, -1)).transpose(1, 2)


def detection_loss(maps: dict, targets: dict, *, heatmap_weight: float, offset_weight: float, z_weight: float,
                   size_weight: float, rot_weight: float, focal_alpha: float = 2.0, focal_beta: float = 4.0) -> dict:
    """Weighted CenterPoint loss. ``targets`` holds tensors from ``build_targets`` stacked over B."""
    ignore = targets["ignore"][:, None] if "ignore" in targets else None
    pos_w = targets["pos_weight"][:, None] if "pos_weight" in targets else None
    hm = gaussian_focal_loss(maps["heatmap"], targets["heatmap"][:, None], focal_alpha, focal_beta, ignore, pos_w)
    mask = targets["mask"].to(maps["heatmap"].dtype)[..., None]
    n = mask.sum().clamp(min=1.0)
    if "weight" in targets:  # per-target weights (``loss.hidden_weight``); the normaliser stays the count
        mask = mask * targets["weight"].to(mask.dtype)[..., None]
    terms = {"heatmap": heatmap_weight * hm}
    for name, w in (("offset", offset_weight), ("z", z_weight), ("size", size_weight), ("rot", rot_weight)):
        pred = gather_regression(maps[name], targets["index"])
        terms[name] = w * (torch.abs(pred - targets[name]) * mask).sum() / n
    terms["total"] = sum(terms.values())
    return terms
