"""Vectorised LiDAR ray casting (NumPy) against the ground, boxes (vehicles, buildings, poles).

Rays form a (channels, azimuth steps) grid in the sensor frame. For every box only the azimuth
columns it can cover are tested (slab test in the box's own frame), and a depth buffer keeps the
nearest hit, so occlusion is exact and the work grows with the boxes' angular size, not with
rays x boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class LidarSpec:
    channels: int = 64
    fov_up: float = 2.0  # degrees
    fov_down: float = -25.0
    max_range: float = 120.0
    azimuth_steps: int = 1024
    range_noise: float = 0.02  # metres, std
    dropout: float = 0.05  # fraction of returns lost everywhere
    patch_dropout: float = 0.6  # fraction lost inside a degraded-sensing patch
    patch_noise: float = 0.15  # extra range noise inside a patch
    # horizontal field of view in degrees, centred on the sensor's x axis: 360 for a spinning
    # LiDAR, about 100 for the directional roadside LiDARs of DAIR-V2X / V2X-Seq
    azimuth_fov: float = 360.0

    def __post_init__(self):
        if not 0.0 < self.azimuth_fov <= 360.0:
            raise ValueError(f"LidarSpec.azimuth_fov: expected degrees in (0, 360], got {self.azimuth_fov}")

    def in_fov(self, dirs: np.ndarray) -> np.ndarray:
        """Which of ``dirs`` (..., 3) lie inside the horizontal field of view."""
        if self.azimuth_fov >= 360.0:
            return np.ones(dirs.shape[:-1], dtype=bool)
        return np.abs(np.degrees(np.arctan2(dirs[..., 1], dirs[..., 0]))) <= self.azimuth_fov / 2

    def directions(self) -> np.ndarray:
        el = np.radians(np.linspace(self.fov_up, self.fov_down, self.channels))
        az = np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps) - np.pi
        ce = np.cos(el)[:, None]
        return np.stack(
            [ce * np.cos(az)[None, :], ce * np.sin(az)[None, :], np.broadcast_to(np.sin(el)[:, None], (self.channels, self.azimuth_steps))],
            axis=-1,
        )


def cast(spec: LidarSpec, dirs: np.ndarray, height: float, boxes: np.ndarray, ids: np.ndarray):
    """Casts all rays from a sensor at the origin of its frame, ``height`` metres above the ground.

    ``boxes`` (K, 7) in the sensor frame (x, y, z, dx, dy, dz, yaw) with ``ids`` (K,). Returns
    ``(depth (C, A), hit_id (C, A))`` with depth = inf for no return, hit_id = -1 for the ground.
    """
    c, a = dirs.shape[:2]
    depth = np.full((c, a), np.inf)
    hit = np.full((c, a), -2, dtype=np.int64)
    dz = dirs[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(dz < -1e-6, -height / dz, np.inf)
    depth = np.minimum(depth, tg)
    hit[np.isfinite(tg)] = -1
    daz = 2 * np.pi / a
    for k in range(len(boxes)):
        x, y, z, lx, ly, lz, yaw = boxes[k]
        dist = np.hypot(x, y)
        rad = 0.5 * np.hypot(lx, ly)
        if dist - rad > spec.max_range or dist < rad:
            continue  # out of range, or the sensor sits inside (its own body)
        cy, sy = np.cos(yaw), np.sin(yaw)
        hx, hy = lx / 2, ly / 2
        corners = np.array([[hx, hy], [hx, -hy], [-hx, -hy], [-hx, hy]]) @ np.array([[cy, sy], [-sy, cy]]) + [x, y]
        az_c = np.arctan2(y, x)
        rel = np.angle(np.exp(1j * (np.arctan2(corners[:, 1], corners[:, 0]) - az_c)))
        lo, hi = az_c + rel.min(), az_c + rel.max()
        cols = np.arange(int(np.floor((lo + np.pi) / daz)), int(np.ceil((hi + np.pi) / daz)) + 1) % a
        d = dirs[:, cols]  # (C, n, 3)
        # ray origin (0, 0, 0) in the box frame: o' = R^T (-c), d' = R^T d
        ox, oy = -(cy * x + sy * y), -(-sy * x + cy * y)
        oz = -z
        dx = cy * d[..., 0] + sy * d[..., 1]
        dy = -sy * d[..., 0] + cy * d[..., 1]
        dzz = d[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1x, t2x = (-hx - ox) / dx, (hx - ox) / dx
            t1y, t2y = (-hy - oy) / dy, (hy - oy) / dy
            t1z, t2z = (-lz / 2 - oz) / dzz, (lz / 2 - oz) / dzz
        tmin = np.maximum.reduce([np.minimum(t1x, t2x), np.minimum(t1y, t2y), np.minimum(t1z, t2z)])
        tmax = np.minimum.reduce([np.maximum(t1x, t2x), np.maximum(t1y, t2y), np.maximum(t1z, t2z)])
        ok = (tmax >= tmin) & (tmin > 0) & np.isfinite(tmin)
        tk = np.where(ok, tmin, np.inf)
        cur = depth[:, cols]
        better = tk < cur
        if better.any():
            depth[:, cols] = np.where(better, tk, cur)
            hit[:, cols] = np.where(better, ids[k], hit[:, cols])
    depth[depth > spec.max_range] = np.inf
    hit[~np.isfinite(depth)] = -2
    return depth, hit
