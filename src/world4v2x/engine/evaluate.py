"""Streaming inference over a split and the project's results file."""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np
import torch

from ..config import Config, WildConfig
from ..data import CoopDataset, StreamDataset, collate, ground_truth_arrays
from ..eval import evaluate, frame_bytes, postprocess, summarize_comm, temporal_stability
from ..models.heads import decode_boxes

log = logging.getLogger(__name__)


def boxes_from_output(out, model, cfg: Config) -> list[tuple[np.ndarray, np.ndarray]]:
    """ModelOutput -> per sample post-processed (boxes, scores) in the ego frame (NumPy)."""
    p = cfg.post
    res = []
    raw = out.boxes if out.boxes is not None else decode_boxes(out.maps, model.grid, cfg.model.head.top_k)
    for boxes, scores in raw:
        b, s = postprocess(
            boxes.detach().cpu().double().numpy(), scores.detach().cpu().double().numpy(),
            score_threshold=p.score_threshold, nms_iou=p.nms_iou, nms_pre=p.nms_pre,
            max_detections=p.max_detections, max_box_size=p.max_box_size, eval_range=cfg.data.eval_range,
        )
        res.append((b, s))
    return res


def _identity(x):
    return x


@torch.no_grad()
def run_stream(model, cfg: Config, split: str = "test", wild: WildConfig | None = None, root=None,
               max_frames: int = 0, progress: bool = True, keep_outputs=None, num_workers: int | None = None) -> dict:
    """Streams every scenario of ``split`` in frame order (fixed ego, memory carried and reset at
    scenario boundaries). Returns frames (for AP / stability), bytes and latencies per frame.

    ``keep_outputs``: optional callable(frame_input, model_output, boxes, scores) for figures.
    """
    from tqdm import tqdm

    net = model.module if hasattr(model, "module") else model
    net.eval()
    net.reset()
    wild = wild or cfg.wild
    num_workers = cfg.train.num_workers if num_workers is None else num_workers
    base = CoopDataset(cfg.data, wild, split, root=root)
    base.prime_for_workers(num_workers)
    ds = StreamDataset(base, cfg, wild, max_frames=max_frames)
    dev = next(net.parameters()).device
    loader = torch.utils.data.DataLoader(ds, batch_size=None, shuffle=False, num_workers=num_workers,
                                         collate_fn=_identity, generator=torch.Generator().manual_seed(0))
    frames, nbytes, lat = [], [], []
    for fin in tqdm(loader, total=len(ds), desc=f"eval {split}/{wild.setting}", disable=not progress, leave=False):
        batch = collate([fin]).to(dev)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t0 = time.perf_counter()
        out = net.step(batch)
        (boxes, scores), = boxes_from_output(out, net, cfg)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        lat.append(1000.0 * (time.perf_counter() - t0))
        nbytes.append(frame_bytes(out.messages[0]))
        frames.append({"pred_boxes": boxes, "pred_scores": scores, **_gt_record(fin.gt_boxes, fin.gt_ids, fin.gt_class),
                       "scenario": fin.scenario, "frame": fin.frame})
        if keep_outputs is not None:
            keep_outputs(fin, out, boxes, scores)
    return {"frames": frames, "bytes": nbytes, "latency_ms": lat, "dataset": str(base.root), "stats": dict(base.stats)}


def _gt_record(boxes, ids, cls) -> dict:
    return {"gt_boxes": boxes.astype(np.float64), "gt_ids": ids, "gt_class": cls}


def _root(cfg: Config, root) -> str:
    return str(Path(root if root is not None else cfg.data.root).resolve())


class StreamCache:
    """Streamed runs kept for reuse within one job (the main job streams the same setting for its
    table, its visibility figure, the sweeps' default points and the bandwidth curves' own levels).

    A run is a function of the weights, the configuration, the split, the wild setting, the data
    root and the device: the model is reset at the start, the loader is deterministic and every
    draw is seeded per frame (tested on a CPU: a run repeated in a fresh model, or cut to its first
    frames, gives the same boxes bit for bit). So a request whose key equals a kept run's is served by that
    run, or by its first ``max_frames`` frames, instead of being streamed again. ``source`` names
    the checkpoint the model was loaded from; the caller keeps one model per source.
    """

    def __init__(self):
        self._runs: list[tuple[tuple, Config, WildConfig, dict, bool]] = []
        self.hits = 0

    @staticmethod
    def _key(source, model, split: str, root: str) -> tuple:
        net = model.module if hasattr(model, "module") else model
        return str(Path(str(source)).resolve()), split, root, str(next(net.parameters()).device)

    def get(self, source, model, cfg: Config, split: str, wild: WildConfig, root=None, max_frames: int = 0) -> dict | None:
        key = self._key(source, model, split, _root(cfg, root))
        for k, c, w, run, complete in self._runs:
            if k != key or c != cfg or w != wild:
                continue
            n = len(run["frames"])
            if complete or (max_frames and n >= max_frames):  # the whole stream, or enough of it
                self.hits += 1
                return prefix_run(run, max_frames) if max_frames and n > max_frames else run
        return None

    def put(self, source, model, cfg: Config, split: str, wild: WildConfig, run: dict, root=None, max_frames: int = 0) -> None:
        complete = not max_frames or len(run["frames"]) < max_frames
        self._runs.append((self._key(source, model, split, _root(cfg, root)), cfg, wild, run, complete))


def prefix_run(run: dict, n: int) -> dict:
    """The first ``n`` frames of a run: what ``run_stream(..., max_frames=n)`` streams. The loader
    counters cover the whole run, so they are left out."""
    return {**run, "frames": run["frames"][:n], "bytes": run["bytes"][:n], "latency_ms": run["latency_ms"][:n],
            "stats": {"note": f"the first {n} frames of a kept run of {len(run['frames'])}: loader counters not split"}}


def cached_stream(cache: StreamCache | None, source, model, cfg: Config, split: str, wild: WildConfig, root=None,
                  max_frames: int = 0, progress: bool = True) -> dict:
    """A kept run of ``cache`` with this key, else ``run_stream`` (not kept: the caller puts what
    it will ask for again)."""
    if cache is not None and (run := cache.get(source, model, cfg, split, wild, root, max_frames)) is not None:
        return run
    return run_stream(model, cfg, split, wild, root=root, max_frames=max_frames, progress=progress)


def relabel(run: dict, cfg: Config, wild: WildConfig, split: str, root=None) -> dict:
    """The run's detections against the ground truth ``cfg.data`` defines (e.g. ``data.gt: all``):
    the model never sees the ground truth, so only the labels change. Each frame's ground truth
    is built by the loader's own ``sample`` (the clouds are read, not voxelised); the run's frames
    must be the stream's first frames, in its order (checked)."""
    base = CoopDataset(cfg.data, wild, split, root=root)
    items = list(base.stream())
    if len(run["frames"]) > len(items):
        raise ValueError(f"relabel: a run of {len(run['frames'])} frames, {base.root}/{split} streams {len(items)}")
    frames = []
    for rec, (scn, t, ego) in zip(run["frames"], items):
        if (rec["scenario"], rec["frame"]) != (scn.name, t):
            raise ValueError(f"relabel: the run's frame {rec['scenario']}/{rec['frame']} is not the stream's "
                             f"{scn.name}/{t} ({base.root}/{split})")
        frames.append({**rec, **_gt_record(*ground_truth_arrays(base.sample(scn, t, ego, wild)))})
    return {**run, "frames": frames}


def results_dict(run: dict, cfg: Config, wild: WildConfig, split: str, model_desc: dict) -> dict:
    """The content of results.json: AP (both orders), stability, communication, latency, context."""
    res = evaluate(run["frames"], per_scenario=True)
    if cfg.data.gt == "all":
        from ..eval import ap_by_distance, recall_by_visibility

        res["recall_by_visibility"] = recall_by_visibility(run["frames"])
        res["ap_by_distance"] = ap_by_distance(run["frames"])
    lat = np.asarray(run["latency_ms"]) if run["latency_ms"] else np.zeros(1)
    return {
        **res,
        "stability": temporal_stability(run["frames"]),
        "communication": summarize_comm(run["bytes"]),
        "latency_ms_per_frame": {"median": float(np.median(lat)), "mean": float(lat.mean()), "frames": len(run["latency_ms"])},
        "dataset": run["dataset"],
        "split": split,
        "frames": len(run["frames"]),
        "setting": dataclasses.asdict(wild) | {"delay_frames": wild.delay_frames},
        "eval_range": list(cfg.data.eval_range),
        "ground_truth": cfg.data.gt,
        "protocol": {"name": cfg.data.protocol, "max_agents": cfg.data.max_agents, "comm_range_m": cfg.data.comm_range,
                     "test_ego": ("first agent of OpenCOOD's string order of the folder names" if cfg.data.protocol == "opencood"
                                  else "smallest CAV id")},
        "ap_orders": {"local": "per-frame lists concatenated in frame order (OpenCOOD default, OPV2V paper)",
                      "global": "all detections of the split sorted by score (standard)"},
        "model": model_desc,
        "loader_stats": run["stats"],
    }


def wild_for(cfg: Config, setting: str) -> WildConfig:
    """The config's wild block with the setting switched (sync: no delay, exact poses)."""
    return dataclasses.replace(cfg.wild, setting=setting)


def describe_model(model, cfg: Config, source: str) -> dict:
    net = model.module if hasattr(model, "module") else model
    return {"name": cfg.name, "method": cfg.model.method, "mode": cfg.model.mode, "fusion": cfg.model.fusion,
            "comm": cfg.model.comm.method,
            "som": cfg.model.som.enabled, "tce": cfg.model.tce.enabled, "cdr": cfg.model.cdr.enabled,
            "cdr_steps": cfg.model.cdr.steps, "bev_cell_m": [float(c) for c in cfg.bev_cell], "params": int(sum(p.numel() for p in net.parameters())), "source": str(source)}


def write_json(obj, path) -> None:
    import json
    import os

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(obj, indent=2, default=float))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # the previous file at ``path`` stays as it was
        raise
