"""World4V2X: the one composition file. ``forward`` reads in the order of DESIGN.md section 2.

PointPillars (per agent, own frame) -> SOM -> V2X warp into the ego frame -> validity-aware
aggregation (X^, M^, U^) -> TCE memory (ego-motion-warped) -> CDR deterministic diffusion ->
CenterPoint head. ``som``, ``tce`` and ``cdr`` switch their stage off; with all three off this
is the frame-wise max-fusion baseline; ``mode: single`` uses the ego's own map only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
import torch.nn as nn

from ..config import Config
from ..data.batch import CoopBatch, split_by_agent
from ..eval.comm import message_bytes
from ..geometry.warp import warp_bev, warp_with_validity
from ..precision import autocast, full_precision, use_bf16
from .encoder import PointPillars
from .fusion import build_fusion
from .heads import BEVGrid, CenterPointHead
from .memory import TemporalConsistencyEncoder
from .observability import SpatialObservabilityMask
from .refine import DDIMScheduler, build_denoiser


class StageTimer:
    """Per-stage wall time, off by default (``enabled = True`` in benchmarks). On a GPU it
    synchronises around each stage so the figures are the stage's own."""

    def __init__(self):
        self.enabled = False
        self.times: dict = {}
        self._name = None

    def __call__(self, name: str):
        self._name = name
        return self

    def __enter__(self):
        if self.enabled:
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        if self.enabled:
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            self.times.setdefault(self._name, []).append(1000.0 * (time.perf_counter() - self._t0))
        return False


@dataclass
class WorldState:
    """Recurrent state carried between frames, in the ego frame of the last frame.

    hidden: per ConvGRU layer (B, Ch, H, W); recon: F(t-1) (B, D, H, W); keys: (scenario, ego) per
    sample, to reset when either changes.
    """

    hidden: list
    recon: torch.Tensor
    keys: list = field(default_factory=list)

    def detach(self) -> "WorldState":
        return WorldState([h.detach() for h in self.hidden], self.recon.detach(), list(self.keys))


@dataclass
class ModelOutput:
    """Raw head maps plus what evaluation and the figures need (all in the ego frame)."""

    maps: dict
    x_hat: torch.Tensor  # (B, D, H, W) aggregated map
    m_hat: torch.Tensor  # (B, 1, H, W) aggregated observability
    belief: torch.Tensor | None  # (B, Ch, H, W) temporal belief h (None without TCE)
    recon: torch.Tensor  # (B, D, H, W) what the head saw: F(t) (or X^ without CDR)
    bytes_sent: list  # per sample: bytes all non-ego agents transmitted this frame
    state: WorldState | None  # None for models without memory (TCE off)
    # training only, with model.cdr.denoise_loss_weight > 0: the denoising loss of this frame
    denoise_loss: torch.Tensor | None = None


class World4V2X(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        m, d = cfg.model, cfg.data
        self.single = m.mode == "single"
        r = d.lidar_range
        self.bev_range = (r[0], r[1], r[3], r[4])
        h, w = cfg.bev_shape
        cx, cy = cfg.bev_cell
        self.grid = BEVGrid(r[0], r[1], cx, cy, h, w)
        e = m.encoder
        self.encoder = PointPillars(
            grid_size=cfg.grid_size, voxel_size=d.voxel_size, lidar_range=r, pfn_channels=e.pfn_channels,
            layer_nums=e.layer_nums, layer_strides=e.layer_strides, num_filters=e.num_filters,
            upsample_strides=e.upsample_strides, num_upsample_filters=e.num_upsample_filters,
            shrink_channels=e.shrink_channels, shrink_stride=e.shrink_stride,
        )
        ch = self.encoder.out_channels
        self.channels = ch
        self.som = SpatialObservabilityMask(channels=ch, m_min=m.som.m_min, kernel_size=m.som.kernel_size, enabled=m.som.enabled)
        self.fusion = build_fusion(m.fusion, ch)
        self.tce = (
            TemporalConsistencyEncoder(feat_channels=ch, hidden_channels=m.tce.hidden_channels, phi_layers=m.tce.phi_layers,
                                       gru_layers=m.tce.gru_layers)
            if m.tce.enabled else None
        )
        self.cond_channels = m.tce.hidden_channels
        self.cdr_cfg = m.cdr
        if m.cdr.enabled:
            self.scheduler = DDIMScheduler(m.cdr.steps, m.cdr.alpha_bar_final, m.cdr.schedule)
            self.denoiser = build_denoiser(m.cdr.denoiser, feat_channels=ch, cond_channels=self.cond_channels,
                                           hidden_channels=m.cdr.hidden_channels, body_layers=m.cdr.body_layers,
                                           levels=m.cdr.unet_levels, time_embed_dim=m.cdr.time_embed_dim)
        else:
            self.scheduler, self.denoiser = None, None
        # TCE without CDR (the "no CDR" ablation row): the belief reaches the head through a
        # zero-initialised 1x1 projection added to X^ (starts as Model 3; without it the belief
        # would be computed and never used)
        self.belief_to_head = (nn.Conv2d(self.cond_channels, ch, 1) if self.tce is not None and self.denoiser is None
                               else None)
        if self.belief_to_head is not None:
            nn.init.zeros_(self.belief_to_head.weight)
            nn.init.zeros_(self.belief_to_head.bias)
        self.head = CenterPointHead(in_channels=ch, channels=m.head.channels)
        self.precision = cfg.compute.precision
        self.channels_last = cfg.compute.channels_last
        self._state: WorldState | None = None
        self.timer = StageTimer()

    # ------------------------------------------------------------------------------------------
    def forward(self, batch: CoopBatch, state: WorldState | None = None) -> ModelOutput:
        # bf16 autocast over the whole frame when the precision says so (one region, so each
        # weight is cast once); the warps, the SOM normalisation, the DDIM arithmetic and the
        # outputs stay fp32 (``full_precision`` regions, ``.float()`` at every stage boundary)
        dev = batch.pillars.device
        bf16 = use_bf16(self.precision, dev)
        with autocast(bf16, dev):
            return self._forward(batch, state, bf16, lambda: full_precision(dev))

    def _forward(self, batch: CoopBatch, state: WorldState | None, bf16: bool, fp32) -> ModelOutput:
        if self.single:
            batch = ego_only(batch)
        rows = int(batch.record_len.sum())
        # 1. PointPillars, every agent in its own frame: X_j (sum N, D, H, W)
        with self.timer("encoder"):
            x = self.encoder(batch.pillars, batch.pillar_counts, batch.pillar_coords, rows,
                             channels_last=bf16 and self.channels_last).float()
        # 2. SOM: C_j = sigmoid(conv(X_j)); M_j = S(C_j); X_j <- X_j * M_j (what is sent)
        with self.timer("som"):
            x, m, _ = self.som(x)
        # 3. communication: warp X_j and M_j into the ego frame with T(j -> ego)
        with self.timer("communication"), fp32():
            xw, mw, valid = self.communicate(x, m, batch)
        # 4. aggregation: X^ = max_j warp(X_j), M^ = max_j warp(M_j), U^ = 1 - M^
        with self.timer("fusion"):
            x_hat = self.fusion(xw, valid, batch.record_len).float()
            m_hat = self._max_mask(mw, valid, batch.record_len)
            u_hat = 1.0 - m_hat
        # 5. TCE: warp H(t-1), F(t-1) by the ego motion; h = Phi(H, X^, F); H(t) = ConvGRU(H, h)
        with self.timer("tce"):
            if self.tce is not None:
                with fp32():
                    state = self._prepare_state(state, batch, x_hat)
                belief, hidden = self.tce(state.hidden, x_hat, state.recon)
                belief, hidden = belief.float(), [hl.float() for hl in hidden]
            else:
                belief = None  # no memory: nothing to carry or warp
        # 6. CDR: DDIM reverse chain from F_s, eq. 7 mixing by M^ and U^; F(t) = F_0
        denoise_loss = None
        with self.timer("cdr"):
            cond = belief if belief is not None else x_hat.new_zeros((x_hat.shape[0], self.cond_channels, *x_hat.shape[-2:]))
            if self.denoiser is not None:
                f, denoise_loss = self.refine(x_hat, cond, m_hat, u_hat, batch.seeds, fp32)
            elif self.belief_to_head is not None:
                f = x_hat + self.belief_to_head(belief).float()
            else:
                f = x_hat
        # 7. CenterPoint head on F(t)
        with self.timer("head"):
            maps = {k: v.float() for k, v in self.head(f).items()}
        new_state = WorldState(hidden, f, state.keys) if self.tce is not None else None
        return ModelOutput(maps, x_hat, m_hat, belief, f, self._bytes(batch, x), new_state, denoise_loss)

    # ------------------------------------------------------------------------------------------
    def communicate(self, x: torch.Tensor, m: torch.Tensor, batch: CoopBatch):
        """Warps every non-ego map (and its M) into its ego's frame; returns (x, m, valid)."""
        n = batch.record_len.tolist()
        t = torch.cat([batch.pairwise_t[b, :k, 0] for b, k in enumerate(n)])  # (rows, 4, 4): j -> ego
        is_ego = torch.zeros(len(t), dtype=torch.bool, device=x.device)
        is_ego[torch.cumsum(batch.record_len, 0) - batch.record_len] = True
        valid = torch.ones((len(t), 1, *x.shape[-2:]), dtype=torch.bool, device=x.device)
        if bool((~is_ego).any()):
            others = ~is_ego
            packed = torch.cat([x[others], m[others]], dim=1)
            warped, ok = warp_with_validity(packed, t[others], self.bev_range)
            x = x.clone()
            m = m.clone()
            x[others], m[others] = warped[:, : x.shape[1]], warped[:, x.shape[1] :]
            valid[others] = ok
        return x, m, valid

    @staticmethod
    def _max_mask(m: torch.Tensor, valid: torch.Tensor, record_len: torch.Tensor) -> torch.Tensor:
        out = []
        for ms, vs in zip(split_by_agent(m, record_len), split_by_agent(valid, record_len)):
            out.append((ms * vs.to(ms.dtype)).amax(dim=0))
        return torch.stack(out)

    def _prepare_state(self, state: WorldState | None, batch: CoopBatch, x_hat: torch.Tensor) -> WorldState:
        """Zero state at a scenario start / ego change; otherwise warped by the ego motion."""
        b, _, h, w = x_hat.shape
        keys = list(zip(batch.scenario, batch.ego_id))
        n_layers = self.tce.gru_layers
        ch = self.cond_channels
        if state is None or state.recon.shape[0] != b:
            hidden = [x_hat.new_zeros((b, ch, h, w)) for _ in range(n_layers)]
            return WorldState(hidden, x_hat.new_zeros(x_hat.shape), keys)
        reset = batch.scenario_start.to(x_hat.device).clone()
        for i, k in enumerate(keys):
            if i >= len(state.keys) or state.keys[i] != k:
                reset[i] = True
        keep = (~reset).to(x_hat.dtype)[:, None, None, None]
        motion = batch.ego_motion
        hidden = [warp_bev(hl, motion, self.bev_range) * keep for hl in state.hidden]
        recon = warp_bev(state.recon, motion, self.bev_range) * keep
        return WorldState(hidden, recon, keys)

    def refine(self, x_hat, cond, m_hat, u_hat, seeds, fp32=None):
        """CDR. Training: s ~ U{1..S}, global RNG noise. Inference: s = S, noise seeded per (scene,
        frame), or none with ``cdr.inference_noise: false``. Returns (F_0, denoising loss or None).

        ``cdr.input_scale: rms`` runs the chain on X^ / rms(X^) (per sample) and scales F_0 back.
        The denoising loss (training, ``denoise_loss_weight > 0``) compares the first step's
        prediction with the injected noise: mean(M^ (eps_obs - eps)^2 + U^ (eps_occ - eps)^2).
        """
        sched, c = self.scheduler, self.cdr_cfg
        fp32 = fp32 or (lambda: full_precision(x_hat.device))
        if self.training:
            s0 = int(torch.randint(1, sched.num_steps + 1, (1,)).item())
            noise = torch.randn_like(x_hat)
        else:
            s0 = sched.num_steps
            if c.inference_noise:
                noise = torch.stack([
                    torch.randn(x_hat.shape[1:], generator=torch.Generator(device=x_hat.device).manual_seed(int(s)),
                                device=x_hat.device, dtype=x_hat.dtype)
                    for s in seeds.tolist()
                ])
            else:
                noise = torch.zeros_like(x_hat)
        scale = None
        x0 = x_hat
        if c.input_scale == "rms":
            scale = x_hat.detach().pow(2).mean(dim=(1, 2, 3), keepdim=True).sqrt().clamp(min=1e-6)
            x0 = x_hat / scale
        with fp32():
            f = sched.add_noise(x0, noise, s0)
        f0, loss = f, None
        for s in sched.set_timesteps(s0):
            step = torch.full((x_hat.shape[0],), s, device=x_hat.device, dtype=torch.long)
            eps_obs, eps_occ = self.denoiser(f, cond, step)  # the network: bf16 when enabled
            with fp32():
                eps_obs, eps_occ = eps_obs.float(), eps_occ.float()
                if loss is None and self.training and c.denoise_loss_weight > 0:
                    loss = (m_hat * (eps_obs - noise).pow(2) + u_hat * (eps_occ - noise).pow(2)).mean()
                eps = m_hat * eps_obs + u_hat * eps_occ  # eq. 7
                f, f0 = sched.step(eps, s, f)
        if scale is not None:
            f0 = f0 * scale
        return f0, loss

    def _bytes(self, batch: CoopBatch, x: torch.Tensor) -> list:
        """Bytes the non-ego agents of each sample send: X_j * M_j, plus M_j when SOM is on."""
        if self.single:
            return [0] * batch.batch_size
        per = message_bytes(x.shape[1:], x.dtype)
        if self.som.enabled:
            per += message_bytes((1, *x.shape[-2:]), x.dtype)
        return [(int(n) - 1) * per for n in batch.record_len.tolist()]

    # -- streaming interface ----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the world memory (call at a scene start; also automatic on scenario/ego change)."""
        self._state = None

    @torch.no_grad()
    def step(self, batch: CoopBatch) -> ModelOutput:
        """One streamed frame: carries the memory from the previous call."""
        out = self(batch, self._state)
        self._state = out.state
        return out


def ego_only(batch: CoopBatch) -> CoopBatch:
    """Keeps each sample's ego (agent 0) only: the single-agent (no communication) mode."""
    starts = torch.cumsum(batch.record_len, 0) - batch.record_len
    row_of = torch.full((int(batch.record_len.sum()),), -1, dtype=torch.long, device=batch.record_len.device)
    row_of[starts] = torch.arange(len(starts), device=row_of.device)
    new_row = row_of[batch.pillar_coords[:, 0]]
    keep = new_row >= 0
    coords = batch.pillar_coords[keep].clone()
    coords[:, 0] = new_row[keep]
    kw = dict(batch.__dict__)
    kw.update(pillars=batch.pillars[keep], pillar_coords=coords, pillar_counts=batch.pillar_counts[keep],
              record_len=torch.ones_like(batch.record_len), pairwise_t=batch.pairwise_t[:, :1, :1],
              agent_mask=batch.agent_mask[:, :1], delay=batch.delay[:, :1], is_rsu=batch.is_rsu[:, :1])
    return CoopBatch(**kw)
