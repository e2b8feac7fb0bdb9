"""PointPillars encoder (per agent, in its own LiDAR frame): PillarVFE -> scatter -> BEV backbone."""

from __future__ import annotations

import torch
import torch.nn as nn


class PillarVFE(nn.Module):
    """Pillar feature net: decorate points to 10 features, linear + BN + ReLU, max over points.

    Features per point: x, y, z, intensity, offsets to the pillar's point mean (3) and to the
    pillar centre (3). Only the real points go through the linear layer and BatchNorm (the
    padding slots of the (P, T) layout are never computed), then a scatter-max per pillar: the
    work scales with the points, not with P x T. BatchNorm statistics are those of the real
    points (OpenCOOD also counts the zero padding slots; at inference, with running statistics,
    the two are identical).
    """

    def __init__(self, *, out_channels: int = 64, voxel_size=(0.4, 0.4, 4.0), lidar_range=(-140.8, -40, -3, 140.8, 40, 1)):
        super().__init__()
        self.register_buffer("voxel", torch.tensor(voxel_size[:3], dtype=torch.float32), persistent=False)
        self.register_buffer("origin", torch.tensor(lidar_range[:3], dtype=torch.float32), persistent=False)
        self.linear = nn.Linear(10, out_channels, bias=False)
        self.norm = nn.BatchNorm1d(out_channels, eps=1e-3, momentum=0.01)
        self.out_channels = out_channels

    def forward(self, points: torch.Tensor, counts: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """(P, T, 4) points, (P,) counts, (P, 3) (row, iy, ix) -> (P, C) pillar features.

        Outside training the pillars go through in chunks (BatchNorm then uses its running
        statistics, so the result is the same) to keep the temporaries small.
        """
        p = points.shape[0]
        if p == 0:
            return points.new_zeros((0, self.out_channels))
        if not self.training and p > self.chunk:
            return torch.cat([self._pillars(points[i : i + self.chunk], counts[i : i + self.chunk], coords[i : i + self.chunk])
                              for i in range(0, p, self.chunk)])
        return self._pillars(points, counts, coords)

    chunk = 8192

    def _pillars(self, points, counts, coords):
        p = points.shape[0]
        valid, mean, centre = self._pillar_terms(points, counts, coords)
        pillar, slot = valid.nonzero(as_tuple=True)  # real points, pillar-major order
        if not self.training:
            return self._pillars_folded(points, pillar, slot, mean, centre, p)
        pts = points[pillar, slot]  # (N, 4)
        xyz = pts[:, :3]
        feats = torch.cat([pts, xyz - mean[pillar], xyz - centre[pillar]], dim=-1)  # (N, 10)
        x = self.norm(self.linear(feats))  # (N, C)
        # max over each pillar's points into a zero canvas: max(0, max z) = max relu(z), so the
        # ReLU is the zero start itself; an empty pillar (count 0) stays 0, as with zero padding
        out = x.new_zeros((p, x.shape[1]))
        return out.scatter_reduce(0, pillar[:, None].expand_as(x), x, "amax", include_self=True)

    def _pillar_terms(self, points, counts, coords):
        """(P, T) real-point mask, (P, 3) point mean and (P, 3) pillar centre of each pillar."""
        t = points.shape[1]
        valid = torch.arange(t, device=points.device)[None, :] < counts[:, None]  # (P, T)
        mean = points[..., :3].masked_fill(~valid[..., None], 0).sum(1) / counts.clamp(min=1).to(points.dtype)[:, None]
        centre = torch.stack(
            [
                (coords[:, 2].to(points.dtype) + 0.5) * self.voxel[0] + self.origin[0],
                (coords[:, 1].to(points.dtype) + 0.5) * self.voxel[1] + self.origin[1],
                torch.full_like(coords[:, 0], 0).to(points.dtype) + self.origin[2] + 0.5 * self.voxel[2],
            ],
            dim=1,
        )
        return valid, mean, centre

    def _pillars_folded(self, points, pillar, slot, mean, centre, p):
        """Inference: the same function with BatchNorm's running statistics folded into the linear
        layer and the per-pillar terms moved out of the max (exact algebra).

        A point is its pillar's centre c plus q (and intensity i); with W = [Wp | Wm | Wc] over
        (x, y, z, i | offsets to the pillar mean | offsets to c), W f = A [q, i] + K with
        A = Wp + [Wm + Wc | 0] and the per-pillar K = Wp_xyz c - Wm (mean - c). BatchNorm's scale s and
        shift b fold in, and K is constant within a pillar, so the max over its points is
        max(s A [q, i]) + s K + b, then the ReLU: no per-point BatchNorm, ReLU or 10-feature gathers.
        The per-point product runs on q, within half a pillar of 0 (bf16 resolves it under
        autocast); the large per-pillar terms are fp32 and added after the max."""
        rel = points.clone()
        rel[..., :3] -= centre[:, None]
        a, shift = self._fold(mean, centre)
        z = torch.nn.functional.linear(rel[pillar, slot], a)  # (N, C): bf16 under autocast
        top = z.new_full((p, z.shape[1]), float("-inf"))
        top = top.scatter_reduce(0, pillar[:, None].expand_as(z), z, "amax", include_self=False)
        return torch.relu(top.float() + shift)  # an empty pillar: relu(-inf) = 0

    def _fold(self, mean, centre):
        """(the folded per-point weight s A (C, 4), the per-pillar shift s K + b (P, C)) of
        ``_pillars_folded``."""
        with torch.autocast(device_type=centre.device.type, enabled=False):
            w = self.linear.weight.float()  # (C, 10)
            bn = self.norm
            s = bn.weight.float() / torch.sqrt(bn.running_var.float() + bn.eps)
            b = bn.bias.float() - bn.running_mean.float() * s
            a = w[:, :4].clone()
            a[:, :3] += w[:, 4:7] + w[:, 7:10]
            k = centre.float() @ w[:, :3].T - (mean - centre).float() @ w[:, 4:7].T  # (P, C)
            shift = k * s + b
        return a * s[:, None], shift

    def forward_dense(self, points: torch.Tensor, counts: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """Inference on the padded (P, T, 4) layout as it is: the folded function of
        ``_pillars_folded`` on every slot, the padding slots filled with the pillar's first point
        (a repeated point leaves the max as it is), so no mask of the (P, T, C) products is needed.
        No data-dependent shapes and no scatter (the exported agent graph); the same values up to
        rounding; an empty pillar (count 0) gives 0 as in ``_pillars_folded``."""
        valid, mean, centre = self._pillar_terms(points, counts, coords)
        a, shift = self._fold(mean, centre)
        filled = torch.where(valid[..., None], points, points[:, :1])
        rel = filled - torch.nn.functional.pad(centre, (0, 1))[:, None]  # x, y, z relative to the centre
        z = torch.nn.functional.linear(rel, a).amax(dim=1)  # (P, C)
        return torch.relu(z + shift) * (counts > 0).to(z.dtype)[:, None]


def scatter_to_bev(feats: torch.Tensor, coords: torch.Tensor, rows: int, nx: int, ny: int,
                   channels_last: bool = False) -> torch.Tensor:
    """(P, C) pillar features at (row, iy, ix) -> (rows, C, ny, nx) canvas (vectorised).

    The canvas is filled as (rows, ny, nx, C): with ``channels_last`` it is returned in that
    memory layout as it is (no copy), otherwise made contiguous in NCHW.
    """
    c = feats.shape[1]
    canvas = feats.new_zeros((rows * ny * nx, c))
    if len(feats):
        lin = coords[:, 0] * (ny * nx) + coords[:, 1] * nx + coords[:, 2]
        canvas.index_copy_(0, lin, feats)
    bev = canvas.view(rows, ny, nx, c).permute(0, 3, 1, 2)
    return bev if channels_last else bev.contiguous()


def _conv_bn(cin, cout, stride=1):
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01), nn.ReLU()]


class BEVBackbone(nn.Module):
    """SECOND/PointPillars 2-D backbone: strided blocks, upsampled to one resolution, concatenated,
    then an optional shrink conv (OpenCOOD's fusion models shrink 384 -> 256 at half resolution)."""

    def __init__(self, *, in_channels: int, layer_nums, layer_strides, num_filters, upsample_strides,
                 num_upsample_filters, shrink_channels: int = 0, shrink_stride: int = 1):
        super().__init__()
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        cin = in_channels
        for n, s, f, u, uf in zip(layer_nums, layer_strides, num_filters, upsample_strides, num_upsample_filters):
            layers = _conv_bn(cin, f, s)
            for _ in range(n):
                layers += _conv_bn(f, f)
            self.blocks.append(nn.Sequential(*layers))
            if u > 1:
                up = [nn.ConvTranspose2d(f, uf, u, stride=u, bias=False)]
            else:
                up = [nn.Conv2d(f, uf, 1, bias=False)]
            self.deblocks.append(nn.Sequential(*up, nn.BatchNorm2d(uf, eps=1e-3, momentum=0.01), nn.ReLU()))
            cin = f
        cat = sum(num_upsample_filters)
        if shrink_channels > 0:
            self.shrink = nn.Sequential(*_conv_bn(cat, shrink_channels, shrink_stride))
            self.out_channels = shrink_channels
        else:
            self.shrink = nn.Identity()
            self.out_channels = cat

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ups = []
        for block, de in zip(self.blocks, self.deblocks):
            x = block(x)
            ups.append(de(x))
        return self.shrink(torch.cat(ups, dim=1))


class PointPillars(nn.Module):
    """Pillars of all agents (stacked) -> (sum N, D, H, W) BEV features, each in its own frame."""

    def __init__(self, *, grid_size, voxel_size, lidar_range, pfn_channels: int = 64, **backbone):
        super().__init__()
        self.nx, self.ny = int(grid_size[0]), int(grid_size[1])
        self.vfe = PillarVFE(out_channels=pfn_channels, voxel_size=voxel_size, lidar_range=lidar_range)
        self.backbone = BEVBackbone(in_channels=pfn_channels, **backbone)
        self.out_channels = self.backbone.out_channels

    def forward(self, pillars, counts, coords, rows: int, channels_last: bool = False) -> torch.Tensor:
        feats = self.vfe(pillars, counts, coords)
        bev = scatter_to_bev(feats, coords, rows, self.nx, self.ny, channels_last)
        if self.training:
            return self.backbone(bev)
        # inference: one agent at a time keeps the peak memory of the full-resolution maps low
        return torch.cat([self.backbone(bev[i : i + 1]) for i in range(rows)]) if rows else self.backbone(bev)
