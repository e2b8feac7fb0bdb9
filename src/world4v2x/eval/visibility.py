"""What a world model is for: recall by visibility class and AP by distance from the ego.

Needs frames evaluated with ``data.gt: all`` (every vehicle in range, CAVs included) or
``recent`` (the unseen ones don't-care, so their class has no objects), each frame
carrying ``gt_class`` (indices into ``GT_CLASSES``). The matcher is the AP matcher itself (greedy
in score order per frame), so a class's recall is exactly the share of its boxes that the
detections behind the AP figure match.
"""

from __future__ import annotations

import numpy as np

from ..data.dataset import GT_CLASSES
from .ap import check_frames, evaluate, match_frame

DISTANCE_BINS = ((0.0, 30.0), (30.0, 50.0), (50.0, float("inf")))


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


def recall_counts(frames, thresholds=(0.5, 0.7)) -> dict:
    """Per scenario ``{"objects": [n per class], "hits": [[matched per class] per threshold]}``
    (classes in ``GT_CLASSES`` order): what ``recall_by_visibility`` sums, and what ``compare``
    resamples for the recall intervals."""
    data = check_frames(frames)
    thr = tuple(float(t) for t in thresholds)
    per: dict = {}
    for f, (pb, ps, gt) in zip(frames, data):
        cls = f.get("gt_class")
        if cls is None:
            raise ValueError(f"frame {f.get('scenario')}/{f.get('frame')}: no 'gt_class' (evaluate with data.gt=all or recent)")
        cls = np.asarray(cls, dtype=np.int64)
        if len(cls) != len(gt):
            raise ValueError(f"frame {f.get('scenario')}/{f.get('frame')}: {len(cls)} classes for {len(gt)} GT boxes")
        rec = per.setdefault(str(f.get("scenario", "")), {"objects": np.zeros(len(GT_CLASSES), np.int64),
                                                          "hits": np.zeros((len(thr), len(GT_CLASSES)), np.int64)})
        rec["objects"] += np.bincount(cls, minlength=len(GT_CLASSES))
        _, _, gt_of = match_frame(pb, ps, gt, thr, return_gt=True)
        for k in range(len(thr)):
            matched = gt_of[k][gt_of[k] >= 0]
            rec["hits"][k] += np.bincount(cls[matched], minlength=len(GT_CLASSES))
    return {n: {"objects": r["objects"].tolist(), "hits": r["hits"].tolist()} for n, r in per.items()}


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
