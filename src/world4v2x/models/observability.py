"""SOM: the spatial observability mask (each agent marks which of its cells it can trust)."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def normalise_and_scale(c: torch.Tensor, m_min: float, eps: float = 1e-6) -> torch.Tensor:
    """S(C): per-map min-max normalisation to [0, 1], then M = m_min + (1 - m_min) C_norm.

    A constant map (no contrast) becomes M = 1 everywhere. The floor m_min keeps every cell
    alive ("prevents mask degradation"). ``c``: (N, 1, H, W).
    """
    lo = c.amin(dim=(-2, -1), keepdim=True)
    hi = c.amax(dim=(-2, -1), keepdim=True)
    span = hi - lo
    norm = torch.where(span > eps, (c - lo) / span.clamp(min=eps), torch.ones_like(c))
    return m_min + (1.0 - m_min) * norm


def measured_observability(coords: torch.Tensor, rows: int, grid: tuple[int, int], size: tuple[int, int],
                           dilation: int = 1) -> torch.Tensor:
    """O_j: 1 where agent j's LiDAR returned a point (a pillar: ground or object) in the cell of the
    (rows, 1, H, W) feature map or within ``dilation`` cells of it, 0 elsewhere (what no ray
    reached: the shadow of a building or of a bus). ``coords``: (P, 3) pillars (row, iy, ix) on the
    (ny, nx) pillar ``grid``; ``size``: the feature map's (H, W)."""
    ny, nx = grid
    occ = torch.zeros(rows * ny * nx, device=coords.device)
    if len(coords):
        occ[coords[:, 0].long() * (ny * nx) + coords[:, 1].long() * nx + coords[:, 2].long()] = 1.0
    occ = occ.view(rows, 1, ny, nx)
    if (ny, nx) != tuple(size):
        occ = F.adaptive_max_pool2d(occ, tuple(size))
    if dilation > 0:
        occ = F.max_pool2d(occ, 2 * dilation + 1, stride=1, padding=dilation)
    return occ


class SpatialObservabilityMask(nn.Module):
    """C = sigmoid(conv(X)); M = S(C); returns (X * M, M, C). ``enabled=False`` gives M = 1.

    ``measured`` (``model.som.measured``): the mask returned (sent, fused into M^, and mixing the
    CDR's two noise predictions, eq. 7) is M * O with O the measured observability of the
    agent's LiDAR (``measured_observability``, passed to ``forward``), so that U^ = 1 - M^ is 1
    in a cell no agent's ray reached; the features stay X * M."""

    def __init__(self, *, channels: int, m_min: float = 0.1, kernel_size: int = 3, enabled: bool = True,
                 measured: bool = False):
        super().__init__()
        self.enabled = enabled
        self.m_min = m_min
        self.measured = measured
        # without the stage there is nothing to learn: no parameters are created
        self.conv = nn.Conv2d(channels, 1, kernel_size, padding=kernel_size // 2) if enabled else None

    def forward(self, x: torch.Tensor, observed: torch.Tensor | None = None):
        if not self.enabled:
            ones = x.new_ones((x.shape[0], 1, *x.shape[-2:]))
            return x, ones, ones
        c = torch.sigmoid(self.conv(x).float())  # the normalisation S(.) in fp32 (also under bf16)
        m = normalise_and_scale(c, self.m_min)
        if not self.measured:
            return x * m, m, c
        if observed is None:
            raise ValueError("model.som.measured: the SOM needs the measured observability (the agents' pillars)")
        return x * m, m * observed, c


# a ray is taken as seeing through a cell up to this far short of its return (the return's own
# object may reach that far towards the sensor)
FREE_STOP = 0.6


def _cells(x: torch.Tensor, y: torch.Tensor, size: tuple[int, int], bev_range) -> tuple[torch.Tensor, torch.Tensor]:
    """Ego-frame metres -> (flat cell index iy * W + ix, inside the map) on a (H, W) map over
    ``bev_range`` (x0, y0, x1, y1): the one binning of points onto the BEV grid here."""
    h, w = (int(v) for v in size)
    x0, y0, x1, y1 = (float(v) for v in bev_range)
    ix = torch.floor((x - x0) / ((x1 - x0) / w)).long()
    iy = torch.floor((y - y0) / ((y1 - y0) / h)).long()
    return iy * w + ix, (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)


def free_space(pillars: torch.Tensor, counts: torch.Tensor, coords: torch.Tensor, transforms: torch.Tensor, rows: int,
               size: tuple[int, int], bev_range, z_band) -> torch.Tensor:
    """Fr_j: 1 where a ray of agent j's LiDAR crossed the cell at car height on its way to a return,
    on the ego's (rows, 1, H, W) map over ``bev_range`` (x0, y0, x1, y1): space seen to be empty,
    where O_j (``measured_observability``) cannot tell empty ground far from the sensor from a
    shadow (free-space ray casting, as visibility-aware detectors use it).

    One ray per pillar, to its lowest return (the ground where there is one): ``pillars`` (P, T, 4)
    in each agent's own frame with ``counts`` (P,) and ``coords`` (P, 3) (row, iy, ix);
    ``transforms`` (rows, 4, 4) T(agent -> ego), the sensor at each agent frame's origin. The ray is
    sampled at most one cell apart between where it enters and leaves the ego-frame height band
    ``z_band`` (low, high), stopping ``FREE_STOP`` metres short of its return (a flat world: the
    band is taken in the ego frame, as ``post.evidence_z`` is)."""
    h, w = (int(v) for v in size)
    out = torch.zeros(rows * h * w, device=pillars.device)
    if not len(pillars):
        return out.view(rows, 1, h, w)
    valid = torch.arange(pillars.shape[1], device=pillars.device)[None] < counts[:, None]
    lowest = pillars[..., 2].float().masked_fill(~valid, float("inf")).argmin(dim=1)
    p = pillars[torch.arange(len(pillars), device=pillars.device), lowest, :3].float()
    row = coords[:, 0].long()
    t = transforms.float()[row]
    origin = t[:, :3, 3]
    d = torch.einsum("pij,pj->pi", t[:, :3, :3], p)  # the ray: origin + s d, s in [0, 1]
    reach = d[:, :2].norm(dim=1)
    s_end = (1.0 - FREE_STOP / reach.clamp(min=1e-6)).clamp(min=0.0)
    low, high = float(z_band[0]), float(z_band[1])
    flat = d[:, 2].abs() < 1e-6
    dz = torch.where(flat, torch.ones_like(d[:, 2]), d[:, 2])
    sa, sb = (low - origin[:, 2]) / dz, (high - origin[:, 2]) / dz
    s0, s1 = torch.minimum(sa, sb).clamp(min=0.0), torch.maximum(sa, sb)
    level = (origin[:, 2] >= low) & (origin[:, 2] <= high)  # a level ray stays in the band or out of it
    s0 = torch.where(flat, torch.where(level, 0.0, 1.0), s0)
    s1 = torch.minimum(torch.where(flat, torch.where(level, 1.0, 0.0), s1), s_end)
    x0, y0, x1, y1 = (float(v) for v in bev_range)
    cw, ch = (x1 - x0) / w, (y1 - y0) / h
    n = torch.ceil((s1 - s0).clamp(min=0.0) * reach / min(cw, ch)).long()
    k = int(n.max()) if len(n) else 0
    if k == 0:
        return out.view(rows, 1, h, w)
    steps = torch.arange(k, device=p.device, dtype=torch.float32)[None]
    s = s0[:, None] + (steps + 0.5) / n.clamp(min=1)[:, None] * (s1 - s0)[:, None]
    cell, inside = _cells(origin[:, 0:1] + s * d[:, 0:1], origin[:, 1:2] + s * d[:, 1:2], size, bev_range)
    ok = (steps < n[:, None]) & inside
    out[(row[:, None] * (h * w) + cell)[ok]] = 1.0
    return out.view(rows, 1, h, w)


def car_height_hits(pillars: torch.Tensor, counts: torch.Tensor, coords: torch.Tensor, transforms: torch.Tensor,
                    rows: int, size: tuple[int, int], bev_range, z_band) -> torch.Tensor:
    """C_j: 1 in the cells of the ego's (rows, 1, H, W) map over ``bev_range`` holding a return of
    agent j at car height (ego-frame z within ``z_band``), its points taken into the ego frame with
    ``transforms`` (rows, 4, 4) (what ``eval/evidence.py`` gathers, on the model's grid)."""
    h, w = (int(v) for v in size)
    out = torch.zeros(rows * h * w, device=pillars.device)
    if not len(pillars):
        return out.view(rows, 1, h, w)
    valid = torch.arange(pillars.shape[1], device=pillars.device)[None] < counts[:, None]
    row = coords[:, 0].long()[:, None].expand(-1, pillars.shape[1])[valid]
    t = transforms.float()[row]
    p = torch.einsum("pij,pj->pi", t[:, :3, :3], pillars[..., :3].float()[valid]) + t[:, :3, 3]
    cell, inside = _cells(p[:, 0], p[:, 1], size, bev_range)
    ok = (p[:, 2] >= float(z_band[0])) & (p[:, 2] <= float(z_band[1])) & inside
    out[(row * (h * w) + cell)[ok]] = 1.0
    return out.view(rows, 1, h, w)


def evidence_points(hits: torch.Tensor, bev_range) -> list[torch.Tensor]:
    """(B, 1, H, W) car-height hits of a frame -> per sample (N, 3) [x, y, age 0]: the centres of
    the cells holding one, in the ego frame (what ``model.tce.evidence_frames`` remembers: points,
    moved exactly with the ego motion every frame, so that no resampling blurs them away)."""
    b, _, h, w = hits.shape
    x0, y0, x1, y1 = (float(v) for v in bev_range)
    cw, ch = (x1 - x0) / w, (y1 - y0) / h
    out = []
    for i in range(b):
        iy, ix = torch.nonzero(hits[i, 0] > 0, as_tuple=True)
        out.append(torch.stack([x0 + (ix.float() + 0.5) * cw, y0 + (iy.float() + 0.5) * ch, torch.zeros_like(ix, dtype=torch.float32)], 1))
    return out


def evidence_map(points: list[torch.Tensor], frames: int, size: tuple[int, int], bev_range, dilation: int = 0) -> torch.Tensor:
    """Per sample (N, 3) [x, y, age] ego-frame points -> (B, 1, H, W): in each cell the newest
    point's 1 - age / ``frames`` (0 where none), dilated by ``dilation`` cells (max)."""
    h, w = (int(v) for v in size)
    device = points[0].device if points else torch.device("cpu")
    out = torch.zeros(len(points), h * w, device=device)
    for i, p in enumerate(points):
        if not len(p):
            continue
        cell, ok = _cells(p[:, 0], p[:, 1], size, bev_range)
        value = (1.0 - p[:, 2] / frames).clamp(min=0.0)
        out[i].scatter_reduce_(0, cell[ok], value[ok], reduce="amax")
    out = out.view(len(points), 1, h, w)
    if dilation > 0:
        out = F.max_pool2d(out, 2 * dilation + 1, stride=1, padding=dilation)
    return out
