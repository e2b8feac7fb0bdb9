"""Points -> pillars, vectorised (NumPy), in each agent's own LiDAR frame."""

from __future__ import annotations

import numpy as np


def voxelize(points: np.ndarray, lidar_range, voxel_size, max_points: int, max_pillars: int,
             rng: np.random.Generator | None = None):
    """Groups (N, 4) points into BEV pillars.

    Returns ``(features (P, T, 4) float32, coords (P, 2) int64 as (iy, ix), counts (P,) int64)``
    with T = ``max_points``. Points outside ``lidar_range`` are cropped; a pillar keeps its first
    ``max_points`` points (in a random order when ``rng`` is given, else file order); when more
    than ``max_pillars`` pillars are occupied a random subset is kept (``rng``) or the densest.
    """
    r = np.asarray(lidar_range, dtype=np.float64)
    v = np.asarray(voxel_size, dtype=np.float64)
    nx, ny = int(round((r[3] - r[0]) / v[0])), int(round((r[4] - r[1]) / v[1]))
    pts = np.asarray(points, dtype=np.float32)
    keep = (
        (pts[:, 0] >= r[0]) & (pts[:, 0] < r[3]) & (pts[:, 1] >= r[1]) & (pts[:, 1] < r[4])
        & (pts[:, 2] >= r[2]) & (pts[:, 2] < r[5])
    )
    idx = np.flatnonzero(keep)
    if rng is not None and len(idx):
        idx = idx[rng.permutation(len(idx))]
    pts = pts[idx]  # the crop (and the shuffle) in one gather
    if len(pts) == 0:
        return np.zeros((0, max_points, 4), np.float32), np.zeros((0, 2), np.int64), np.zeros((0,), np.int64)
    ix = np.clip(((pts[:, 0] - r[0]) / v[0]).astype(np.int64), 0, nx - 1)
    iy = np.clip(((pts[:, 1] - r[1]) / v[1]).astype(np.int64), 0, ny - 1)
    lin = iy * nx + ix
    order = _stable_argsort_cells(lin, nx * ny)
    lin_s = lin[order]
    # pillars from the one sort (np.unique would sort again)
    start = np.flatnonzero(np.r_[True, lin_s[1:] != lin_s[:-1]])
    uniq = lin_s[start]
    counts = np.diff(np.r_[start, len(lin_s)])
    # rank of each point inside its pillar
    pillar_of = np.repeat(np.arange(len(uniq)), counts)
    rank = np.arange(len(lin_s)) - start[pillar_of]
    if len(uniq) > max_pillars:
        sel = rng.permutation(len(uniq))[:max_pillars] if rng is not None else np.argsort(-counts, kind="stable")[:max_pillars]
        sel = np.sort(sel)
        remap = np.full(len(uniq), -1)
        remap[sel] = np.arange(len(sel))
        uniq, counts = uniq[sel], counts[sel]
        new_pillar = remap[pillar_of]
    else:
        new_pillar = pillar_of
    ok = (rank < max_points) & (new_pillar >= 0)
    feats = np.zeros((len(uniq) * max_points, 4), np.float32)
    feats[new_pillar[ok] * max_points + rank[ok]] = pts[order[ok]]  # one flat index: a faster fill
    feats = feats.reshape(len(uniq), max_points, 4)
    coords = np.stack([uniq // nx, uniq % nx], axis=1).astype(np.int64)
    return feats, coords, np.minimum(counts, max_points).astype(np.int64)


def _stable_argsort_cells(lin: np.ndarray, cells: int) -> np.ndarray:
    """``np.argsort(lin, kind="stable")`` for cell indices in [0, cells): NumPy's stable sort of
    16-bit keys is a radix sort (about 10x its sort of int64 keys), so the keys go as 16-bit
    digits, one stable pass per digit from the lowest (an LSD radix sort; the same order)."""
    if cells <= 1 << 16:
        return np.argsort(lin.astype(np.uint16), kind="stable")
    order = np.arange(len(lin))
    shift = 0
    while (cells - 1) >> shift:
        digit = ((lin[order] >> shift) & 0xFFFF).astype(np.uint16)
        order = order[np.argsort(digit, kind="stable")]
        shift += 16
    return order
