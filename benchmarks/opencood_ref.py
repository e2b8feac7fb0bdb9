"""OpenCOOD's AttFuse (``point_pillar_intermediate``) rebuilt layer by layer, for TIMING ONLY.

OpenCOOD itself cannot be installed here (compiled extensions, no network), so ``model_speed.py
--variants opencood_attfuse_ref`` times this plain-PyTorch reconstruction of its inference
graph from the facts in ``shared/BASELINES.md`` sec. 1 and 3, in the same run as our models:
- PillarVFE over the padded (P, 32) layout: 10-d decorated points (xyz, intensity, offsets to the
  pillar mean and centre), padding zeroed, Linear(10 -> 64, no bias) + BN1d + ReLU on every slot,
  max over the 32 slots;
- scatter to (N, 64, 200, 704) per agent (``proj_first``: the clouds are already in the ego frame,
  no feature warp);
- AttBEVBackbone: levels of [3, 5, 8] conv-BN-ReLU at strides 2 / 2 / 2 with 64 / 128 / 256 channels;
  after each level the parameter-free per-cell AttFusion across agents (ego row kept), then the
  level's deblock (ConvTranspose to 128 channels at H/2); the three are concatenated (384 @ 100 x 352);
  the next level runs on the un-fused per-agent maps;
- anchor heads: 1x1 convs 384 -> 2 (cls) and 384 -> 14 (reg).
Anchor decoding and NMS are not timed (our models' figures exclude decoding too). Weights are
random: only the cost is meaningful.
"""

from __future__ import annotations

import torch
import torch.nn as nn


def _attfusion(x: torch.Tensor, record_len: list) -> torch.Tensor:
    """Per-cell softmax(Q K^T / sqrt(C)) V across agents, ego row, per sample (OpenCOOD AttFusion)."""
    out, start = [], 0
    for n in record_len:
        xs = x[start:start + n]
        start += n
        c, h, w = xs.shape[1:]
        v = xs.flatten(2).permute(2, 0, 1)  # (HW, N, C)
        att = torch.softmax(torch.bmm(v, v.transpose(1, 2)) / c**0.5, dim=-1)
        out.append(torch.bmm(att, v)[:, 0].permute(1, 0).reshape(c, h, w))
    return torch.stack(out)


class OpenCOODAttFuseRef(nn.Module):
    def __init__(self, *, nx: int = 704, ny: int = 200, voxel=(0.4, 0.4, 4.0), origin=(-140.8, -40.0, -3.0)):
        super().__init__()
        self.nx, self.ny = nx, ny
        self.register_buffer("voxel", torch.tensor(voxel), persistent=False)
        self.register_buffer("origin", torch.tensor(origin), persistent=False)
        self.pfn = nn.Linear(10, 64, bias=False)
        self.pfn_bn = nn.BatchNorm1d(64, eps=1e-3, momentum=0.01)
        self.blocks, self.deblocks = nn.ModuleList(), nn.ModuleList()
        cin = 64
        for n, cout, up in zip((3, 5, 8), (64, 128, 256), (1, 2, 4)):
            layers = [nn.ZeroPad2d(1), nn.Conv2d(cin, cout, 3, stride=2, bias=False), nn.BatchNorm2d(cout, eps=1e-3), nn.ReLU()]
            for _ in range(n):
                layers += [nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout, eps=1e-3), nn.ReLU()]
            self.blocks.append(nn.Sequential(*layers))
            self.deblocks.append(nn.Sequential(nn.ConvTranspose2d(cout, 128, up, stride=up, bias=False),
                                               nn.BatchNorm2d(128, eps=1e-3), nn.ReLU()))
            cin = cout
        self.cls = nn.Conv2d(384, 2, 1)
        self.reg = nn.Conv2d(384, 14, 1)

    def forward(self, points, counts, coords, record_len: list):
        """points (P, 32, 4), counts (P,), coords (P, 3) (agent row, iy, ix) -> (cls, reg) maps."""
        p, t, _ = points.shape
        mask = (torch.arange(t, device=points.device)[None] < counts[:, None]).to(points.dtype)[..., None]
        mean = (points[..., :3] * mask).sum(1, keepdim=True) / counts.clamp(min=1).to(points.dtype)[:, None, None]
        centre = torch.stack([(coords[:, 2].to(points.dtype) + 0.5) * self.voxel[0] + self.origin[0],
                              (coords[:, 1].to(points.dtype) + 0.5) * self.voxel[1] + self.origin[1],
                              torch.full_like(coords[:, 0], 0).to(points.dtype) + self.origin[2] + 0.5 * self.voxel[2]],
                             dim=1)[:, None]
        feats = torch.cat([points, points[..., :3] - mean, points[..., :3] - centre], dim=-1) * mask  # (P, T, 10)
        x = self.pfn(feats)
        x = torch.relu(self.pfn_bn(x.permute(0, 2, 1)).permute(0, 2, 1))
        pillar = x.max(dim=1).values  # (P, 64)
        rows = len(record_len) and sum(record_len)
        bev = pillar.new_zeros((rows, 64, self.ny * self.nx))
        bev[coords[:, 0], :, coords[:, 1] * self.nx + coords[:, 2]] = pillar
        x = bev.view(rows, 64, self.ny, self.nx)
        ups = []
        for block, deblock in zip(self.blocks, self.deblocks):
            x = block(x)
            ups.append(deblock(_attfusion(x, record_len)))
        y = torch.cat(ups, dim=1)
        return self.cls(y), self.reg(y)
