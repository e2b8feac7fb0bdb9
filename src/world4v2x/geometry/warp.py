"""The one BEV warp: used for V2X communication AND for the world memory's ego-motion update.

A BEV map ``(C, H, W)`` covers ``[xmin, xmax] x [ymin, ymax]`` of its agent's frame; column ``w``
is along +x, row ``h`` along +y, ``align_corners=False`` (the normalised range [-1, 1] spans the
outer cell edges). To move a map from frame ``a`` into frame ``b`` with ``T = T(a->b)`` we sample,
for each output cell at position ``p_b``, the input at ``p_a = inv(T) p_b``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def bev_affine(t_src_to_dst: torch.Tensor, bev_range) -> torch.Tensor:
    """(..., 4, 4) transforms src->dst -> (..., 2, 3) ``affine_grid`` thetas (same dtype/device).

    ``bev_range`` = (xmin, ymin, xmax, ymax) of the maps in metres.
    """
    t = t_src_to_dst
    inv_r = t[..., :2, :2].transpose(-1, -2)  # yaw-only part, inverse of the rotation
    inv_t = -(inv_r @ t[..., :2, 3:4])[..., 0]
    xmin, ymin, xmax, ymax = [float(v) for v in bev_range]
    s = torch.tensor([(xmax - xmin) / 2.0, (ymax - ymin) / 2.0], dtype=t.dtype, device=t.device)
    c = torch.tensor([(xmax + xmin) / 2.0, (ymax + ymin) / 2.0], dtype=t.dtype, device=t.device)
    # p_a = R' p_b + t'; p = S n + c  =>  n_a = S^-1 R' S n_b + S^-1 (R' c + t' - c)
    a = inv_r * s[None, :] / s[:, None]
    b = ((inv_r @ c[:, None])[..., 0] + inv_t - c) / s
    return torch.cat([a, b[..., None]], dim=-1)


def warp_bev(x: torch.Tensor, t_src_to_dst: torch.Tensor, bev_range, mode: str = "bilinear") -> torch.Tensor:
    """Warps (N, C, H, W) maps by (N, 4, 4) transforms src->dst; cells from outside become 0."""
    theta = bev_affine(t_src_to_dst.to(x.dtype), bev_range)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode=mode, padding_mode="zeros", align_corners=False)


def warp_with_validity(x, t_src_to_dst: torch.Tensor, bev_range):
    """Warps maps and returns ``(warped, valid)`` with valid (N, 1, H, W) bool: cells the source covers.

    ``x`` is one (N, C, H, W) stack, or a list of stacks of the same N, H and W (any C): each is
    sampled on the same grid (no channel concatenation of the inputs, no split of the output) and
    ``warped`` is then the list of the warped stacks."""
    maps = list(x) if isinstance(x, (list, tuple)) else [x]
    theta = bev_affine(t_src_to_dst.to(maps[0].dtype), bev_range)
    grid = F.affine_grid(theta, list(maps[0].shape), align_corners=False)
    warped = [F.grid_sample(v, grid.to(v.dtype), mode="bilinear", padding_mode="zeros", align_corners=False) for v in maps]
    valid = (grid.abs() <= 1.0).all(dim=-1)[:, None]
    return (warped if isinstance(x, (list, tuple)) else warped[0]), valid
