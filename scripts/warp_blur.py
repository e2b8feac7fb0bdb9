"""How much of a car the memory's ego-motion warp keeps (no model runs).

The world memory is resampled (bilinear, ``geometry.warp.warp_bev``) into the ego's new frame at
every frame, so what it holds of a car is blurred once per frame. This puts a car-sized footprint
(4.5 x 1.9 m, area coverage per cell) into the ego's BEV map at a few places, warps it frame after
frame with a split's true ego motions, and compares it with one warp by the composed motion (what
an exact memory would hold at the same place): the share of the exact footprint's mean and of its
peak that is left after 1, 2, 5, 10 and 20 frames.

    python scripts/warp_blur.py --data data/urban [--split test] [--config urban] [--scenarios N]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from world4v2x.config import load_config
from world4v2x.data import CoopDataset
from world4v2x.geometry.warp import warp_bev

AFTER = (1, 2, 5, 10, 20)
PLACES = ((8.0, 6.0), (-15.0, -4.0), (20.0, 3.0))  # ego-frame metres: ahead, behind, far ahead


def car_footprint(x: torch.Tensor, y: torch.Tensor, cx: float, cy: float, cell: float, length: float = 4.5,
                  width: float = 1.9) -> torch.Tensor:
    """(H, W) cell-centre coordinates -> the share of each cell an axis-aligned car covers (4 x 4
    samples per cell)."""
    m = torch.zeros_like(x)
    offsets = [f * cell for f in (-0.375, -0.125, 0.125, 0.375)]
    for dx in offsets:
        for dy in offsets:
            m += (((x + dx - cx).abs() <= length / 2) & ((y + dy - cy).abs() <= width / 2)).to(m.dtype)
    return m / 16


def kept(motions: list, bev_range, cell: float, after=AFTER, places=PLACES, stride: int = 7) -> dict:
    """Per frame count in ``after``: (mean over the exact footprint, peak) of the repeatedly warped
    car over the exactly warped one, one pair per (start frame, place) whose exact footprint is
    still on the map. ``motions``: (4, 4) ego motions T(ego t-1 -> ego t) of consecutive frames."""
    xmin, ymin, xmax, ymax = bev_range
    w, h = int(round((xmax - xmin) / cell)), int(round((ymax - ymin) / cell))
    x, y = torch.meshgrid((torch.arange(w) + 0.5) * cell + xmin, (torch.arange(h) + 0.5) * cell + ymin, indexing="xy")
    out = {k: [] for k in after}
    for start in range(0, len(motions) - max(after) + 1, stride):
        for cx, cy in places:
            m0 = car_footprint(x, y, cx, cy, cell)[None, None]
            m, comp = m0.clone(), torch.eye(4)
            for k in range(1, max(after) + 1):
                t = torch.as_tensor(motions[start + k - 1], dtype=torch.float32)
                m, comp = warp_bev(m, t[None], bev_range), t @ comp
                if k in out:
                    exact = warp_bev(m0, comp[None], bev_range)[0, 0]
                    inside = exact > 0.5
                    if inside.any():
                        out[k].append((float(m[0, 0][inside].mean() / exact[inside].mean()),
                                       float(m.max() / exact.max())))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--config", default="urban")
    ap.add_argument("--scenarios", type=int, default=0, help="the first N scenarios (0: all)")
    a = ap.parse_args(argv)
    cfg = load_config(a.config, [f"data.root={a.data}"])
    ds = CoopDataset(cfg.data, cfg.wild, a.split)
    r = cfg.data.lidar_range
    bev_range, cell = (r[0], r[1], r[3], r[4]), float(cfg.bev_cell[0])
    pooled = {k: [] for k in AFTER}
    scns = ds.scenarios[:a.scenarios] if a.scenarios else ds.scenarios
    for scn in scns:
        ego = scn.cavs[0]
        motions = [ds.ego_motion(scn, t, ego) for t in range(1, len(scn))]
        after = tuple(k for k in AFTER if k <= len(motions))  # a short scenario: the counts it holds
        for k, v in kept(motions, bev_range, cell, after).items():
            pooled[k] += v
        speed = np.mean([np.linalg.norm(np.asarray(m)[:2, 3]) for m in motions]) if motions else 0.0
        print(f"{scn.name}: ego {speed * 10:.1f} m/s on average")
    print(f"\nwhat is left of a car after repeated warps ({len(scns)} scenarios, {cell:g} m cells):")
    print("| warps | footprint mean | peak | pairs |\n|---|---|---|---|")
    for k, v in pooled.items():
        if v:
            v = np.asarray(v)
            print(f"| {k} | {v[:, 0].mean():.3f} | {v[:, 1].mean():.3f} | {len(v)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
