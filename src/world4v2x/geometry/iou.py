"""Rotated BEV IoU, vectorised over box pairs (no Python loop per pair).

The intersection of two convex quadrilaterals is the convex hull of (a) A's corners inside B,
(b) B's corners inside A and (c) the edge-edge crossings. Those up-to-24 candidate points are
ordered by angle around their mean and summed with the shoelace formula. Only pairs whose
bounding circles overlap are evaluated, which makes NMS and matching cheap.
"""

from __future__ import annotations

import numpy as np

from .boxes import boxes_to_bev_corners

_EPS = 1e-9


def _inside(points: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """(P, K, 2) points, (P, 4, 2) CCW quads -> (P, K) bool, inside or on the boundary."""
    a = quads
    b = np.roll(quads, -1, axis=1)
    edge = b - a  # (P, 4, 2)
    rel = points[:, :, None, :] - a[:, None, :, :]  # (P, K, 4, 2)
    cross = edge[:, None, :, 0] * rel[..., 1] - edge[:, None, :, 1] * rel[..., 0]
    return (cross >= -1e-7).all(axis=-1)


def _intersection_area(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """(P, 4, 2) x (P, 4, 2) CCW quads -> (P,) area of the intersection."""
    p = qa.shape[0]
    a0, a1 = qa, np.roll(qa, -1, axis=1)
    b0, b1 = qb, np.roll(qb, -1, axis=1)
    da = (a1 - a0)[:, :, None, :]  # (P, 4, 1, 2)
    db = (b1 - b0)[:, None, :, :]  # (P, 1, 4, 2)
    diff = b0[:, None, :, :] - a0[:, :, None, :]  # (P, 4, 4, 2)
    denom = da[..., 0] * db[..., 1] - da[..., 1] * db[..., 0]
    safe = np.where(np.abs(denom) < _EPS, 1.0, denom)
    t = (diff[..., 0] * db[..., 1] - diff[..., 1] * db[..., 0]) / safe
    u = (diff[..., 0] * da[..., 1] - diff[..., 1] * da[..., 0]) / safe
    ok = (np.abs(denom) >= _EPS) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    cross_pts = a0[:, :, None, :] + t[..., None] * da  # (P, 4, 4, 2)
    pts = np.concatenate([qa, qb, cross_pts.reshape(p, 16, 2)], axis=1)  # (P, 24, 2)
    valid = np.concatenate([_inside(qa, qb), _inside(qb, qa), ok.reshape(p, 16)], axis=1)
    n = valid.sum(axis=1)
    w = valid.astype(np.float64)
    centre = (pts * w[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None]
    ang = np.arctan2(pts[..., 1] - centre[:, None, 1], pts[..., 0] - centre[:, None, 0])
    ang = np.where(valid, ang, np.inf)
    order = np.argsort(ang, axis=1, kind="stable")
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    valid = np.take_along_axis(valid, order, axis=1)
    # invalid slots (sorted to the end) repeat the first point: their shoelace terms vanish
    pts = np.where(valid[..., None], pts, pts[:, :1, :])
    nxt = np.roll(pts, -1, axis=1)
    area = 0.5 * np.abs((pts[..., 0] * nxt[..., 1] - pts[..., 1] * nxt[..., 0]).sum(axis=1))
    return np.where(n >= 3, area, 0.0)


def _check_boxes(b, name: str) -> np.ndarray:
    arr = np.asarray(b, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"{name} must be (N, 7) boxes (x, y, z, dx, dy, dz, yaw), got shape {arr.shape}")
    return arr


def bev_iou(boxes_a, boxes_b, chunk: int = 200_000) -> np.ndarray:
    """Rotated IoU of the BEV footprints: (N, 7) x (M, 7) -> (N, M) float64."""
    a = _check_boxes(boxes_a, "boxes_a")
    b = _check_boxes(boxes_b, "boxes_b")
    out = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return out
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    d2 = (a[:, None, 0] - b[None, :, 0]) ** 2 + (a[:, None, 1] - b[None, :, 1]) ** 2
    ii, jj = np.nonzero(d2 < (ra[:, None] + rb[None, :]) ** 2)
    if len(ii) == 0:
        return out
    ca, cb = boxes_to_bev_corners(a), boxes_to_bev_corners(b)
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    for s in range(0, len(ii), chunk):
        i, j = ii[s : s + chunk], jj[s : s + chunk]
        inter = _intersection_area(ca[i], cb[j])
        union = area_a[i] + area_b[j] - inter
        out[i, j] = np.where(union > 0, inter / np.maximum(union, _EPS), 0.0)
    return out
