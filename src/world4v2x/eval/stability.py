"""Temporal stability of detections (the paper claims it; this measures it).

Over each scenario, for every GT object id present in consecutive frames: the flip rate is the
fraction of consecutive pairs in which it changes between detected (matched at IoU >= 0.5) and
missed; the jitter is the mean frame-to-frame change of its matched detection's centre offset
relative to the GT centre (metres), over pairs where it is matched in both frames.
"""

from __future__ import annotations

import numpy as np

from .ap import match_frame


def _matches(pred: np.ndarray, scores: np.ndarray, gt: np.ndarray, thr: float) -> dict:
    """GT index -> matched detection index, by the same greedy rule as AP."""
    order, _, gt_of = match_frame(pred, scores, gt, (thr,), return_gt=True)
    return {int(j): int(order[d]) for d, j in enumerate(gt_of[0]) if j >= 0}


def temporal_stability(frames, iou_threshold: float = 0.5) -> dict:
    """``frames``: dicts with ``scenario``, ``frame``, ``pred_boxes``, ``pred_scores``, ``gt_boxes``,
    ``gt_ids`` in streaming order. Returns flip rate, jitter and the counts behind them, overall
    and per scenario (``per_scenario``: name -> flips, pairs; what ``compare`` resamples)."""
    last: dict = {}  # scenario -> (frame, {gt id: centre offset or None})
    per: dict = {}  # scenario -> [flips, pairs]
    flips = pairs = 0
    jit, jit_n = 0.0, 0
    for f in frames:
        pred = np.asarray(f["pred_boxes"], dtype=np.float64).reshape(-1, 7)
        sc = np.asarray(f["pred_scores"], dtype=np.float64).reshape(-1)
        gt = np.asarray(f["gt_boxes"], dtype=np.float64).reshape(-1, 7)
        ids = np.asarray(f["gt_ids"]).reshape(-1)
        m = _matches(pred, sc, gt, iou_threshold)
        state = {}
        for j, gid in enumerate(ids.tolist()):
            state[gid] = (pred[m[j], :2] - gt[j, :2]) if j in m else None
        prev = last.get(f["scenario"])
        counts = per.setdefault(str(f["scenario"]), [0, 0])
        if prev is not None and prev[0] == f["frame"] - 1:
            for gid, off in state.items():
                if gid in prev[1]:
                    pairs += 1
                    counts[1] += 1
                    p_off = prev[1][gid]
                    if (off is None) != (p_off is None):
                        flips += 1
                        counts[0] += 1
                    elif off is not None:
                        jit += float(np.hypot(*(off - p_off)))
                        jit_n += 1
        last[f["scenario"]] = (f["frame"], state)
    return {
        "flip_rate": flips / pairs if pairs else 0.0,
        "centre_jitter_m": jit / jit_n if jit_n else 0.0,
        "pairs": pairs,
        "flips": flips,
        "matched_pairs": jit_n,
        "iou_threshold": iou_threshold,
        "per_scenario": {k: {"flips": v[0], "pairs": v[1]} for k, v in per.items()},
    }
