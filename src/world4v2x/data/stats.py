"""``world4v2x stats``: what a dataset holds, per split: ground truth per frame (the field's
protocol), the vehicles within the ego's evaluation range by visibility class (the classes of
``--gt all``; CAVs counted apart), the occluded_recent ones by frames out of sight, LiDAR points
per GT box and agents per frame. Read in the sync setting with the test ego of each scenario (the
evaluation stream)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..config import Config
from ..geometry import points_in_boxes, relative_transform, transform_points
from .dataset import AGE_BINS, GT_CLASSES, SPLITS, WORLD_STATE_FILE, CoopDataset, age_bin_index, age_bin_label, index_split


def _summary(values) -> dict:
    v = np.asarray(values, np.float64)
    if not len(v):
        return {"mean": None, "median": None, "min": None, "max": None}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "min": float(v.min()), "max": float(v.max())}


def split_stats(cfg: Config, split: str) -> dict:
    """One split's figures (see the module docstring); the visibility classes where every
    scenario has a world state, else None for them."""
    sync = dataclasses.replace(cfg.wild, setting="sync")
    scenarios = index_split(cfg.data.root, split)
    has_world = all((s.path / WORLD_STATE_FILE).is_file() for s in scenarios)
    std = CoopDataset(dataclasses.replace(cfg.data, gt="visible"), sync, split)
    every = CoopDataset(dataclasses.replace(cfg.data, gt="all"), sync, split) if has_world else None
    gt_per_frame, agents, points = [], [], []
    classes = dict.fromkeys(GT_CLASSES, 0)
    ages = {age_bin_label(a, b): 0 for a, b in AGE_BINS}
    for scn, t, ego in std.stream():
        s = std.sample(scn, t, ego, sync)
        gt_per_frame.append(len(s.gt_boxes))
        agents.append(len(s.agents))
        if len(s.gt_boxes):
            ego_pose = s.agents[0].pose
            clouds = [transform_points(a.points, relative_transform(a.pose, ego_pose)) for a in s.agents if len(a.points)]
            if clouds:
                points.extend(points_in_boxes(np.concatenate(clouds), s.gt_boxes).tolist())
        if every is not None:
            e = every.sample(scn, t, ego, sync)
            for c in e.gt_class.tolist():
                classes[GT_CLASSES[c]] += 1
            occ = e.gt_age[e.gt_class == GT_CLASSES.index("occluded_recent")]
            for j in age_bin_index(occ).tolist():
                ages[age_bin_label(*AGE_BINS[j])] += 1
    out = {"scenarios": len(scenarios), "frames": len(gt_per_frame), "gt_per_frame": _summary(gt_per_frame),
           "gt_boxes": int(sum(gt_per_frame)), "points_per_gt_box": _summary(points), "agents_per_frame": _summary(agents),
           "world_state": has_world, "recent_frames": cfg.data.recent_frames}
    if has_world:
        in_range = sum(classes[c] for c in GT_CLASSES if c != "cav")
        out.update({"vehicles_in_range": in_range, **{c: classes[c] for c in GT_CLASSES if c != "cav"},
                    "cavs_in_range": classes["cav"], "occluded_recent_by_age": ages,
                    "occluded_recent_fraction": classes["occluded_recent"] / in_range if in_range else None})
    else:
        out.update({"vehicles_in_range": None, "visible": None, "occluded_recent": None, "unseen": None})
    return out


def longest_disappearance(cfg: Config, split: str = "test") -> dict | None:
    """Where a vehicle disappears behind an occluder for longest: over the split's evaluation
    streams (test ego, sync), the longest run of consecutive frames in which a vehicle stays in
    range but no member agent hits it (``occluded_recent`` or ``unseen``), right after a frame in
    which one did; a run after which the vehicle is visible again (it came back out) is preferred
    to one that ends otherwise (it left the range or the scenario ended). ``{"scenario", "vehicle",
    "first_frame", "frames", "seen_again"}``, or None without a world state."""
    sync = dataclasses.replace(cfg.wild, setting="sync")
    scenarios = index_split(cfg.data.root, split)
    if not scenarios or not all((s.path / WORLD_STATE_FILE).is_file() for s in scenarios):
        return None
    ds = CoopDataset(dataclasses.replace(cfg.data, gt="all"), sync, split)
    visible, hidden = GT_CLASSES.index("visible"), (GT_CLASSES.index("occluded_recent"), GT_CLASSES.index("unseen"))
    best = None
    for scn in ds.scenarios:
        ego = ds.test_ego(scn)
        runs: dict = {}  # vehicle -> (first hidden frame, frames hidden so far) of its open run
        last: dict = {}  # vehicle -> its class in the previous frame
        for t in range(len(scn) + 1):
            ids, cls, _ = ds.visibility(scn, t, ego, sync) if t < len(scn) else (np.zeros(0, np.int64),) * 3
            now = dict(zip(ids.tolist(), cls.tolist()))
            for v in list(runs):  # runs that end here: the vehicle is seen again, or leaves range / the scenario
                if now.get(v) not in hidden:
                    first, n = runs.pop(v)
                    again = now.get(v) == visible
                    if best is None or (again, n) > (best["seen_again"], best["frames"]):
                        best = {"scenario": scn.name, "vehicle": int(v), "first_frame": first, "frames": n,
                                "seen_again": again}
            for v, c in now.items():
                if c in hidden:
                    if v in runs:
                        runs[v] = (runs[v][0], runs[v][1] + 1)
                    elif last.get(v) == visible:
                        runs[v] = (t, 1)
            last = now
    return best


def preset_config(root) -> str:
    """The config matching the simulator preset that wrote ``root`` (its scenarios'
    ``data_protocol.yaml``: ``simulator.preset``) where one is shipped under that name, else
    ``demo``: the ranges, agent rule and ``data.recent_frames`` the data was built for."""
    import yaml

    from ..config import CONFIG_DIR

    protos = [p for split in SPLITS for p in sorted((Path(root) / split).glob("*/data_protocol.yaml"))]
    try:
        name = ((yaml.safe_load(protos[0].read_text()) or {}).get("simulator") or {}).get("preset")
    except (IndexError, OSError, yaml.YAMLError, AttributeError):
        name = None
    return name if isinstance(name, str) and name and (CONFIG_DIR / f"{name}.yaml").is_file() else "demo"


def dataset_stats(cfg: Config, splits=None) -> dict:
    """Every split present under ``cfg.data.root`` (or those named) -> {split: split_stats}."""
    root = Path(cfg.data.root)
    names = splits or [s for s in SPLITS if (root / s).is_dir()]
    return {s: split_stats(cfg, s) for s in names}


def stats_table(stats: dict) -> str:
    lines = ["| split | scenarios | frames | GT / frame | vehicles in range | visible | occluded_recent | unseen | "
             "occluded_recent % | points / GT box (median) | agents / frame |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for split, s in stats.items():
        f = lambda v: "-" if v is None else (f"{v:.1f}" if isinstance(v, float) else str(v))  # noqa: E731
        frac = s.get("occluded_recent_fraction")
        lines.append(f"| {split} | {s['scenarios']} | {s['frames']} | {f(s['gt_per_frame']['mean'])} | "
                     f"{f(s['vehicles_in_range'])} | {f(s['visible'])} | {f(s['occluded_recent'])} | {f(s['unseen'])} | "
                     f"{'-' if frac is None else f'{100 * frac:.1f}'} | {f(s['points_per_gt_box']['median'])} | "
                     f"{f(s['agents_per_frame']['mean'])} |")
    aged = {split: s["occluded_recent_by_age"] for split, s in stats.items() if s.get("occluded_recent_by_age")}
    if aged:
        bins = list(next(iter(aged.values())))
        lines += ["", "occluded_recent by the frames since a member agent last hit the vehicle (10 Hz):", "",
                  "| split | " + " | ".join(f"{b} frames" for b in bins) + " |", "|---|" + "---|" * len(bins)]
        lines += [f"| {split} | " + " | ".join(str(a[b]) for b in bins) + " |" for split, a in aged.items()]
    return "\n".join(lines) + "\n"
