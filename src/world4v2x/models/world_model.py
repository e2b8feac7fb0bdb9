"""World4V2X: the one composition file. ``forward`` reads in the order of DESIGN.md section 2.

PointPillars (per agent, own frame) -> SOM -> communication (what is sent) -> V2X warp into the
ego frame -> validity-aware aggregation (X^, M^, U^) -> TCE memory (ego-motion-warped) -> CDR
deterministic diffusion -> CenterPoint head. ``som``, ``tce`` and ``cdr`` switch their stage off;
with all three off this is the frame-wise max-fusion baseline. The comparison methods of
``models/baselines`` are the same composition with another registered communication module
(``model.comm``) and fusion module (``model.fusion``), each its own config section ``{type:
name, ...}``; ``model.mode`` picks a registered composition (``models/compositions.py``): single
uses the ego's own map only, late fuses every agent's own detections by NMS in the ego frame
(trained as single), early gets one merged point cloud per sample from the data layer.
"""

from __future__ import annotations

import dataclasses
import time

import torch
import torch.nn as nn

from ..config import Config
from ..geometry.warp import warp_bev, warp_with_validity
from ..interfaces import CoopBatch, split_by_agent
from ..precision import autocast, full_precision, use_bf16, use_channels_last
from .comm import CommContext, build_comm
from .compositions import build_composition, ego_rows
from .encoder import PointPillars
from .fusion import FusionContext, build_fusion
from .heads import BEVGrid, CenterPointHead, heatmap_branch
from .memory import TemporalConsistencyEncoder
from .observability import (SpatialObservabilityMask, car_height_hits, evidence_map, evidence_points, free_space,
                            measured_observability)
from .outputs import ModelOutput, WorldState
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


class World4V2X(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        m, d = cfg.model, cfg.data
        self.mode = m.mode
        self.composition = build_composition(m.mode)  # which agents enter the stages, what they send
        self.top_k = m.head.top_k
        self.late_score_threshold = cfg.post.score_threshold  # late fusion sends boxes above it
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
        self.som = SpatialObservabilityMask(channels=ch, m_min=m.som.m_min, kernel_size=m.som.kernel_size,
                                            enabled=m.som.enabled, measured=m.som.measured)
        self.measured_dilation = m.som.measured_dilation
        self.car_z = tuple(float(v) for v in m.tce.car_z)
        self.evidence_frames = int(m.tce.evidence_frames) if m.tce.enabled and m.tce.observed_gates else 0
        self.evidence_dilation = int(round(m.tce.evidence_reach / cx))  # cells of the BEV map
        self.comm = build_comm(m.comm, channels=ch, som=m.som.enabled)
        self.fusion = build_fusion(m.fusion, ch)
        self.history_frames = int(getattr(self.fusion, "history_frames", 0))
        self.tce = (
            TemporalConsistencyEncoder(feat_channels=ch, hidden_channels=m.tce.hidden_channels, phi_layers=m.tce.phi_layers,
                                       gru_layers=m.tce.gru_layers, observed_gates=m.tce.observed_gates,
                                       observed_prior=m.tce.observed_prior, free_space=m.tce.free_space,
                                       recent=m.tce.evidence_frames > 0)
            if m.tce.enabled else None
        )
        self.cond_channels = m.tce.hidden_channels
        self.feedback = m.tce.feedback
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
        self.head = CenterPointHead(in_channels=ch, channels=m.head.channels, min_overlap=m.head.min_overlap,
                                    min_radius=m.head.min_radius, loss_weights=dataclasses.asdict(cfg.loss),
                                    top_k=m.head.top_k)
        # model.head.current: a heatmap on X^, which no memory enters (post.confirm_score reads it)
        self.current_head = heatmap_branch(ch, m.head.channels) if m.head.current else None
        self.precision = cfg.compute.precision
        self.channels_last = cfg.compute.channels_last
        self._state: WorldState | None = None
        self.timer = StageTimer()

    # ------------------------------------------------------------------------------------------
    def get_loss(self, out: "ModelOutput", batch: CoopBatch) -> dict:
        """One frame's training loss: the head's detection loss against the batch's GT, plus the
        weighted denoising term where CDR reports one and the current-frame heatmap's focal term
        (``model.head.current``, the same targets). A dict of terms with ``total``."""
        tg = self.head.assign(batch.gt_boxes, batch.gt_mask, self.grid, batch.dc_boxes, batch.dc_mask, batch.gt_age)
        loss = self.head.get_loss(out.maps, batch.gt_boxes, batch.gt_mask, self.grid, targets=tg)
        if out.current is not None:
            loss["current"] = self.head.heatmap_loss(out.current, tg)
            loss["total"] = loss["total"] + loss["current"]
        if out.denoise_loss is not None:
            loss["denoise"] = self.cdr_cfg.denoise_loss_weight * out.denoise_loss
            loss["total"] = loss["total"] + loss["denoise"]
        return loss

    def decode(self, out: "ModelOutput") -> list:
        """Per sample (boxes (K, 7), scores (K,)) before post-processing, ego frame: late fusion's
        merged boxes, else the head's decoding of the maps."""
        return out.boxes if out.boxes is not None else self.head.decode(out.maps, self.grid)

    # ------------------------------------------------------------------------------------------
    def forward(self, batch: CoopBatch, state: WorldState | None = None) -> ModelOutput:
        # bf16 autocast over the whole frame when the precision says so (one region, so each
        # weight is cast once); the warps, the SOM normalisation, the DDIM arithmetic and the
        # outputs stay fp32 (``full_precision`` regions, ``.float()`` at every stage boundary)
        dev = batch.pillars.device
        bf16 = use_bf16(self.precision, dev)
        with autocast(bf16, dev):
            if self.composition.own_inference and not self.training:
                return self.composition.infer(self, batch)
            return self._forward(batch, state, bf16, lambda: full_precision(dev))

    @property
    def stateful(self) -> bool:
        """Whether frames depend on earlier frames (memory, history or a receiver memory)."""
        return self.tce is not None or self.history_frames > 0 or getattr(self.comm, "stateful", False)

    def _forward(self, batch: CoopBatch, state: WorldState | None, bf16: bool, fp32) -> ModelOutput:
        batch = self.composition.agents(batch)
        rows = int(batch.record_len.sum())
        # 1. PointPillars, every agent in its own frame: X_j (sum N, D, H, W)
        with self.timer("encoder"):
            x = self.encoder(batch.pillars, batch.pillar_counts, batch.pillar_coords, rows,
                             channels_last=use_channels_last(self.channels_last, self.precision, batch.pillars.device)).float()
        if self.stateful:
            with fp32():
                state = self._prepare_state(state, batch, x)
        # 2. SOM: C_j = sigmoid(conv(X_j)); M_j = S(C_j); X_j <- X_j * M_j (what is sent)
        # the agents' measured observability O_j, once, for the SOM (model.som.measured) and for the
        # memory's gates (model.tce.observed_gates: warped with the maps)
        gates_read = self.tce is not None and self.tce.observed_gates
        with self.timer("som"):
            o = self.observed(batch.pillar_coords, rows, x) if self.som.measured or gates_read else None
            x, m, _ = self.apply_som(x, batch.pillar_coords, rows, observed=o)
        own = x[ego_rows(batch)]  # the ego's own map (the history of fusions that keep one)
        observed = o if gates_read else None
        # 3. communication: what each agent sends, warped into the ego frame with T(j -> ego)
        with self.timer("communication"):
            xw, mw, valid, comm = self.communicate(x, m, batch, state, fp32, observed=observed)
        observed, recent, evidence = comm.observed, None, None
        if gates_read and (self.tce.free_space or self.evidence_frames):
            with self.timer("som"):
                t = self._row_transforms(batch)
                if self.tce.free_space:  # where the agents' rays saw empty space, ray-cast in the ego frame
                    observed = torch.cat([observed, free_space(batch.pillars, batch.pillar_counts, batch.pillar_coords,
                                                               t, rows, x.shape[-2:], self.bev_range, self.car_z)], dim=1)
                if self.evidence_frames:  # E^: the car-height returns of the earlier frames, 1/K less per frame
                    hits = car_height_hits(batch.pillars, batch.pillar_counts, batch.pillar_coords, t, rows,
                                           x.shape[-2:], self.bev_range, self.car_z)
                    recent = evidence_map(state.evidence, self.evidence_frames, x.shape[-2:], self.bev_range,
                                          self.evidence_dilation)
                    now = evidence_points(self._max_mask(hits, valid, batch.record_len), self.bev_range)
                    evidence = [torch.cat([old, new]) for old, new in zip(state.evidence, now)]
        ctx = None
        if getattr(self.fusion, "uses_context", False):
            ctx = FusionContext(batch.agent_rows("delay").to(x.device), batch.agent_rows("is_rsu").to(x.device),
                                batch.agent_rows("speed").to(x.device),
                                state.history if state is not None else [],
                                state.history_valid if state is not None else None, comm.aux)
        x_hat, m_hat, belief, hidden, f, maps, denoise_loss = self.aggregate_and_refine(
            xw, mw, valid, batch.record_len, state.hidden if self.tce is not None else None,
            state.recon if self.tce is not None else None, batch.seeds, fp32, ctx,
            observed=observed, recent=recent)
        new_state = None
        if self.stateful:
            hist, hvalid = state.history, state.history_valid
            if self.history_frames > 0:
                hist = [own.float()] + hist[: self.history_frames - 1]
                hvalid = torch.cat([torch.ones_like(hvalid[:, :1]), hvalid[:, :-1]], dim=1)
            carried = self.fed_back(x_hat, f) if self.tce is not None else None
            new_state = WorldState(hidden, carried, state.keys, hist, hvalid,
                                   comm.memory if comm.memory is not None else state.memory, evidence)
        current = None
        if self.current_head is not None:
            with self.timer("current head"):
                current = self.current_head(x_hat).float()
        return ModelOutput(maps, x_hat, m_hat, belief, f, self.composition.messages(batch, comm.messages), new_state,
                           denoise_loss, current=current)

    def observed(self, coords: torch.Tensor, rows: int, x: torch.Tensor) -> torch.Tensor:
        """Each agent's measured observability O_j on its feature map (``model.som.measured``,
        ``model.tce.observed_gates``)."""
        return measured_observability(coords, rows, (self.encoder.ny, self.encoder.nx), x.shape[-2:],
                                      self.measured_dilation)

    @staticmethod
    def _row_transforms(batch: CoopBatch) -> torch.Tensor:
        """(rows, 4, 4) T(agent -> ego) of every stacked agent: the transform the ego has for it."""
        return torch.cat([batch.pairwise_t[b, :k, 0] for b, k in enumerate(batch.record_len.tolist())])

    def apply_som(self, x: torch.Tensor, coords: torch.Tensor, rows: int, observed: torch.Tensor | None = None):
        """SOM on the (rows, D, H, W) maps, given the rows' pillars ``coords`` (P, 3) for the
        measured observability where ``model.som.measured`` asks for it (``observed``: that
        observability, already computed): (X * M, M, C)."""
        if self.som.measured and observed is None:
            observed = self.observed(coords, rows, x)
        return self.som(x, observed if self.som.measured else None)

    def fed_back(self, x_hat: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """The map the memory carries to the next frame beside H (``model.tce.feedback``): F(t),
        or the aggregated X^(t)."""
        return f if self.feedback == "refined" else x_hat

    def aggregate_and_refine(self, xw, mw, valid, record_len, hidden, recon, seeds, fp32, ctx=None, observed=None,
                             recent=None):
        """Steps 4-7 on the maps in the ego frame: aggregation (X^, M^, U^), TCE on the warped
        memory (``hidden``, ``recon``; None without TCE), CDR and the head. ``record_len`` None:
        all rows are one sample's agents (the exported ego graph). ``observed``: the agents'
        measured observability in the ego frame (rows, C, H, W), which ``model.tce.observed_gates``
        needs (C = 2 with ``model.tce.free_space``: O_j, Fr_j); ``recent``: (B, 1, H, W) E^ of the
        earlier frames (``model.tce.evidence_frames``), entering the gates as R^ = recent (1 - O^).
        Returns (x_hat, m_hat, belief, new hidden, F(t), head maps, denoising loss or None)."""
        # 4. aggregation: X^ = max_j warp(X_j), M^ = max_j warp(M_j), U^ = 1 - M^
        with self.timer("fusion"):
            if ctx is not None:
                x_hat = self.fusion(xw, valid, record_len, ctx=ctx).float()
            else:
                x_hat = self.fusion(xw, valid, record_len).float()
            m_hat = self._max_mask(mw, valid, record_len)
            u_hat = 1.0 - m_hat
        # 5. TCE: h = Phi(H, X^, F); H(t) = ConvGRU(H, h) (H(t-1), F(t-1) already ego-motion-warped)
        with self.timer("tce"):
            if self.tce is not None:
                o_hat = self._max_mask(observed, valid, record_len) if observed is not None else None
                if o_hat is not None and o_hat.shape[1] == 2:  # [O^, Fr^]: seen empty where no return lies
                    o_hat = torch.cat([o_hat[:, :1], o_hat[:, 1:] * (1.0 - o_hat[:, :1])], dim=1)
                if recent is not None:  # R^: where something car-high stood lately and nobody sees now
                    o_hat = torch.cat([o_hat, recent * (1.0 - o_hat[:, :1])], dim=1)
                belief, hidden = self.tce(hidden, x_hat, recon, o_hat)
                belief, hidden = belief.float(), [hl.float() for hl in hidden]
            else:
                belief, hidden = None, []  # no memory: nothing to carry or warp
        # 6. CDR: DDIM reverse chain from F_s, eq. 7 mixing by M^ and U^; F(t) = F_0
        denoise_loss = None
        with self.timer("cdr"):
            cond = belief if belief is not None else x_hat.new_zeros((x_hat.shape[0], self.cond_channels, *x_hat.shape[-2:]))
            if self.denoiser is not None:
                f, denoise_loss = self.refine(x_hat, cond, m_hat, u_hat, seeds, fp32)
            elif self.belief_to_head is not None:
                f = x_hat + self.belief_to_head(belief).float()
            else:
                f = x_hat
        # 7. CenterPoint head on F(t)
        with self.timer("head"):
            maps = {k: v.float() for k, v in self.head(f).items()}
        return x_hat, m_hat, belief, hidden, f, maps, denoise_loss

    # ------------------------------------------------------------------------------------------
    def communicate(self, x: torch.Tensor, m: torch.Tensor, batch: CoopBatch, state: WorldState | None = None, fp32=None,
                    observed: torch.Tensor | None = None):
        """What every non-ego agent sends (``self.comm``), warped into its ego's frame.

        A sender-frame module runs before the warp, an ego-frame module after it. Returns (x, m,
        valid, CommResult) with x / m / valid (sum N, ., H, W) in the ego frame; the result's
        per-agent ``aux`` maps are warped with x, and so is ``observed`` (the agents' measured
        observability, sent beside the map), returned as the result's ``observed``."""
        fp32 = fp32 or (lambda: full_precision(x.device))
        rows = x.shape[0]
        egos = ego_rows(batch)
        is_ego = torch.zeros(rows, dtype=torch.bool, device=x.device)
        is_ego[egos] = True
        ctx = CommContext(confidence=self.head.heatmap, batch=batch)
        res = None
        if self.comm.frame == "sender":
            res = self.comm(x, m, is_ego, ctx)
            x, m = res.x.float(), res.m.float()
        n = batch.record_len.tolist()
        t = self._row_transforms(batch)  # (rows, 4, 4): j -> ego
        valid = torch.ones((rows, 1, *x.shape[-2:]), dtype=torch.bool, device=x.device)
        spatial = [k for k, v in (res.aux.items() if res is not None else ())
                   if torch.is_tensor(v) and v.dim() == 4 and v.shape[0] == rows]
        if rows > len(n):  # some sample has other agents
            # each sample's rows are [ego, others...]: every map is split into those row chunks,
            # the non-ego chunks are warped as one stack on one sampling grid, and one
            # concatenation per map puts the rows back. Splits, not slices (a slice's backward
            # fills a zero tensor of the whole stack, a split's is one concatenation), and no
            # channel concatenation of the maps (no clone or boolean-mask writes either; the same values)
            sizes, other = [], []
            for k in n:
                sizes += [1] + ([k - 1] if k > 1 else [])
                other += [False] + ([True] if k > 1 else [])
            moved_sizes = [k for k, o in zip(sizes, other) if o]

            def moved(v):
                return torch.cat([c for c, o in zip(torch.split(v, sizes), other) if o])

            def put_back(full, warped):
                w = iter(torch.split(warped, moved_sizes))
                return torch.cat([next(w) if o else c for c, o in zip(torch.split(full, sizes), other)])

            maps = [x, m] + [res.aux[k].float() for k in spatial] + ([observed] if observed is not None else [])
            with fp32():
                warped, ok = warp_with_validity([moved(v) for v in maps], moved(t), self.bev_range)
            x, m, valid = put_back(x, warped[0]), put_back(m, warped[1]), put_back(valid, ok)
            for k, full, w in zip(spatial, maps[2:], warped[2:]):
                res.aux[k] = put_back(full, w)
            if observed is not None:
                observed = put_back(observed, warped[-1])
        if self.comm.frame == "ego":
            ctx.valid = valid
            ctx.memory = state.memory if state is not None else None
            res = self.comm(x, m, is_ego, ctx)
            x, m = res.x.float(), res.m.float()
            if res.valid is not None:
                valid = res.valid
        res.observed = observed
        return x, m, valid, res

    @staticmethod
    def _max_mask(m: torch.Tensor, valid: torch.Tensor, record_len: torch.Tensor) -> torch.Tensor:
        out = []
        for ms, vs in zip(split_by_agent(m, record_len), split_by_agent(valid, record_len)):
            out.append((ms * vs.to(ms.dtype)).amax(dim=0))
        return torch.stack(out)

    def _prepare_state(self, state: WorldState | None, batch: CoopBatch, x: torch.Tensor) -> WorldState:
        """Zero state at a scenario start / ego change; otherwise warped by the ego motion.
        ``x`` (sum N, D, H, W) gives the map size."""
        b = batch.batch_size
        _, d, h, w = x.shape
        keys = list(zip(batch.scenario, batch.ego_id))
        ch, k = self.cond_channels, self.history_frames
        if state is None or len(state.keys) != b:
            hidden = [x.new_zeros((b, ch, h, w)) for _ in range(self.tce.gru_layers)] if self.tce is not None else []
            recon = x.new_zeros((b, d, h, w)) if self.tce is not None else None
            history = [x.new_zeros((b, d, h, w)) for _ in range(k)]
            hvalid = torch.zeros((b, k), dtype=torch.bool, device=x.device)
            evidence = [x.new_zeros((0, 3)) for _ in range(b)] if self.evidence_frames else None
            return WorldState(hidden, recon, keys, history, hvalid, [{} for _ in range(b)], evidence)
        reset = batch.scenario_start.to(x.device).clone()
        for i, key in enumerate(keys):
            if state.keys[i] != key:
                reset[i] = True
        keep = (~reset).to(x.dtype)[:, None, None, None]
        motion = batch.ego_motion

        def move(t):
            return warp_bev(t, motion, self.bev_range) * keep

        hidden = [move(hl) for hl in state.hidden]
        recon = move(state.recon) if state.recon is not None else None
        history = [move(hl) for hl in state.history]
        hvalid = state.history_valid & ~reset[:, None] if state.history_valid is not None else None
        memory = None
        if state.memory is not None:
            memory = []
            for i, mem in enumerate(state.memory):
                if bool(reset[i]) or not mem:
                    memory.append({})
                    continue
                ids = list(mem)
                moved = warp_bev(torch.stack([mem[a] for a in ids]), motion[i:i + 1].expand(len(ids), 4, 4), self.bev_range)
                memory.append(dict(zip(ids, moved)))
        evidence = None
        if self.evidence_frames:  # the remembered returns: moved exactly, one frame older, forgotten at K
            evidence = []
            for i, pts in enumerate(state.evidence if state.evidence is not None else [x.new_zeros((0, 3))] * b):
                m2 = motion[i].to(pts.dtype)
                moved = torch.cat([pts[:, :2] @ m2[:2, :2].T + m2[:2, 3], pts[:, 2:] + 1.0], 1)
                evidence.append(moved[moved[:, 2] < self.evidence_frames] if not bool(reset[i]) else pts[:0])
        return WorldState(hidden, recon, keys, history, hvalid, memory, evidence)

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
