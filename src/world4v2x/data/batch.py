"""Samples -> the field's batch contract, and the two iteration orders as torch datasets.

Batch contract (named, typed): per-agent pillars stacked over the batch with ``record_len``;
pairwise transforms ``(B, L, L, 4, 4)`` from the transmitted (noisy, delayed) poses with
``T[b, i, j]`` mapping agent i's frame into agent j's; agent 0 of every sample is the ego.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from ..config import Config, WildConfig
from ..interfaces import CoopBatch, split_by_agent  # noqa: F401  (the contract, re-exported)
from ..geometry import pairwise_transforms, transform_points
from .dataset import PURPOSE_VOXEL, CoopDataset, Sample, draw_rng
from .voxelize import voxelize


@dataclass
class FrameInput:
    """One sample, voxelised (NumPy); what the collate consumes."""

    pillars: list  # per agent: (features (P, T, 4), coords (P, 2) (iy, ix), counts (P,))
    poses: np.ndarray  # (L, 6) transmitted poses, ego first
    ego_motion: np.ndarray  # (4, 4)
    delay: np.ndarray  # (L,)
    is_rsu: np.ndarray  # (L,)
    gt_boxes: np.ndarray  # (M, 7)
    gt_ids: np.ndarray  # (M,)
    scenario: str
    frame: int
    ego_id: int
    scenario_start: bool
    seed: int
    agent_ids: list
    gt_class: np.ndarray | None = None  # (M,) visibility class per GT box (data.gt = "all")
    speed: np.ndarray | None = None  # (L,) km/h
    points_sent: int = 0  # raw points the non-ego agents sent (early fusion)
    dc_boxes: np.ndarray | None = None  # (K, 7) don't-care boxes (data.gt = "recent")
    gt_age: np.ndarray | None = None  # (M,) frames since a member agent last hit the box (data.gt = "all" / "recent")


def voxelize_agents(points: list, cfg: Config, rng: np.random.Generator | None = None) -> list:
    """Per-agent (N, 4) clouds, each in its own frame -> per-agent pillars with the config's grid."""
    d = cfg.data
    return [voxelize(np.asarray(p, np.float32), d.lidar_range, d.voxel_size, d.max_points_per_pillar, d.max_pillars, rng)
            for p in points]


def ground_truth_arrays(sample: Sample) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A sample's ground truth as a FrameInput holds it: boxes (M, 7) float32, ids (M,) int64 and
    the visibility class (``data.gt: all`` / ``recent``) or None."""
    return sample.gt_boxes.astype(np.float32), sample.gt_ids.astype(np.int64), sample.gt_class


def dont_care_arrays(sample: Sample) -> np.ndarray | None:
    """A sample's don't-care boxes (K, 7) float32 (``data.gt: recent``) or None."""
    return None if sample.dc_boxes is None else sample.dc_boxes.astype(np.float32).reshape(-1, 7)


def prepare_frame(sample: Sample, cfg: Config, rng: np.random.Generator | None = None) -> FrameInput:
    """Voxelises every agent of a sample in its own frame; with ``data.merge_clouds`` (early
    fusion) the non-ego clouds are first moved into the ego frame with the transmitted poses and
    merged with the ego's, and the sample has one agent: the ego with the union cloud."""
    if cfg.data.merge_clouds:
        return _early_frame(sample, cfg, rng)
    gt, ids, cls = ground_truth_arrays(sample)
    return FrameInput(
        pillars=voxelize_agents([a.points for a in sample.agents], cfg, rng),
        poses=np.stack([a.pose for a in sample.agents]),
        ego_motion=sample.ego_motion,
        delay=np.array([a.delay for a in sample.agents], dtype=np.int64),
        is_rsu=np.array([a.is_rsu for a in sample.agents], dtype=bool),
        gt_boxes=gt,
        gt_ids=ids,
        scenario=sample.scenario,
        frame=sample.frame,
        ego_id=sample.ego_id,
        scenario_start=sample.scenario_start,
        seed=sample.seed,
        agent_ids=[a.agent_id for a in sample.agents],
        gt_class=cls,
        speed=np.array([a.speed for a in sample.agents], dtype=np.float32),
        dc_boxes=dont_care_arrays(sample),
        gt_age=sample.gt_age,
    )


def merge_in_ego_frame(points: list, poses: np.ndarray) -> tuple[np.ndarray, int]:
    """Early fusion: per-agent (N, 4) clouds in their own frames and (L, 6) transmitted poses (ego
    first) -> the union cloud in the ego frame and the number of points the others sent."""
    to_ego = pairwise_transforms(np.asarray(poses, np.float64))[:, 0]  # (L, 4, 4) agent j -> ego
    clouds = [np.asarray(points[0], np.float32)]
    clouds += [transform_points(np.asarray(p, np.float32), t) for p, t in zip(points[1:], to_ego[1:])]
    return np.concatenate(clouds), int(sum(len(c) for c in clouds[1:]))


def _early_frame(sample: Sample, cfg: Config, rng) -> FrameInput:
    poses = np.stack([a.pose for a in sample.agents])
    union, sent = merge_in_ego_frame([a.points for a in sample.agents], poses)
    ego = sample.agents[0]
    gt, ids, cls = ground_truth_arrays(sample)
    return FrameInput(
        pillars=voxelize_agents([union], cfg, rng), poses=poses[:1], ego_motion=sample.ego_motion,
        delay=np.zeros(1, np.int64), is_rsu=np.array([ego.is_rsu]), gt_boxes=gt,
        gt_ids=ids, scenario=sample.scenario, frame=sample.frame, ego_id=sample.ego_id,
        scenario_start=sample.scenario_start, seed=sample.seed, agent_ids=[ego.agent_id], gt_class=cls,
        speed=np.array([ego.speed], np.float32), points_sent=sent, dc_boxes=dont_care_arrays(sample),
        gt_age=sample.gt_age,
    )


def collate(frames: list[FrameInput]) -> CoopBatch:
    """FrameInputs of one time step -> CoopBatch."""
    b = len(frames)
    lmax = max(len(f.pillars) for f in frames)
    gmax = max(1, max(len(f.gt_boxes) for f in frames))
    feats, coords, counts = [], [], []
    row = 0
    for f in frames:
        for fe, co, cn in f.pillars:
            feats.append(fe)
            coords.append(np.concatenate([np.full((len(co), 1), row, np.int64), co], axis=1))
            counts.append(cn)
            row += 1
    pair = np.tile(np.eye(4), (b, lmax, lmax, 1, 1))
    mask = np.zeros((b, lmax), bool)
    delay = np.zeros((b, lmax), np.int64)
    rsu = np.zeros((b, lmax), bool)
    speed = np.zeros((b, lmax), np.float32)
    gt = np.zeros((b, gmax, 7), np.float32)
    gmask = np.zeros((b, gmax), bool)
    gids = np.full((b, gmax), -1, np.int64)
    with_age = all(f.gt_age is not None for f in frames)
    age = np.full((b, gmax), -1, np.int64)
    with_dc = any(f.dc_boxes is not None for f in frames)
    dmax = max([1] + [len(f.dc_boxes) for f in frames if f.dc_boxes is not None])
    dc = np.zeros((b, dmax, 7), np.float32)
    dmask = np.zeros((b, dmax), bool)
    for i, f in enumerate(frames):
        n = len(f.pillars)
        pair[i, :n, :n] = pairwise_transforms(f.poses)
        mask[i, :n] = True
        delay[i, :n] = f.delay
        rsu[i, :n] = f.is_rsu
        if f.speed is not None:
            speed[i, :n] = f.speed
        m = len(f.gt_boxes)
        gt[i, :m], gmask[i, :m], gids[i, :m] = f.gt_boxes, True, f.gt_ids
        if with_age:
            age[i, :m] = f.gt_age
        if f.dc_boxes is not None:
            dc[i, :len(f.dc_boxes)], dmask[i, :len(f.dc_boxes)] = f.dc_boxes, True
    t = torch.from_numpy
    return CoopBatch(
        pillars=t(np.concatenate(feats)) if feats else torch.zeros(0, 1, 4),
        pillar_coords=t(np.concatenate(coords)),
        pillar_counts=t(np.concatenate(counts)),
        record_len=torch.tensor([len(f.pillars) for f in frames], dtype=torch.long),
        pairwise_t=t(pair.astype(np.float32)),
        ego_motion=t(np.stack([f.ego_motion for f in frames]).astype(np.float32)),
        agent_mask=t(mask),
        delay=t(delay),
        is_rsu=t(rsu),
        gt_boxes=t(gt),
        gt_mask=t(gmask),
        gt_ids=t(gids),
        scenario_start=torch.tensor([f.scenario_start for f in frames]),
        seeds=torch.tensor([f.seed for f in frames], dtype=torch.long),
        scenario=[f.scenario for f in frames],
        frame=[f.frame for f in frames],
        ego_id=[f.ego_id for f in frames],
        speed=t(speed),
        agent_ids=[list(f.agent_ids) for f in frames],
        points_sent=torch.tensor([f.points_sent for f in frames], dtype=torch.long),
        dc_boxes=t(dc) if with_dc else None,
        dc_mask=t(dmask) if with_dc else None,
        gt_age=t(age) if with_age else None,
    )


def collate_clips(clips: list[list[FrameInput]]) -> list[CoopBatch]:
    """A batch of clips (each L frames, one ego) -> L CoopBatches, one per time step."""
    length = len(clips[0])
    return [collate([c[k] for c in clips]) for k in range(length)]


def beyond_memory_dont_care(sample: Sample, frames: int) -> Sample:
    """``train.gt_within_memory``: the ground-truth vehicles last hit by a member agent more than
    ``frames`` frames ago (before the first frame the model's memory took in) become don't-care
    boxes; the sample is changed in place and returned. Needs ``data.gt: recent`` (``gt_age``)."""
    if sample.gt_age is None or sample.dc_boxes is None:
        raise ValueError(f"{sample.scenario} frame {sample.frame}: train.gt_within_memory needs data.gt=recent "
                         "(the occlusion age of every ground-truth box)")
    late = sample.gt_age > frames
    if late.any():
        sample.dc_boxes = np.concatenate([sample.dc_boxes.reshape(-1, 7), sample.gt_boxes[late].reshape(-1, 7)])
        keep = ~late
        sample.gt_boxes, sample.gt_ids = sample.gt_boxes[keep], sample.gt_ids[keep]
        sample.gt_class, sample.gt_age = sample.gt_class[keep], sample.gt_age[keep]
    return sample


class ClipDataset(torch.utils.data.Dataset):
    """Training clips of L consecutive frames of one scenario with one random CAV ego, each
    preceded by ``burn_in`` frames (B + L frames per item)."""

    def __init__(self, base: CoopDataset, cfg: Config, wild: WildConfig | None = None, burn_in: int = 0,
                 memory: bool = True):
        self.base = base
        self.cfg = cfg
        self.wild = wild or base.wild
        # the caller that knows the model decides (``engine.train.burn_in_frames``: 0 without a
        # memory), so a frame-wise model is never handed burn-in frames to train on as clip frames
        self.burn_in = int(burn_in)
        # whether the model carries anything from frame to frame (``train.gt_within_memory``: what
        # a frame-wise model can know of is the current frame alone)
        self.memory = bool(memory)
        self.items = base.clips(cfg.data.clip_length, cfg.data.clip_stride)
        self.epoch = 0
        if not self.items:
            raise ValueError(
                f"{base}: no scenario has {cfg.data.clip_length} frames for a training clip"
            )

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> list[FrameInput]:
        scn, start = self.items[i]
        g = np.random.default_rng([self.cfg.train.seed, self.epoch, i])
        ego = int(g.choice(scn.cavs))
        burn = self.burn_in
        out = []
        # B burn-in frames, then the clip's L: frames before the scenario start are frame 0 again,
        # each a scenario start (so the memory entering frame 0 is empty, as in the test stream)
        first = max(start - burn, 0)  # the first frame the clip's memory takes in
        for k in range(start - burn, start + self.cfg.data.clip_length):
            t = max(k, 0)
            s = self.base.sample(scn, t, ego, self.wild)
            # without a burn-in the memory starts empty at every clip; with one, only at frame 0
            s.scenario_start = (t == 0) if burn else (t == start)
            if self.cfg.train.gt_within_memory:
                s = beyond_memory_dont_care(s, t - first if self.memory else 0)
            out.append(prepare_frame(s, self.cfg, g))
        return out


class LaneClipDataset(torch.utils.data.Dataset):
    """Training clips for ``train.carry_memory``: ``lanes`` streams, each walking through its
    scenarios clip after clip (L consecutive frames, the next clip starting where the last one
    ended) with one random CAV ego per scenario visit, every lane in its own order of the
    scenarios, pass after pass. Item ``step * lanes + lane`` is the lane's clip at that step; its
    first frame is a scenario start only at frame 0 (the memory carried into it is the lane's)."""

    def __init__(self, base: CoopDataset, cfg: Config, wild: WildConfig | None = None, lanes: int = 1, steps: int = 1):
        self.base = base
        self.cfg = cfg
        self.wild = wild or base.wild
        self.lanes = int(lanes)
        length = cfg.data.clip_length
        scns = [s for s in base.scenarios if len(s) >= length]
        if not scns:
            raise ValueError(f"{base}: no scenario has {length} frames for a training clip")
        self.plan: list[list[tuple]] = []  # per lane, per step: (scenario, first frame, ego)
        for lane in range(self.lanes):
            seq, visit = [], 0
            while len(seq) < steps:
                g = np.random.default_rng([cfg.train.seed, lane, visit, 1729])
                for i in g.permutation(len(scns)).tolist():
                    ego = int(g.choice(scns[i].cavs))
                    seq.extend((scns[i], start, ego) for start in range(0, len(scns[i]) - length + 1, length))
                visit += 1
            self.plan.append(seq[:steps])

    def set_epoch(self, epoch: int) -> None:
        """The plan is one sequence over the whole training: nothing changes per epoch."""

    def __len__(self) -> int:
        return self.lanes * len(self.plan[0])

    def __getitem__(self, i: int) -> list[FrameInput]:
        step, lane = divmod(int(i), self.lanes)
        scn, start, ego = self.plan[lane][step]
        g = np.random.default_rng([self.cfg.train.seed, lane, step])
        out = []
        for t in range(start, start + self.cfg.data.clip_length):
            s = self.base.sample(scn, t, ego, self.wild)
            s.scenario_start = t == 0
            out.append(prepare_frame(s, self.cfg, g))
        return out


class StreamDataset(torch.utils.data.Dataset):
    """Every frame of a split in streaming order with the fixed ego (the evaluation order)."""

    def __init__(self, base: CoopDataset, cfg: Config, wild: WildConfig | None = None, max_frames: int = 0,
                 scenario: str | list[str] | None = None):
        self.base = base
        self.cfg = cfg
        self.wild = wild or base.wild
        keep = None if scenario is None else {scenario} if isinstance(scenario, str) else set(scenario)
        self.items = [it for it in base.stream() if keep is None or it[0].name in keep]
        if max_frames and len(self.items) > max_frames:
            # the first max_frames frames in streaming order (the last scenario may be cut short)
            self.items = self.items[:max_frames]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> FrameInput:
        scn, t, ego = self.items[i]
        s = self.base.sample(scn, t, ego, self.wild)
        rng = draw_rng(self.wild.seed, scn.name, t, ego, PURPOSE_VOXEL)
        return prepare_frame(s, self.cfg, rng)


@contextmanager
def loader_iter(loader: torch.utils.data.DataLoader):
    """``with loader_iter(loader) as it: for x in it: ...``: the loader's iterator, whose worker
    processes are stopped as the block ends, whatever ends it.

    A worker's error is re-raised in a frame that holds the iterator in a reference cycle, so a
    plain ``for x in loader`` leaves the workers running after the error until the cyclic
    garbage collector frees the iterator; shut down from there, each worker misses its stop
    signal and is joined for torch's 5 s timeout before it is killed (a stall at some later,
    unrelated line of an API caller's program). Stopped here, they exit at once."""
    it = iter(loader)
    try:
        yield it
    finally:
        stop = getattr(it, "_shutdown_workers", None)  # only the multiprocessing iterator has workers
        if stop is not None:
            stop()
