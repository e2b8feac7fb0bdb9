"""Boxes: one convention, ``(x, y, z, dx, dy, dz, yaw)``.

Centre in metres, full sizes ``dx`` (length along the heading), ``dy`` (width), ``dz`` (height),
``yaw`` in radians measured from +x towards +y in the frame's numeric coordinates (for CARLA data
this is the same sense as CARLA's yaw). Corner order of ``boxes_to_corners``: the bottom face
(z - dz/2) front-left, front-right, rear-right, rear-left, then the same four on the top face.
"""

from __future__ import annotations

import numpy as np
import torch

from .transforms import invert_rigid, pose_to_matrix

# unit cube corners in the order documented above ((+x,+y) is "front-left")
_UNIT = np.array(
    [[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1], [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]],
    dtype=np.float64,
)


def vehicle_corners_world(entry: dict) -> np.ndarray:
    """A ``vehicles`` entry of a frame yaml -> (8, 3) corners in the CARLA world.

    ``location + center`` is the box centre (centre offset added in world axes, as the dumps
    do), ``angle = [roll, yaw, pitch]`` in degrees, ``extent`` the half sizes.
    """
    loc = np.asarray(entry["location"], dtype=np.float64)
    ctr = np.asarray(entry["center"], dtype=np.float64)
    ang = np.asarray(entry["angle"], dtype=np.float64)
    ext = np.asarray(entry["extent"], dtype=np.float64)
    if loc.shape != (3,) or ctr.shape != (3,) or ang.shape != (3,) or ext.shape != (3,):
        raise ValueError("vehicle entry needs location, center, angle, extent with 3 numbers each")
    w = pose_to_matrix(np.concatenate([loc + ctr, ang]))
    local = _UNIT * ext
    return local @ w[:3, :3].T + w[:3, 3]


def corners_to_boxes(corners: np.ndarray) -> np.ndarray:
    """(N, 8, 3) corners in the order of ``boxes_to_corners`` -> (N, 7) boxes.

    Sizes are mean edge lengths; yaw comes from the mean heading edge (rear -> front) projected
    on the ground plane, so slight roll and pitch do not bias it.
    """
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 8, 3)
    centre = c.mean(axis=1)
    front = (c[:, [0, 1, 4, 5]] - c[:, [3, 2, 7, 6]]).mean(axis=1)  # rear -> front
    left = (c[:, [0, 3, 4, 7]] - c[:, [1, 2, 5, 6]]).mean(axis=1)  # right -> left
    up = (c[:, 4:8] - c[:, 0:4]).mean(axis=1)
    dx = np.linalg.norm(front, axis=1)
    dy = np.linalg.norm(left, axis=1)
    dz = np.linalg.norm(up, axis=1)
    yaw = np.arctan2(front[:, 1], front[:, 0])
    return np.stack([centre[:, 0], centre[:, 1], centre[:, 2], dx, dy, dz, yaw], axis=1)


def boxes_to_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes -> (N, 8, 3) corners (yaw-only rotation)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    local = _UNIT[None] * (b[:, None, 3:6] / 2.0)
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    x = local[..., 0] * c[:, None] - local[..., 1] * s[:, None]
    y = local[..., 0] * s[:, None] + local[..., 1] * c[:, None]
    return np.stack([x + b[:, None, 0], y + b[:, None, 1], local[..., 2] + b[:, None, 2]], axis=-1)


def boxes_to_bev_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes -> (N, 4, 2) BEV corners, counter-clockwise in (x, y)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    hx, hy = b[:, 3] / 2.0, b[:, 4] / 2.0
    lx = np.stack([hx, -hx, -hx, hx], axis=1)
    ly = np.stack([hy, hy, -hy, -hy], axis=1)
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
    return np.stack([lx * c - ly * s + b[:, None, 0], lx * s + ly * c + b[:, None, 1]], axis=-1)


def vehicles_to_boxes(vehicles: dict, lidar_pose) -> tuple[np.ndarray, np.ndarray]:
    """A frame's ``vehicles`` mapping -> ((N, 7) boxes in the frame of ``lidar_pose``, (N,) ids)."""
    if not vehicles:
        return np.zeros((0, 7)), np.zeros((0,), dtype=np.int64)
    ids = np.array([int(k) for k in vehicles.keys()], dtype=np.int64)
    corners = np.stack([vehicle_corners_world(v) for v in vehicles.values()])
    w2l = invert_rigid(pose_to_matrix(lidar_pose))
    local = corners @ w2l[:3, :3].T + w2l[:3, 3]
    return corners_to_boxes(local), ids


def corners_in_range(corners: np.ndarray, limit) -> np.ndarray:
    """(N, 8, 3) corners -> (N,) bool: all 8 corners inside ``[xmin, ymin, zmin, xmax, ymax, zmax]``."""
    lim = np.asarray(limit, dtype=np.float64)
    c = np.asarray(corners).reshape(-1, 8, 3)
    inside = (c >= lim[:3]) & (c <= lim[3:])
    return inside.all(axis=(1, 2))


def boxes_in_range(boxes: np.ndarray, limit) -> np.ndarray:
    """(N, 7) -> (N,) bool: all 8 corners inside the range."""
    return corners_in_range(boxes_to_corners(boxes), limit)


def transform_boxes(boxes: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Moves (N, 7) boxes by a rigid (4, 4) transform (via corners, so yaw stays consistent)."""
    if len(boxes) == 0:
        return np.zeros((0, 7))
    c = boxes_to_corners(boxes)
    c = c @ t[:3, :3].T + t[:3, 3]
    return corners_to_boxes(c)


def transform_boxes_torch(boxes: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(K, 7) boxes moved by a rigid (4, 4) transform whose rotation is a yaw (the BEV warp's
    convention): centres rotated and translated, yaw increased by the transform's yaw."""
    centre = boxes[:, :3] @ t[:3, :3].T + t[:3, 3]
    yaw = boxes[:, 6] + torch.atan2(t[1, 0], t[0, 0])
    return torch.cat([centre, boxes[:, 3:6], yaw[:, None]], dim=1)


def in_box_frame(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2+) points and (M, 7) boxes -> the points' BEV coordinates (lx, ly), each (N, M), in
    every box's own frame (origin at its centre, x along its heading)."""
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))[..., :2].reshape(-1, 2)
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    d = p[:, None, :] - b[None, :, :2]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    return d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c


def footprint_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, 2+) BEV points, (M, 7) boxes -> (N, M) distance from each point to each box's rotated
    footprint (0 inside or on its edge)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    lx, ly = in_box_frame(points, b)
    return np.hypot(np.maximum(np.abs(lx) - b[:, 3] / 2, 0.0), np.maximum(np.abs(ly) - b[:, 4] / 2, 0.0))


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, 3+) points and (M, 7) boxes ``x y z dx dy dz yaw`` in one frame -> (M,) how many
    points lie inside each box (its footprint rotated by yaw, and its height)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    pts = np.asarray(points, np.float64)
    if not len(boxes) or not len(pts):
        return np.zeros(len(boxes), np.int64)
    in_height = np.abs(pts[:, None, 2] - boxes[None, :, 2]) <= boxes[:, 5] / 2
    return ((footprint_distance(pts, boxes) == 0) & in_height).sum(axis=0)

