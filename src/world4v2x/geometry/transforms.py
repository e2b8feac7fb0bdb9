"""Poses and rigid transforms.

The datasets store a pose as ``[x, y, z, roll, yaw, pitch]`` (metres, DEGREES) of the LiDAR in
CARLA's world. ``pose_to_matrix`` reproduces CARLA's ``Transform.get_matrix()`` exactly, i.e.
``R = Rz(yaw) Ry(-pitch) Rx(-roll)``, so points and boxes stay in the dataset's numeric
coordinates (x forward, y right, z up in each LiDAR frame). All transforms are float64.
"""

from __future__ import annotations

import numpy as np


def pose_to_matrix(pose) -> np.ndarray:
    """6-vector ``[x, y, z, roll, yaw, pitch]`` (deg) or (N, 6) -> (4, 4) or (N, 4, 4) local->world."""
    p = np.asarray(pose, dtype=np.float64)
    single = p.ndim == 1
    p = np.atleast_2d(p)
    if p.shape[-1] != 6:
        raise ValueError(f"pose must have 6 entries [x, y, z, roll, yaw, pitch], got shape {p.shape}")
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    roll, yaw, pitch = np.radians(p[:, 3]), np.radians(p[:, 4]), np.radians(p[:, 5])
    cy, sy = np.cos(yaw), np.sin(yaw)
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    m = np.zeros((p.shape[0], 4, 4))
    m[:, 0, 3], m[:, 1, 3], m[:, 2, 3], m[:, 3, 3] = x, y, z, 1.0
    m[:, 0, 0] = cp * cy
    m[:, 0, 1] = cy * sp * sr - sy * cr
    m[:, 0, 2] = -cy * sp * cr - sy * sr
    m[:, 1, 0] = sy * cp
    m[:, 1, 1] = sy * sp * sr + cy * cr
    m[:, 1, 2] = -sy * sp * cr + cy * sr
    m[:, 2, 0] = sp
    m[:, 2, 1] = -cp * sr
    m[:, 2, 2] = cp * cr
    return m[0] if single else m


def invert_rigid(m: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (..., 4, 4) transform without a general matrix inverse."""
    m = np.asarray(m, dtype=np.float64)
    out = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_transform(pose_from, pose_to) -> np.ndarray:
    """T(a->b) = inv(W_b) W_a: maps points in frame ``a`` (pose_from) into frame ``b`` (pose_to)."""
    return invert_rigid(pose_to_matrix(pose_to)) @ pose_to_matrix(pose_from)


def pairwise_transforms(poses) -> np.ndarray:
    """(L, 6) poses -> (L, L, 4, 4) with ``T[i, j]`` mapping agent i's frame into agent j's."""
    w = pose_to_matrix(np.asarray(poses, dtype=np.float64).reshape(-1, 6))
    winv = invert_rigid(w)
    return np.einsum("jab,ibc->ijac", winv, w)


def transform_points(points: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Applies a (4, 4) transform to (N, >=3) points; extra columns are kept."""
    pts = np.asarray(points)
    out = pts.copy()
    xyz = pts[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]
    out[:, :3] = xyz.astype(pts.dtype, copy=False)
    return out
