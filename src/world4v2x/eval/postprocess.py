"""Detection post-processing: score threshold, size/height sanity, rotated NMS, range mask."""

from __future__ import annotations

import numpy as np

from ..geometry import bev_iou, boxes_in_range


def rotated_nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, pre_max: int = 1000) -> np.ndarray:
    """Greedy NMS on BEV rotated IoU. Returns kept indices (into ``boxes``) by descending score.

    The IoU matrix of the top ``pre_max`` boxes is computed once, vectorised (only pairs whose
    bounding circles overlap are evaluated); the greedy pass is then a cheap boolean sweep.
    """
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-np.asarray(scores), kind="stable")[:pre_max]
    iou = bev_iou(boxes[order], boxes[order])
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= iou[i] > iou_threshold
    return order[np.asarray(keep, dtype=np.int64)]


def postprocess(boxes: np.ndarray, scores: np.ndarray, *, score_threshold: float, nms_iou: float, nms_pre: int,
                max_detections: int, max_box_size: float, eval_range) -> tuple[np.ndarray, np.ndarray]:
    """(N, 7) decoded boxes and (N,) scores in the ego frame -> the kept (boxes, scores).

    Drops scores below the threshold, boxes with a side over ``max_box_size`` or with the centre
    height outside the range's z limits, runs rotated NMS, keeps the top ``max_detections`` and
    finally the boxes whose 8 corners all lie inside ``eval_range``.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    lim = np.asarray(eval_range, dtype=np.float64)
    ok = (s >= score_threshold) & np.isfinite(b).all(axis=1)
    ok &= (b[:, 3:6] <= max_box_size).all(axis=1) & (b[:, 3:6] > 0).all(axis=1)
    ok &= (b[:, 2] >= lim[2]) & (b[:, 2] <= lim[5])
    b, s = b[ok], s[ok]
    keep = rotated_nms(b, s, nms_iou, nms_pre)[:max_detections]
    b, s = b[keep], s[keep]
    inr = boxes_in_range(b, lim) if len(b) else np.zeros(0, bool)
    return b[inr], s[inr]
