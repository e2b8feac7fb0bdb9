"""Strict, typed configuration.

A config is a YAML file that may name a ``base`` file (relative to itself); the base is loaded
first and the file's own keys override it, recursively. Every file is checked on its own against
the dataclass schema below, so an unknown key or a wrong type is reported with the file that holds
it. Derived sizes (pillar grid, BEV feature size, cell size) are properties computed here, once,
and are never written in YAML.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import yaml

# the shipped configs live inside the package, so a wheel and a checkout find them the same way
CONFIG_DIR = Path(str(importlib.resources.files("world4v2x").joinpath("configs")))


class ConfigError(ValueError):
    """A config file is malformed; the message names the file and the key."""


# ----------------------------------------------------------------------------------------------
# schema
# ----------------------------------------------------------------------------------------------


@dataclass
class DataConfig:
    """Dataset layout, pillar grid and the cooperative setting of the OPV2V protocol."""

    root: str = "data/demo"
    # [xmin, ymin, zmin, xmax, ymax, zmax] of the pillar grid, metres, in each agent's LiDAR frame
    lidar_range: list[float] = field(default_factory=lambda: [-140.8, -40.0, -3.0, 140.8, 40.0, 1.0])
    voxel_size: list[float] = field(default_factory=lambda: [0.4, 0.4, 4.0])
    max_points_per_pillar: int = 32
    max_pillars: int = 32000
    comm_range: float = 70.0
    max_agents: int = 5
    # a box counts when all 8 corners lie inside (ego frame)
    eval_range: list[float] = field(default_factory=lambda: [-140.0, -40.0, -3.0, 140.0, 40.0, 1.0])
    # own-body crop in each agent's LiDAR frame: [xmin, xmax, ymin, ymax]
    body_box: list[float] = field(default_factory=lambda: [-1.95, 2.95, -1.1, 1.1])
    clip_length: int = 4
    clip_stride: int = 2
    use_cache: bool = True
    # early fusion's data side: every agent's cloud is moved into the ego frame with its transmitted
    # pose and merged with the ego's, so a sample holds one agent (needs model.mode: early)
    merge_clouds: bool = False
    # which agents take part and who is the test ego: "world4v2x" (smallest CAV id; the ego and its
    # nearest in range) or "opencood" (OpenCOOD's string order of the folder names, its first
    # max_agents, range on the transmitted pose): the latter reproduces published OPV2V/V2XSet numbers
    protocol: Literal["world4v2x", "opencood"] = "world4v2x"
    # ground truth: "visible" (the field's protocol: vehicles some member agent's LiDAR hits now,
    # never the CAVs) or "all" (every vehicle in the evaluation range, CAVs included; needs the
    # simulator's world_state.json); "all" adds recall by visibility class to the results;
    # "recent" (ground truth that remembers): visible now + occluded_recent + the CAVs, and the
    # vehicles no member agent has seen within recent_frames are don't-care (a detection on one is
    # neither TP nor FP; in training their heatmap footprint is neither positive nor negative)
    gt: Literal["visible", "all", "recent"] = "visible"
    # "occluded_recent": not hit now but hit by a member agent within this many past frames (1 s)
    recent_frames: int = 10


@dataclass
class WildConfig:
    """The async / noisy / lossy setting (DESIGN.md sec. 3 and 7)."""

    setting: Literal["sync", "async"] = "sync"
    transmission_delay_ms: float = 200.0
    backbone_delay_ms: float = 10.0
    pose_noise_xy: float = 0.2  # metres, std
    pose_noise_yaw: float = 0.2  # degrees, std
    message_loss: float = 0.0  # probability that a non-ego message is dropped
    seed: int = 0

    @property
    def delay_frames(self) -> int:
        """Frames of delay for non-ego agents: floor(total ms / 100), 0 in sync."""
        if self.setting == "sync":
            return 0
        return int(math.floor((self.transmission_delay_ms + self.backbone_delay_ms) / 100.0))

    @property
    def noisy(self) -> bool:
        return self.setting == "async" and (self.pose_noise_xy > 0 or self.pose_noise_yaw > 0)


@dataclass
class EncoderConfig:
    pfn_channels: int = 64
    layer_nums: list[int] = field(default_factory=lambda: [3, 5, 8])
    layer_strides: list[int] = field(default_factory=lambda: [2, 2, 2])
    num_filters: list[int] = field(default_factory=lambda: [64, 128, 256])
    upsample_strides: list[int] = field(default_factory=lambda: [1, 2, 4])
    num_upsample_filters: list[int] = field(default_factory=lambda: [128, 128, 128])
    shrink_channels: int = 256  # 0: keep the concatenated channels
    shrink_stride: int = 2  # extra downsampling of the shrink conv (1 or 2)


@dataclass
class SOMConfig:
    enabled: bool = True
    m_min: float = 0.1
    kernel_size: int = 3
    # M_j <- M_j * O_j: the mask also says where agent j's LiDAR returned points (O_j = 1 in a cell
    # with a pillar or within measured_dilation cells of it, 0 in the shadows), so the CDR mixes by
    # its occluded-branch prediction wherever no agent saw (eq. 7); false: the learned mask alone
    measured: bool = False
    measured_dilation: int = 1


@dataclass
class TCEConfig:
    enabled: bool = True
    hidden_channels: int = 64
    phi_layers: int = 2
    gru_layers: int = 2
    # what the memory carries to t + 1 beside H and Phi reads there: refined, F(t) (the paper's
    # Phi(H(t-1), X^(t), F(t-1))); fused, X^(t) (the aggregated observation: a box the refinement
    # made up is not fed back to re-create itself)
    feedback: Literal["refined", "fused"] = "refined"
    # the measured observability O^ = max_j O_j (1 where some member agent's LiDAR returned a point
    # in the cell or next to it, from the pillars; 0 in every agent's shadow) also enters the gate
    # of Phi and the update and reset gates of every ConvGRU layer, through zero-initialised
    # convolutions (a model given it starts as the file it is fine-tuned from): the paper's gates
    # read features only, which cannot tell a cell nobody sees from empty ground
    observed_gates: bool = False
    # with observed_gates, where those convolutions start: 0 (zero, the file's function); p > 0: at
    # a cell no agent observes, Phi's gate logit starts p higher (h takes more of the history
    # branch) and each ConvGRU update gate's p lower (more of the state kept), observed cells as
    # without it. A zero start moves the gates little in a fine-tuning; this sets the hypothesis'
    # direction and lets training undo it
    observed_prior: float = 0.0
    # with observed_gates, the gates also read where the agents' rays saw empty space: Fr^, the
    # cells a LiDAR ray crossed at car height (ego-frame z within car_z) on its way to a return
    # and no return lies in (one ray per pillar, ray-cast in the ego frame with the transmitted
    # poses). O^ alone is 0 on empty ground far from a sensor as in a shadow; with Fr^ a cell is
    # hit, seen empty or unknown. With observed_prior p, a cell seen empty starts with the
    # opposite offset: Phi's gate p lower (the observation replaces the memory), the update gates
    # p higher
    free_space: bool = False
    # with observed_gates, K > 0: the gates also read where a car was, R^ = E^ (1 - O^): E^ the
    # memory of car-height returns (ego-frame z within car_z) of the member agents, 1 in the frame
    # of the return and less by 1/K each frame after it (warped with the ego motion, carried in
    # the world state), so R^ is high where something car-high stood within the last K frames and
    # nobody sees now (a car gone behind a bus) and 0 inside a building or in a shadow nothing
    # stood in. With observed_prior p the prior's offset sits on R^ instead of on every unobserved
    # cell: Phi's gate +p R^ (more history), the update gates -p R^ (more state kept)
    evidence_frames: int = 0
    # how far around a remembered return R^ reaches (metres, dilation by whole BEV cells): a car's
    # returns lie on the sides its agents saw, its centre (where the head's peak is) up to half a
    # car's length away
    evidence_reach: float = 1.6
    # the car-height band of free_space and evidence_frames (ego-frame metres; the evidence gate's)
    car_z: list[float] = field(default_factory=lambda: [-1.6, -0.5])


@dataclass
class CDRConfig:
    enabled: bool = True
    steps: int = 2
    alpha_bar_final: float = 0.5
    schedule: Literal["linear", "cosine"] = "linear"
    # eps_theta: "film" = a single-scale stack of FiLM conv blocks (body_layers of them);
    # "unet" = a small U-Net (unet_levels scales, skips, the step and the belief h at every scale)
    denoiser: Literal["film", "unet"] = "film"
    hidden_channels: int = 64
    body_layers: int = 3
    unet_levels: int = 3
    time_embed_dim: int = 32
    # detection loss alone (0, the paper) or plus the denoising loss on the injected noise,
    # |eps - eps_true|^2 with eps = M^ eps_obs + U^ eps_occ (eq. 7): no ground truth involved
    denoise_loss_weight: float = 0.0
    # start of the reverse chain at inference: seeded noise (true) or none, F_S = sqrt(abar_S) X^
    inference_noise: bool = True
    # scale of X^ against the unit-variance noise: "none" (the paper's eq. 3 as written) or "rms"
    # (X^ divided by its per-sample RMS before noising and F_0 multiplied back), so that abar_S
    # sets the signal-to-noise ratio instead of the learned feature scale
    input_scale: Literal["none", "rms"] = "none"


@dataclass
class HeadConfig:
    channels: int = 64
    min_overlap: float = 0.1
    min_radius: int = 2
    top_k: int = 100
    # a second heatmap on the current aggregation X^ (what a frame-wise model's head sees: no
    # memory enters it), trained beside the main head on the same targets: an objectness score the
    # memory cannot inflate, which post.confirm_score reads
    current: bool = False


@dataclass
class ComputeConfig:
    """How the network runs, not what it computes (may be changed on a trained checkpoint)."""

    # fp32 | bf16 | auto (bf16 where the CPU has AMX/AVX512-BF16 or the GPU is Ampere or newer)
    precision: Literal["fp32", "bf16", "auto"] = "auto"
    # channels-last memory layout for the conv stages: on a CPU in fp32 and bf16, on a GPU in bf16
    channels_last: bool = True


# ----------------------------------------------------------------------------------------------
# method sections: a registered module's own part of the config
# ----------------------------------------------------------------------------------------------

# the sections a registered module owns: ``type`` names the module, every other key is one of its
# own constructor arguments (models/registry.py derives the schema from the signature)
SECTION_KEYS = ("model.comm", "model.fusion")
SECTIONS: dict = {key: {} for key in SECTION_KEYS}


def register_section(key: str, name: str, schema: type) -> None:
    """Called by the model registries: ``schema`` is the dataclass of module ``name``'s section."""
    table = SECTIONS[key]
    if name in table:
        raise ValueError(f"{key} type '{name}' registered twice")
    table[name] = schema


def _registered(key: str) -> dict:
    """The section schemas of ``key``; the registered modules define them, so the first config
    that needs one imports the model package (where every method registers)."""
    if not SECTIONS[key]:
        from . import models  # noqa: F401  (registration)
    return SECTIONS[key]


def section(key: str, name: str, **values):
    """An instance of module ``name``'s section of ``key`` (defaults for the values not given)."""
    return _section_schema(key, {"type": name}, "config")(**values)


def _section_schema(key: str, raw: dict, where: str, default: str | None = None) -> type:
    name = raw.get("type", default)
    if not isinstance(name, str):
        raise ConfigError(f"{where}: key '{key}.type' must be the name of a registered module, got {name!r}")
    table = _registered(key)
    if name not in table:
        raise ConfigError(f"{where}: key '{key}.type' = '{name}' is not registered (known: {', '.join(sorted(table))})")
    return table[name]


def _check_method_section(value: Any, key: str, where: str, default: str | None = None) -> dict:
    """A section as written (a mapping with ``type`` and the module's own keys, or just the
    module's name); a mapping without ``type`` (an override of some keys of a base file's
    section) is checked against ``default``, the module it will merge into, or left for the
    merged config when that is not known yet."""
    if isinstance(value, str):
        value = {"type": value}
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: key '{key}' must be a mapping (type: <module> and its keys) or a module name, "
                          f"got {type(value).__name__}")
    if "type" not in value and default is None:
        return dict(value)
    schema = _section_schema(key, value, where, default)
    own = {k: v for k, v in value.items() if k != "type"}
    out = _check_section(own, schema, key, where, own=f"{key}.type {schema.type_name} takes")
    return ({"type": value["type"]} if "type" in value else {}) | out


@dataclass
class ModelConfig:
    method: str = "world4v2x"
    # cooperative: intermediate fusion; single: the ego's own map; late: every agent's own
    # detections moved into the ego frame and merged by NMS (trained as single); early: all
    # agents' points merged in the ego frame before the encoder (the data layer merges them)
    mode: Literal["cooperative", "single", "late", "early"] = "cooperative"
    # what each non-ego agent sends (models/comm and the comparison methods): ``type`` and that
    # module's own keys, e.g. {type: where2comm, threshold: 0.01, smooth_sigma: 1.0}
    comm: Any = field(default_factory=lambda: section("model.comm", "dense"))
    # how the warped maps are aggregated (models/fusion, models/baselines): ``type`` and its keys
    fusion: Any = field(default_factory=lambda: section("model.fusion", "max"))
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    som: SOMConfig = field(default_factory=SOMConfig)
    tce: TCEConfig = field(default_factory=TCEConfig)
    cdr: CDRConfig = field(default_factory=CDRConfig)
    head: HeadConfig = field(default_factory=HeadConfig)


@dataclass
class LossConfig:
    heatmap_weight: float = 1.0
    offset_weight: float = 1.0
    z_weight: float = 1.0
    size_weight: float = 1.0
    rot_weight: float = 1.0
    focal_alpha: float = 2.0
    focal_beta: float = 4.0
    # the weight of the occluded_recent targets (``data.gt: recent``: hit by a member agent within
    # the window, not now) in the heatmap's positive term and the regressions; 1: as every target
    hidden_weight: float = 1.0


@dataclass
class PostConfig:
    score_threshold: float = 0.2
    nms_iou: float = 0.15
    nms_pre: int = 1000
    max_detections: int = 100
    max_box_size: float = 6.0
    # the evidence gate (eval/evidence.py): a detection is kept only where some member agent got a
    # LiDAR return at car height (ego-frame z within evidence_z) within evidence_dilation metres
    # of its footprint during the last evidence_frames frames; 0 frames: off
    evidence_frames: int = 0
    evidence_dilation: float = 0.8
    evidence_z: list[float] = field(default_factory=lambda: [-1.6, -0.5])
    # and the memory (TCE's hidden state and fed-back map) cleared where the gate finds no
    # evidence: a belief with no return behind it for evidence_frames frames is forgotten, not
    # only hidden from the output (needs evidence_frames > 0)
    evidence_memory: bool = False
    # confirmation by the current-frame objectness (model.head.current): a detection with a return
    # behind it in the current frame (the gate's last frame) is kept only where the current
    # heatmap reaches confirm_score within confirm_radius metres of its centre; a detection with
    # evidence earlier in the window only is the memory's and is kept. 0: off
    confirm_score: float = 0.0
    confirm_radius: float = 2.0


@dataclass
class TrainConfig:
    lr: float = 1e-3
    weight_decay: float = 1e-4
    batch_size: int = 4
    epochs: int = 20
    max_steps: int = 0  # 0: epochs decide
    lr_schedule: Literal["cosine", "step", "constant"] = "cosine"
    warmup_steps: int = 50
    grad_clip: float = 10.0
    num_workers: int = 0
    seed: int = 0
    # sync-then-async recipe: the last fraction of the steps trains on the async setting
    async_finetune_fraction: float = 0.0
    log_every: int = 10
    ckpt_every: int = 200
    eval_every: int = 0  # steps; 0: only at the end
    val_max_frames: int = 200
    # warm start: a checkpoint whose matching weights (same name and shape) initialise the model
    # before step 0, e.g. a trained Model 3 for World4V2X (encoder, SOM, head); "" = none
    init_from: str = ""
    # truncated back-propagation with a burn-in: before each clip's L frames, the model runs over
    # the scenario's B preceding frames as it runs at test time (eval mode, no gradient) and the
    # clip starts from that memory instead of an empty one (a clip near the scenario start gets
    # fewer, the memory then starts empty at frame 0 as in the test stream); models without a
    # memory skip them. 0: every clip starts from an empty memory
    burn_in_frames: int = 0
    # with data.gt = "recent": a ground-truth vehicle the training clip's model cannot know of (last
    # hit by a member agent before the first frame its memory took in: the burn-in's first frame,
    # frame 0 of the scenario, the clip's first frame without a burn-in, the current frame for a
    # model without a memory) is don't-care in the loss instead of a positive. Without it, a car
    # out of sight for 15 frames is a target after 6 frames of memory, which only a guess can hit.
    # Evaluation is unchanged (its memory spans the whole scenario)
    gt_within_memory: bool = False
    # streaming training (the memory carried from one step to the next): each of the batch's clips
    # is a lane that walks through its scenario clip after clip (L consecutive frames, the next
    # clip starting where the last ended; data.clip_stride is not used), one CAV ego per pass, and
    # each clip starts from the memory (detached) the lane's last clip ended with, so training
    # meets memories as old as the scenario, as the test stream does; a lane's next scenario starts
    # empty. Replaces the burn-in (needs burn_in_frames 0); models without a memory ignore it
    carry_memory: bool = False
    # the modules that train (top-level names of the model, e.g. [current_head]); the rest is
    # frozen and runs as at inference (eval mode: running BatchNorm statistics, the noise-free
    # reverse chain). Empty: every parameter trains
    trainable: list[str] = field(default_factory=list)


@dataclass
class Config:
    name: str
    data: DataConfig = field(default_factory=DataConfig)
    wild: WildConfig = field(default_factory=WildConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    post: PostConfig = field(default_factory=PostConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    compute: ComputeConfig = field(default_factory=ComputeConfig)

    # ---- derived sizes: computed once, here -------------------------------------------------
    @property
    def grid_size(self) -> tuple[int, int, int]:
        """Pillar grid (nx, ny, nz) from lidar_range and voxel_size."""
        r, v = self.data.lidar_range, self.data.voxel_size
        return tuple(int(round((r[i + 3] - r[i]) / v[i])) for i in range(3))  # type: ignore[return-value]

    @property
    def feature_stride(self) -> int:
        """Pillar cells per BEV feature cell after the backbone (and shrink)."""
        e = self.model.encoder
        s = e.layer_strides[0] // e.upsample_strides[0] if e.upsample_strides[0] >= 1 else 1
        return s * (e.shrink_stride if e.shrink_channels > 0 else 1)

    @property
    def bev_shape(self) -> tuple[int, int]:
        """(H, W) of the BEV feature maps: H along y, W along x."""
        nx, ny, _ = self.grid_size
        s = self.feature_stride
        return ny // s, nx // s

    @property
    def bev_cell(self) -> tuple[float, float]:
        """Metres per BEV feature cell (x, y)."""
        s = self.feature_stride
        return self.data.voxel_size[0] * s, self.data.voxel_size[1] * s

    def validate(self, where: str = "config") -> None:
        """Checks across fields; raises ConfigError naming the key."""
        d, e = self.data, self.model.encoder
        if len(d.lidar_range) != 6 or len(d.eval_range) != 6 or len(d.voxel_size) != 3:
            raise ConfigError(f"{where}: data.lidar_range/eval_range need 6 numbers, voxel_size 3")
        self._check_numbers(where)
        if self.model.som.measured and not self.model.som.enabled:
            raise ConfigError(f"{where}: model.som.measured needs model.som.enabled: true (without SOM there is "
                              "no mask to multiply by the measured observability)")
        if self.model.tce.observed_gates and not self.model.tce.enabled:
            raise ConfigError(f"{where}: model.tce.observed_gates needs model.tce.enabled: true (without TCE there "
                              "are no memory gates to read the observability)")
        tce = self.model.tce
        for key, why in (("observed_prior", "it sets where the gates' observability convolutions start"),
                         ("free_space", "the free space enters the gates through their observability convolutions"),
                         ("evidence_frames", "where a car was enters the gates through their observability convolutions")):
            if getattr(tce, key) and not tce.observed_gates:
                raise ConfigError(f"{where}: model.tce.{key} needs model.tce.observed_gates: true ({why})")
        self._check_band("model.tce.car_z", tce.car_z, where)
        for i in range(3):
            if d.lidar_range[i + 3] <= d.lidar_range[i]:
                raise ConfigError(f"{where}: data.lidar_range: max must exceed min on axis {i}")
            span = (d.lidar_range[i + 3] - d.lidar_range[i]) / d.voxel_size[i]
            if abs(span - round(span)) > 1e-6:
                raise ConfigError(
                    f"{where}: data.voxel_size[{i}]={d.voxel_size[i]} does not divide the "
                    f"lidar_range extent {d.lidar_range[i + 3] - d.lidar_range[i]}"
                )
        if d.merge_clouds != (self.model.mode == "early"):
            raise ConfigError(f"{where}: data.merge_clouds={str(d.merge_clouds).lower()} with model.mode={self.model.mode}: "
                              "early fusion is data.merge_clouds: true with model.mode: early, every other mode false")
        n = len(e.layer_nums)
        for k in ("layer_strides", "num_filters", "upsample_strides", "num_upsample_filters"):
            if len(getattr(e, k)) != n:
                raise ConfigError(f"{where}: model.encoder.{k} must have {n} entries like layer_nums")
        cum, first = 1, None
        for i in range(n):
            cum *= e.layer_strides[i]
            if cum % e.upsample_strides[i]:
                raise ConfigError(f"{where}: model.encoder.upsample_strides[{i}] must divide the cumulative stride {cum}")
            res = cum // e.upsample_strides[i]
            first = res if first is None else first
            if res != first:
                raise ConfigError(
                    f"{where}: model.encoder.upsample_strides must bring every block to the same "
                    f"resolution (block {i} lands at stride {res}, block 0 at {first})"
                )
        nx, ny, _ = self.grid_size
        shrink = e.shrink_stride if e.shrink_channels > 0 else 1
        if nx % cum or ny % cum or (nx // first) % shrink or (ny // first) % shrink:
            raise ConfigError(
                f"{where}: pillar grid {nx}x{ny} must be divisible by the backbone stride {cum} "
                f"and, at stride {first}, by the shrink stride {shrink}"
            )
        if not 0.0 <= self.model.som.m_min < 1.0:
            raise ConfigError(f"{where}: model.som.m_min must be in [0, 1)")
        if self.model.cdr.steps < 1:
            raise ConfigError(f"{where}: model.cdr.steps must be >= 1")
        if not 0.0 < self.model.cdr.alpha_bar_final < 1.0:
            raise ConfigError(f"{where}: model.cdr.alpha_bar_final must be in (0, 1)")
        if not 0.0 <= self.wild.message_loss <= 1.0:
            raise ConfigError(f"{where}: wild.message_loss must be a probability")
        if d.max_agents < 1:
            raise ConfigError(f"{where}: data.max_agents must be >= 1")
        if d.clip_length < 1:
            raise ConfigError(f"{where}: data.clip_length must be >= 1")
        self._check_band("post.evidence_z", self.post.evidence_z, where)
        if self.train.carry_memory and self.train.burn_in_frames > 0:
            raise ConfigError(f"{where}: train.carry_memory carries the memory from clip to clip, which replaces the "
                              f"burn-in; set train.burn_in_frames=0 (got {self.train.burn_in_frames})")
        if self.train.gt_within_memory and d.gt != "recent":
            raise ConfigError(f"{where}: train.gt_within_memory turns the occluded_recent vehicles a clip's memory has not "
                              f"seen into don't-care; it needs data.gt=recent, got data.gt={d.gt}")
        if self.loss.hidden_weight != 1.0 and d.gt != "recent":
            raise ConfigError(f"{where}: loss.hidden_weight weighs the occluded_recent targets, which only data.gt=recent "
                              f"trains on; got data.gt={d.gt} with loss.hidden_weight={self.loss.hidden_weight}")
        if self.post.evidence_memory and self.post.evidence_frames <= 0:
            raise ConfigError(f"{where}: post.evidence_memory clears the memory where the evidence gate finds nothing; "
                              f"it needs post.evidence_frames > 0, got {self.post.evidence_frames}")
        if self.post.confirm_score > 0 and (self.post.evidence_frames <= 0 or not self.model.head.current):
            raise ConfigError(f"{where}: post.confirm_score confirms the detections with a return behind them now (the "
                              f"evidence gate's last frame) by the current-frame heatmap; it needs post.evidence_frames > 0 "
                              f"(got {self.post.evidence_frames}) and model.head.current: true (got {self.model.head.current})")

    @staticmethod
    def _check_band(key: str, z: list, where: str) -> None:
        """A car-height band: [low, high] ego-frame metres with low < high (finite: _check_numbers)."""
        if len(z) != 2 or not float(z[0]) < float(z[1]):
            raise ConfigError(f"{where}: {key} must be [low, high] with low < high (ego-frame metres, "
                              f"the car-height band), got {z}")

    # (key, lowest, highest, lowest included): every numeric value is also checked to be finite
    _RANGES = (
        ("data.voxel_size", 0.0, None, False), ("data.max_points_per_pillar", 1, None, True),
        ("data.max_pillars", 1, None, True), ("data.comm_range", 0.0, None, False), ("data.max_agents", 1, None, True),
        ("data.clip_length", 1, None, True), ("data.clip_stride", 1, None, True), ("data.recent_frames", 1, None, True),
        ("train.burn_in_frames", 0, None, True), ("loss.hidden_weight", 0.0, None, True),
        ("wild.transmission_delay_ms", 0.0, None, True), ("wild.backbone_delay_ms", 0.0, None, True),
        ("wild.pose_noise_xy", 0.0, None, True), ("wild.pose_noise_yaw", 0.0, None, True),
        ("wild.message_loss", 0.0, 1.0, True),
        ("model.encoder.pfn_channels", 1, None, True), ("model.encoder.layer_nums", 0, None, True),
        ("model.encoder.layer_strides", 1, None, True), ("model.encoder.num_filters", 1, None, True),
        ("model.encoder.upsample_strides", 1, None, True), ("model.encoder.num_upsample_filters", 1, None, True),
        ("model.encoder.shrink_channels", 0, None, True), ("model.encoder.shrink_stride", 1, 2, True),
        ("model.som.kernel_size", 1, None, True), ("model.som.measured_dilation", 0, None, True),
        ("model.tce.hidden_channels", 1, None, True),
        ("model.tce.phi_layers", 1, None, True), ("model.tce.gru_layers", 1, None, True),
        ("model.tce.observed_prior", 0.0, None, True), ("model.tce.evidence_frames", 0, None, True),
        ("model.tce.evidence_reach", 0.0, None, True),
        ("model.cdr.hidden_channels", 1, None, True), ("model.cdr.body_layers", 1, None, True),
        ("model.cdr.unet_levels", 1, 5, True), ("model.cdr.time_embed_dim", 2, None, True),
        ("model.cdr.denoise_loss_weight", 0.0, None, True), ("model.head.channels", 1, None, True),
        ("model.head.min_overlap", 0.0, 1.0, False), ("model.head.min_radius", 0, None, True),
        ("model.head.top_k", 1, None, True),
        ("loss.heatmap_weight", 0.0, None, True), ("loss.offset_weight", 0.0, None, True), ("loss.z_weight", 0.0, None, True),
        ("loss.size_weight", 0.0, None, True), ("loss.rot_weight", 0.0, None, True),
        ("post.score_threshold", 0.0, 1.0, True), ("post.nms_iou", 0.0, 1.0, True), ("post.nms_pre", 1, None, True),
        ("post.max_detections", 1, None, True), ("post.max_box_size", 0.0, None, False),
        ("post.evidence_frames", 0, None, True), ("post.evidence_dilation", 0.0, None, True),
        ("post.confirm_score", 0.0, 1.0, True), ("post.confirm_radius", 0.0, None, False),
        ("train.lr", 0.0, None, False), ("train.weight_decay", 0.0, None, True), ("train.batch_size", 1, None, True),
        ("train.epochs", 1, None, True), ("train.max_steps", 0, None, True), ("train.warmup_steps", 0, None, True),
        ("train.grad_clip", 0.0, None, True), ("train.num_workers", 0, None, True),
        ("train.async_finetune_fraction", 0.0, 1.0, True), ("train.log_every", 1, None, True),
        ("train.ckpt_every", 1, None, True), ("train.eval_every", 0, None, True), ("train.val_max_frames", 0, None, True),
    )

    def _check_numbers(self, where: str) -> None:
        """Every number finite, and each of ``_RANGES`` (and of each method section's own
        ``RANGES``, models/registry.py) within its range; names the key."""
        def walk(obj, prefix):
            for f in dataclasses.fields(obj):
                v = getattr(obj, f.name)
                key = f"{prefix}{f.name}"
                if dataclasses.is_dataclass(v):
                    yield from walk(v, key + ".")
                else:
                    yield key, v

        values = dict(walk(self, ""))
        for key, v in values.items():
            for x in (v if isinstance(v, list) else [v]):
                if isinstance(x, float) and not math.isfinite(x):
                    raise ConfigError(f"{where}: key '{key}' must be a finite number, got {x}")
        ranges = list(self._RANGES)
        for key in SECTION_KEYS:
            sec = self.model.comm if key == "model.comm" else self.model.fusion
            ranges += [(f"{key}.{k}", *r) for k, r in type(sec).RANGES.items()]
        for key, lo, hi, lo_in in ranges:
            v = values[key]
            for i, x in enumerate(v if isinstance(v, list) else [v]):
                name = f"{key}[{i}]" if isinstance(v, list) else key
                bad_lo = lo is not None and (x < lo if lo_in else x <= lo)
                bad_hi = hi is not None and x > hi
                if bad_lo or bad_hi:
                    rng = f"{'[' if lo_in else '('}{lo}, {hi if hi is not None else 'inf'}{']' if hi is not None else ')'}"
                    raise ConfigError(f"{where}: key '{name}' = {x} is outside its range {rng}")
        for key in ("data.eval_range",):
            r = values[key]
            if len(r) == 6 and any(r[i + 3] <= r[i] for i in range(3)):
                raise ConfigError(f"{where}: key '{key}': max must exceed min on every axis, got {r}")


# ----------------------------------------------------------------------------------------------
# strict building
# ----------------------------------------------------------------------------------------------


_SCI = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _check_value(value: Any, tp: Any, key: str, where: str) -> Any:
    """Checks ``value`` against annotation ``tp``; returns the (possibly int->float) value."""
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: key '{key}' must be a mapping, got {type(value).__name__}")
        return _check_section(value, tp, key, where)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(f"{where}: key '{key}' must be one of {list(choices)}, got {value!r}")
        return value
    if origin is list:
        (item_tp,) = get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: key '{key}' must be a list, got {type(value).__name__}")
        return [_check_value(v, item_tp, f"{key}[{i}]", where) for i, v in enumerate(value)]
    if tp is float:
        if isinstance(value, str) and _SCI.match(value.strip()):
            value = float(value)  # YAML 1.1 reads "1e-3" (no dot) as a string
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: key '{key}' must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: key '{key}' must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: key '{key}' must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: key '{key}' must be a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: key '{key}': unsupported type {_type_name(tp)}")  # pragma: no cover


def _check_section(raw: dict, cls: type, prefix: str, where: str, own: str = "known") -> dict:
    """Checks one (possibly partial) mapping against dataclass ``cls``; unknown keys are errors."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)} - ({"type"} if hasattr(cls, "type_name") else set())
    out = {}
    for k, v in raw.items():
        full = f"{prefix}.{k}" if prefix else str(k)
        if k not in names:
            raise ConfigError(
                f"{where}: unknown key '{full}' ({own}: {', '.join(sorted(names)) or 'none'})"
            )
        if full in SECTION_KEYS:
            out[k] = _check_method_section(v, full, where)
        else:
            out[k] = _check_value(v, hints[k], full, where)
    return out


def merge_dicts(base: dict, over: dict) -> dict:
    """Recursive merge: keys of ``over`` replace those of ``base``; mappings merge, except a
    method section whose ``type`` changes: another module's section replaces the base's whole."""
    out = dict(base)
    for k, v in over.items():
        other_type = (isinstance(v, dict) and "type" in v and isinstance(out.get(k), dict)
                      and out[k].get("type") != v["type"])
        if isinstance(v, dict) and isinstance(out.get(k), dict) and not other_type:
            out[k] = merge_dicts(out[k], v)
        else:
            out[k] = v
    return out


def _instantiate(cls: type, raw: dict, prefix: str, where: str):
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        full = f"{prefix}.{f.name}" if prefix else f.name
        if full in SECTION_KEYS:
            default = f.default_factory().type_name
            v = _check_method_section(raw.get(f.name, {}), full, where, default)
            schema = _section_schema(full, v, where, default)
            kwargs[f.name] = schema(**{k: x for k, x in v.items() if k != "type"})
        elif f.name in raw:
            v = raw[f.name]
            kwargs[f.name] = _instantiate(hints[f.name], v, full, where) if dataclasses.is_dataclass(hints[f.name]) else v
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{where}: missing required key '{full}'")
    return cls(**kwargs)


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A path to a YAML file, or the name of a shipped config in the package's ``configs/`` (``demo``)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    cand = CONFIG_DIR / f"{name_or_path}.yaml"
    if cand.is_file():
        return cand
    raise ConfigError(f"config '{name_or_path}': no such file, and no shipped config of that name in {CONFIG_DIR}")


def _read_chain(path: Path, seen: tuple = ()) -> dict:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: 'base' chain loops back to itself")
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc}") from exc
    try:
        raw = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: a config must be a mapping at the top level")
    base = raw.pop("base", None)
    checked = _check_section(raw, Config, "", str(path))
    if base is None:
        return checked
    if not isinstance(base, str):
        raise ConfigError(f"{path}: key 'base' must be a file name")
    base_path = (path.parent / base) if not Path(base).is_absolute() else Path(base)
    if not base_path.suffix:
        base_path = base_path.with_suffix(".yaml")
    return merge_dicts(_read_chain(base_path, seen + (path,)), checked)


def parse_overrides(overrides: list[str]) -> dict:
    """``["train.lr=3e-4", "model.cdr.steps=3"]`` -> nested dict (values parsed as YAML)."""
    out: dict = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"command line: override '{item}' must look like key.sub=value")
        key, val = item.split("=", 1)
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = yaml.safe_load(val)
    return out


def load_config(path: str | Path, overrides: list[str] | None = None) -> Config:
    """Loads a config file (with its ``base`` chain) and command-line overrides, strictly."""
    p = resolve_config_path(path)
    raw = _read_chain(p)
    if overrides:
        raw = merge_dicts(raw, _check_section(parse_overrides(overrides), Config, "", "command line"))
    where = f"{p} + command line" if overrides else str(p)
    cfg = _instantiate(Config, raw, "", where)
    cfg.validate(where)
    return cfg


def upgrade_stored(raw: dict) -> dict:
    """A config stored by an earlier version (in a checkpoint or a run folder) in today's layout,
    one step per change of layout; a current config passes unchanged.

    - ``data.merge_clouds`` (the data layer's early-fusion flag) did not exist: it was implied by
      ``model.mode: early``.
    - ``model.comm`` was one bag of every method's keys with ``method`` naming the module, and
      ``model.fusion`` a name with its sizes in the shared ``model.fusion_args``: each becomes the
      module's own section (``type`` and the keys the module takes, their stored values)."""
    raw = dict(raw)
    data, model = dict(raw.get("data") or {}), dict(raw.get("model") or {})
    if "merge_clouds" not in data:
        data["merge_clouds"] = model.get("mode") == "early"
    comm = model.get("comm")
    if isinstance(comm, dict) and "method" in comm:
        schema = _section_schema("model.comm", {"type": comm["method"]}, "stored config")
        fields = {f.name for f in dataclasses.fields(schema)}
        model["comm"] = {"type": comm["method"]} | {k: v for k, v in comm.items() if k in fields and k != "type"}
    if isinstance(model.get("fusion"), str) or "fusion_args" in model:
        name, bag = model.get("fusion", "max"), model.pop("fusion_args", None) or {}
        schema = _section_schema("model.fusion", {"type": name}, "stored config")
        fields = {f.name for f in dataclasses.fields(schema)}
        model["fusion"] = {"type": name} | {k: v for k, v in bag.items() if k in fields and k != "type"}
    raw["data"], raw["model"] = data, model
    return raw


def config_from_dict(raw: dict, where: str = "config") -> Config:
    """Builds a Config from a resolved mapping (e.g. one stored in a checkpoint), strictly."""
    cfg = _instantiate(Config, _check_section(raw, Config, "", where), "", where)
    cfg.validate(where)
    return cfg


def config_to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def save_config(cfg: Config, path: str | Path) -> None:
    """Writes the resolved config (every key, no ``base``) as YAML."""
    Path(path).write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
