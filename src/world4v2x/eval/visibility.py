"""What a world model is for: recall by visibility class, recall of the occluded_recent vehicles
by how long they have been out of sight (``gt_age``), and AP by distance from the ego.

Needs frames evaluated with ``data.gt: all`` (every vehicle in range, CAVs included) or
``recent`` (the unseen ones don't-care, so their class has no objects), each frame
carrying ``gt_class`` (indices into ``GT_CLASSES``). The matcher is the AP matcher itself (greedy
in score order per frame), so a class's recall is exactly the share of its boxes that the
detections behind the AP figure match.
"""

from __future__ import annotations

import numpy as np

from ..data.dataset import AGE_BINS, GT_CLASSES, age_bin_index, age_bin_label
from .ap import check_frames, evaluate, match_frame

DISTANCE_BINS = ((0.0, 30.0), (30.0, 50.0), (50.0, float("inf")))


def age_bin_names(bins=AGE_BINS) -> list[str]:
    """The recall rows of the occlusion-age bins: ``occluded_recent 1-2 frames``, ..., ``11+``."""
    return [f"occluded_recent {age_bin_label(a, b)} frames" for a, b in bins]


def _has_age(frames) -> bool:
    return bool(frames) and all(f.get("gt_age") is not None for f in frames)


def recall_classes(frames, bins=AGE_BINS) -> list[str]:
    """The rows ``recall_counts`` counts: the visibility classes, then the occlusion-age bins
    where every frame carries ``gt_age`` (evaluations of data.gt = all / recent)."""
    return list(GT_CLASSES) + (age_bin_names(bins) if _has_age(frames) else [])


def _age_rows(age: np.ndarray, bins) -> np.ndarray:
    """(M,) frames since the last hit -> (M,) row index among the age bins (after the classes), -1 outside them."""
    idx = age_bin_index(age, bins)
    return np.where(idx >= 0, len(GT_CLASSES) + idx, -1)


def recall_by_visibility(frames, thresholds=(0.5, 0.7)) -> dict:
    """{class: {"objects": n, "recall@0.5": r, "recall@0.7": r}} over the split."""
    per = recall_counts(frames, thresholds)
    thr = tuple(float(t) for t in thresholds)
    total = np.sum([p["objects"] for p in per.values()], axis=0, dtype=np.int64)
    hit = np.sum([p["hits"] for p in per.values()], axis=0, dtype=np.int64)
    out = {}
    for c, name in enumerate(GT_CLASSES):
        row = {"objects": int(total[c])}
        for k, t in enumerate(thr):
            row[f"recall@{t:g}"] = float(hit[k, c] / total[c]) if total[c] else None
        out[name] = row
    return out


def recall_counts(frames, thresholds=(0.5, 0.7), bins=AGE_BINS) -> dict:
    """Per scenario ``{"objects": [n per row], "hits": [[matched per row] per threshold]}``, rows
    in ``recall_classes`` order (the visibility classes, then the occlusion-age bins of the
    occluded_recent boxes where the frames carry ``gt_age``): what ``recall_by_visibility`` and
    ``recall_by_age`` sum, and what ``compare`` resamples for the recall intervals."""
    data = check_frames(frames)
    thr = tuple(float(t) for t in thresholds)
    n_rows = len(recall_classes(frames, bins))
    per: dict = {}
    for f, (pb, ps, gt) in zip(frames, data):
        where = f"frame {f.get('scenario')}/{f.get('frame')}"
        cls = f.get("gt_class")
        if cls is None:
            raise ValueError(f"{where}: no 'gt_class' (evaluate with data.gt=all or recent)")
        cls = np.asarray(cls, dtype=np.int64)
        if len(cls) != len(gt):
            raise ValueError(f"{where}: {len(cls)} classes for {len(gt)} GT boxes")
        rows = [cls]
        if n_rows > len(GT_CLASSES):
            age = np.asarray(f["gt_age"], dtype=np.int64)
            if len(age) != len(gt):
                raise ValueError(f"{where}: {len(age)} occlusion ages ('gt_age') for {len(gt)} GT boxes")
            age = np.where(cls == GT_CLASSES.index("occluded_recent"), age, -1)
            rows.append(_age_rows(age, bins))
        rec = per.setdefault(str(f.get("scenario", "")), {"objects": np.zeros(n_rows, np.int64),
                                                          "hits": np.zeros((len(thr), n_rows), np.int64)})
        _, _, gt_of = match_frame(pb, ps, gt, thr, return_gt=True)
        for r in rows:
            rec["objects"] += np.bincount(r[r >= 0], minlength=n_rows)
            for k in range(len(thr)):
                matched = r[gt_of[k][gt_of[k] >= 0]]
                rec["hits"][k] += np.bincount(matched[matched >= 0], minlength=n_rows)
    return {n: {"objects": r["objects"].tolist(), "hits": r["hits"].tolist()} for n, r in per.items()}


def recall_by_age(frames, thresholds=(0.5, 0.7), bins=AGE_BINS) -> dict | None:
    """How long the occluded_recent vehicles are still found: ``{"1-2": {"frames": [1, 2],
    "objects": n, "recall@0.5": r, "recall@0.7": r}, ...}`` by frames since a member agent last
    hit the box; None where the frames carry no ``gt_age`` (older saved predictions)."""
    if not _has_age(frames):
        return None
    per = recall_counts(frames, thresholds, bins)
    thr = tuple(float(t) for t in thresholds)
    total = np.sum([p["objects"] for p in per.values()], axis=0, dtype=np.int64)
    hit = np.sum([p["hits"] for p in per.values()], axis=0, dtype=np.int64)
    out = {}
    for j, (a, b) in enumerate(bins):
        c = len(GT_CLASSES) + j
        row = {"frames": [a, b], "objects": int(total[c])}
        for k, t in enumerate(thr):
            row[f"recall@{t:g}"] = float(hit[k, c] / total[c]) if total[c] else None
        out[age_bin_label(a, b)] = row
    return out


def ap_by_distance(frames, bins=DISTANCE_BINS, thresholds=(0.5, 0.7)) -> dict:
    """AP (both orders) with GT and detections restricted to a range of BEV distance from the ego
    (box centre); ``{"0-30": {"num_gt": n, "ap": {...}}, ...}``."""
    check_frames(frames)
    out = {}
    for lo, hi in bins:
        sub = []
        for f in frames:
            pb = np.asarray(f["pred_boxes"], dtype=np.float64).reshape(-1, 7)
            ps = np.asarray(f["pred_scores"], dtype=np.float64).reshape(-1)
            gt = np.asarray(f["gt_boxes"], dtype=np.float64).reshape(-1, 7)
            dp, dg = np.hypot(pb[:, 0], pb[:, 1]), np.hypot(gt[:, 0], gt[:, 1])
            kp, kg = (dp >= lo) & (dp < hi), (dg >= lo) & (dg < hi)
            rec = {"pred_boxes": pb[kp], "pred_scores": ps[kp], "gt_boxes": gt[kg]}
            if f.get("dc_boxes") is not None:  # the don't-care boxes stay whole: a detection near a bin edge keeps them
                rec["dc_boxes"] = f["dc_boxes"]
            sub.append(rec)
        name = f"{lo:g}-{hi:g}" if np.isfinite(hi) else f"{lo:g}+"
        r = evaluate(sub, thresholds)
        out[name] = {"num_gt": r["num_gt"], "ap": r["ap"]}
    return out
