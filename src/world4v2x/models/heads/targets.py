"""CenterPoint targets: CornerNet Gaussian radius, heatmap drawing, regression targets (pure)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BEVGrid:
    """Geometry of the BEV feature maps: origin (xmin, ymin), cell sizes, (H, W)."""

    xmin: float
    ymin: float
    cell_x: float
    cell_y: float
    height: int
    width: int


def gaussian_radius(height: float, width: float, min_overlap: float = 0.1) -> float:
    """CornerNet radius: the largest r such that a box shifted by r keeps IoU >= min_overlap.

    ``height``/``width`` in cells. The three cases are the quadratic roots of CornerNet's paper.
    """
    a1, b1 = 1.0, height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1**2 - 4 * a1 * c1)) / 2
    a2, b2 = 4.0, 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + math.sqrt(b2**2 - 4 * a2 * c2)) / 2
    a3, b3 = 4 * min_overlap, -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def draw_gaussian(heatmap: np.ndarray, cx: int, cy: int, radius: int) -> np.ndarray:
    """Draws exp(-(dx^2 + dy^2) / (2 sigma^2)), sigma = (2r + 1) / 6, by element-wise max (in place)."""
    d = 2 * radius + 1
    sigma = d / 6.0
    ys, xs = np.ogrid[-radius : radius + 1, -radius : radius + 1]
    g = np.exp(-(xs * xs + ys * ys) / (2 * sigma * sigma))
    g[g < np.finfo(g.dtype).eps * g.max()] = 0
    h, w = heatmap.shape
    left, right = min(cx, radius), min(w - cx, radius + 1)
    top, bottom = min(cy, radius), min(h - cy, radius + 1)
    if left + right <= 0 or top + bottom <= 0:
        return heatmap
    region = heatmap[cy - top : cy + bottom, cx - left : cx + right]
    np.maximum(region, g[radius - top : radius + bottom, radius - left : radius + right], out=region)
    return heatmap


def _cell_and_radius(b, grid: BEVGrid, min_overlap: float, min_radius: int):
    """(fx, fy, ix, iy, radius) of a box's centre cell, or None off the grid / with no extent."""
    fx = (b[0] - grid.xmin) / grid.cell_x
    fy = (b[1] - grid.ymin) / grid.cell_y
    ix, iy = int(math.floor(fx)), int(math.floor(fy))
    if not (0 <= ix < grid.width and 0 <= iy < grid.height) or b[3] <= 0 or b[4] <= 0:
        return None
    r = gaussian_radius(b[4] / grid.cell_y, b[3] / grid.cell_x, min_overlap)
    return fx, fy, ix, iy, max(min_radius, int(r))


def dont_care_map(dc_boxes: np.ndarray, grid: BEVGrid, min_overlap: float = 0.1, min_radius: int = 2) -> np.ndarray:
    """(K, 7) don't-care boxes -> (H, W) bool: the cells their heatmap Gaussian would cover."""
    dc = np.zeros((grid.height, grid.width), np.float32)
    for b in np.asarray(dc_boxes, dtype=np.float64).reshape(-1, 7):
        c = _cell_and_radius(b, grid, min_overlap, min_radius)
        if c is not None:
            draw_gaussian(dc, c[2], c[3], c[4])
    return dc > 0


def build_targets(gt_boxes: np.ndarray, grid: BEVGrid, max_objects: int, min_overlap: float = 0.1, min_radius: int = 2,
                  weights: np.ndarray | None = None) -> dict:
    """(M, 7) boxes in the ego frame -> targets on the BEV grid.

    heatmap (H, W) float32; ``index`` (K,) flat cell index; ``mask`` (K,) bool; ``offset`` (K, 2)
    sub-cell offset; ``z`` (K, 1); ``size`` (K, 3) log sizes; ``rot`` (K, 2) sin, cos.
    Boxes whose centre lies off the grid are skipped. With ``weights`` (M,) also ``weight`` (K,)
    (each target's weight in the regressions) and ``pos_weight`` (H, W) (its weight at its peak
    cell in the heatmap's positive term, the only cells that term reads; 0 elsewhere; two boxes on
    one cell: the larger).
    """
    k = max_objects
    hm = np.zeros((grid.height, grid.width), np.float32)
    out = {"heatmap": hm, "index": np.zeros(k, np.int64), "mask": np.zeros(k, bool), "offset": np.zeros((k, 2), np.float32),
           "z": np.zeros((k, 1), np.float32), "size": np.zeros((k, 3), np.float32), "rot": np.zeros((k, 2), np.float32)}
    boxes = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 7)
    if weights is not None:
        weights = np.asarray(weights, np.float32).reshape(-1)
        if len(weights) != len(boxes):
            raise ValueError(f"build_targets: {len(weights)} weights for {len(boxes)} boxes")
        out["weight"] = np.zeros(k, np.float32)
        out["pos_weight"] = np.zeros((grid.height, grid.width), np.float32)
    n = 0
    for j, b in enumerate(boxes):
        if n >= k:
            break
        c = _cell_and_radius(b, grid, min_overlap, min_radius)
        if c is None:
            continue
        fx, fy, ix, iy, radius = c
        draw_gaussian(hm, ix, iy, radius)
        out["index"][n] = iy * grid.width + ix
        out["mask"][n] = True
        out["offset"][n] = (fx - ix, fy - iy)
        out["z"][n] = b[2]
        out["size"][n] = np.log(b[3:6])
        out["rot"][n] = (math.sin(b[6]), math.cos(b[6]))
        if weights is not None:
            out["weight"][n] = weights[j]
            out["pos_weight"][iy, ix] = max(out["pos_weight"][iy, ix], weights[j])
        n += 1
    return out


def batch_targets(gt_boxes, gt_mask, grid: BEVGrid, max_objects: int, min_overlap: float = 0.1, min_radius: int = 2,
                  dc_boxes=None, dc_mask=None, gt_weights=None) -> dict:
    """(B, G, 7) padded GT tensors + (B, G) mask -> dict of stacked target tensors (same device);
    with don't-care boxes (B, K, 7) + mask also ``ignore`` (B, H, W) bool (``dont_care_map``);
    with ``gt_weights`` (B, G) also ``weight`` and ``pos_weight`` (``build_targets``)."""
    import torch

    dev = gt_boxes.device
    boxes = gt_boxes.detach().cpu().numpy()
    mask = gt_mask.detach().cpu().numpy()
    w = None if gt_weights is None else gt_weights.detach().cpu().numpy()
    per = [build_targets(boxes[b][mask[b]], grid, max_objects, min_overlap, min_radius,
                         None if w is None else w[b][mask[b]]) for b in range(len(boxes))]
    if dc_boxes is not None:
        dcb, dcm = dc_boxes.detach().cpu().numpy(), dc_mask.detach().cpu().numpy()
        for b, p in enumerate(per):
            p["ignore"] = dont_care_map(dcb[b][dcm[b]], grid, min_overlap, min_radius)
    return {k: torch.from_numpy(np.stack([p[k] for p in per])).to(dev) for k in per[0]}
