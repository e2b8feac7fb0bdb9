"""The one AP implementation of the project (OPV2V/V2XSet protocol, DESIGN.md sec. 5 and 7).

Per frame, detections in score order are matched greedily to the remaining GT box of highest
BEV rotated IoU; a match at IoU >= threshold is a true positive and uses that GT box up. The
per-frame TP/FP flags are then ordered in two ways, always labelled:

* ``local``: the per-frame lists concatenated in frame order (OpenCOOD's default, what the OPV2V
  paper reported);
* ``global``: all detections of the split sorted by score (the standard).

Don't-care boxes (a frame's optional ``dc_boxes``, ``data.gt: recent``: the vehicles no member
agent has seen recently), as KITTI's DontCare: a detection whose best BEV IoU over GT and
don't-care boxes is with a don't-care box, at least ``DONT_CARE_IOU``, is removed before the
matching, so it is neither TP nor FP at any threshold; don't-care boxes are never GT.

VOC all-point AP: recall 0 / precision 0 prepended, recall 1 / precision 0 appended, the
precision envelope made monotone, then the sum of recall steps times precision.
"""

from __future__ import annotations

import numpy as np

from ..geometry import bev_iou

DEFAULT_THRESHOLDS = (0.3, 0.5, 0.7)
DONT_CARE_IOU = 0.3  # a detection "on" a don't-care box: the protocol's lowest AP threshold


class EvalInputError(ValueError):
    """Bad evaluation input; the message names the frame and the field."""


def _as_boxes(x, name: str, i: int) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, 7))
    if a.ndim != 2 or a.shape[1] != 7:
        raise EvalInputError(f"frame {i}: '{name}' must be (N, 7) boxes (x, y, z, dx, dy, dz, yaw), got {a.shape}")
    if not np.isfinite(a).all():
        raise EvalInputError(f"frame {i}: '{name}' holds NaN or infinite values")
    if (a[:, 3:6] <= 0).any():
        raise EvalInputError(f"frame {i}: '{name}' holds boxes with zero or negative size")
    return a


def check_frames(frames) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Validates ``frames`` (list of dicts) -> list of (pred_boxes, pred_scores, gt_boxes) copies."""
    if frames is None or len(frames) == 0:
        raise EvalInputError("evaluation split is empty: no frames to evaluate")
    out = []
    for i, f in enumerate(frames):
        for k in ("pred_boxes", "pred_scores", "gt_boxes"):
            if k not in f:
                raise EvalInputError(f"frame {i}: missing '{k}'")
        pb = _as_boxes(f["pred_boxes"], "pred_boxes", i)
        gt = _as_boxes(f["gt_boxes"], "gt_boxes", i)
        ps = np.asarray(f["pred_scores"], dtype=np.float64).reshape(-1)
        if len(ps) != len(pb):
            raise EvalInputError(f"frame {i}: {len(pb)} pred_boxes but {len(ps)} pred_scores")
        if not np.isfinite(ps).all():
            raise EvalInputError(f"frame {i}: 'pred_scores' holds NaN or infinite values")
        if f.get("dc_boxes") is not None:
            keep = off_dont_care(pb, gt, _as_boxes(f["dc_boxes"], "dc_boxes", i))
            pb, ps = pb[keep], ps[keep]
        out.append((pb, ps, gt))
    return out


def off_dont_care(pred: np.ndarray, gt: np.ndarray, dc: np.ndarray) -> np.ndarray:
    """(N,) bool: the detections that stay, i.e. all but those whose best overlap (BEV IoU >=
    ``DONT_CARE_IOU``) is a don't-care box rather than a GT box."""
    keep = np.ones(len(pred), bool)
    if len(pred) == 0 or len(dc) == 0:
        return keep
    on_dc = bev_iou(pred, dc).max(axis=1)
    on_gt = bev_iou(pred, gt).max(axis=1) if len(gt) else np.zeros(len(pred))
    return ~((on_dc >= DONT_CARE_IOU) & (on_dc > on_gt))


def match_frame(pred: np.ndarray, scores: np.ndarray, gt: np.ndarray, thresholds, return_gt: bool = False):
    """Greedy matching of one frame.

    Returns ``(order, tp)``: ``order`` the detections' indices by descending score (stable), and
    ``tp`` (len(thresholds), N) bool flags in that order. A detection takes the remaining GT box of
    highest IoU (ties: the lower GT index) and is a TP when that IoU >= the threshold. With
    ``return_gt`` also ``gt_of`` (len(thresholds), N): the matched GT index, -1 for an FP.
    """
    order = np.argsort(-scores, kind="stable")
    tp = np.zeros((len(thresholds), len(pred)), dtype=bool)
    gt_of = np.full((len(thresholds), len(pred)), -1, dtype=np.int64)
    if len(pred) == 0 or len(gt) == 0:
        return (order, tp, gt_of) if return_gt else (order, tp)
    iou = bev_iou(pred[order], gt)
    low = min(thresholds)
    # only pairs that can ever match are visited: per detection its GT candidates by descending IoU
    di, gj = np.nonzero(iou >= low) if low > 0 else np.nonzero(np.ones_like(iou, dtype=bool))
    vals = iou[di, gj]
    srt = np.lexsort((gj, -vals, di))
    di, gj, vals = di[srt].tolist(), gj[srt].tolist(), vals[srt].tolist()
    cands: dict = {}
    for d, j, v in zip(di, gj, vals):
        cands.setdefault(d, []).append((j, v))
    for k, thr in enumerate(thresholds):
        used = set()
        for d, lst in cands.items():
            for j, v in lst:
                if j not in used:
                    if v >= thr:
                        used.add(j)
                        tp[k, d] = True
                        gt_of[k, d] = j
                    break
    return (order, tp, gt_of) if return_gt else (order, tp)


def voc_curve(tp: np.ndarray, num_gt: int) -> tuple[float, np.ndarray, np.ndarray]:
    """VOC all-point AP of a TP flag sequence already in ranking order, with the interpolated
    curve it integrates: (ap, mrec, mpre), recall and precision padded with 0 / 1 and 0 / 0 at
    the ends as OpenCOOD's ``voc_ap`` returns them."""
    if num_gt == 0:
        return 0.0, np.zeros(0), np.zeros(0)
    tp = np.asarray(tp, dtype=np.float64)
    ctp = np.cumsum(tp)
    cfp = np.cumsum(1.0 - tp)
    rec = ctp / num_gt
    prec = ctp / np.maximum(ctp + cfp, np.finfo(np.float64).eps)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[idx] - mrec[idx - 1]) * mpre[idx])), mrec, mpre


def voc_ap(tp: np.ndarray, num_gt: int) -> float:
    """VOC all-point AP of a TP flag sequence already in ranking order."""
    return voc_curve(tp, num_gt)[0]


def ap_from_matches(scores: np.ndarray, tp: np.ndarray, num_gt: int, thresholds) -> dict:
    """AP in both orders from detections already in local order (per frame by score, frames in
    order): ``scores`` (N,), ``tp`` (len(thresholds), N) bool. ``global`` re-sorts by score (stable)."""
    g = np.argsort(-scores, kind="stable")
    return {f"{t:g}": {"local": voc_ap(tp[k], num_gt), "global": voc_ap(tp[k][g], num_gt)} for k, t in enumerate(thresholds)}


def _match_split(frames, thr: tuple):
    """Every frame matched at every threshold: per frame its TP flags and sorted scores, the
    (scenario, GT count) pairs, and the split's flags / scores in local order and its GT count."""
    data = check_frames(frames)
    tps, scores, scn = [], [], []
    num_gt = 0
    for i, (pb, ps, gt) in enumerate(data):
        order, tp = match_frame(pb, ps, gt, thr)
        tps.append(tp)
        scores.append(ps[order])
        num_gt += len(gt)
        scn.append((str(frames[i].get("scenario", "")), len(gt)))
    tp_local = np.concatenate(tps, axis=1) if tps else np.zeros((len(thr), 0), bool)
    all_scores = np.concatenate(scores) if scores else np.zeros(0)
    return tps, scores, scn, tp_local, all_scores, num_gt


def opencood_eval(frames) -> dict:
    """OpenCOOD's ``eval.yaml`` content in both orders: ``{"local": {...}, "global": {...}}``, each
    ``ap30``, ``ap_50``, ``ap_70`` (fractions) and ``mpre_50``, ``mrec_50``, ``mpre_70``,
    ``mrec_70`` (the interpolated curves), the key names OpenCOOD writes (its ``eval.yaml`` is
    the local order, ``eval_global_sort.yaml`` the global one)."""
    thr = (0.3, 0.5, 0.7)
    _, _, _, tp_local, all_scores, num_gt = _match_split(frames, thr)
    g = np.argsort(-all_scores, kind="stable")
    out = {}
    for order, perm in (("local", slice(None)), ("global", g)):
        d = {}
        for k, (name, t) in enumerate((("30", 0.3), ("50", 0.5), ("70", 0.7))):
            ap, mrec, mpre = voc_curve(tp_local[k][perm], num_gt)
            d["ap30" if name == "30" else f"ap_{name}"] = ap
            if name != "30":
                d[f"mpre_{name}"] = mpre.tolist()
                d[f"mrec_{name}"] = mrec.tolist()
        out[order] = d
    return out


def evaluate(frames, iou_thresholds=DEFAULT_THRESHOLDS, per_scenario: bool = False) -> dict:
    """AP of a split in both orders.

    ``frames``: list of dicts with ``pred_boxes`` (N, 7), ``pred_scores`` (N,), ``gt_boxes``
    (M, 7), boxes (x, y, z, dx, dy, dz, yaw) in the ego frame. Inputs are not mutated. Returns
    ``{"ap": {"0.3": {"local": .., "global": ..}, ...}, "num_gt": .., "num_pred": ..}``.

    ``per_scenario`` (frames carry a ``scenario`` key): also ``per_scenario``, for each scenario
    its AP, GT count and its match records ``scores`` / ``tp`` (local order, one 0/1 list per
    threshold), from which the AP of any multiset of scenarios follows exactly (the paired
    bootstrap of ``world4v2x compare``).
    """
    thr = tuple(float(t) for t in iou_thresholds)
    tps, scores, scn, tp_local, all_scores, num_gt = _match_split(frames, thr)
    out = {"ap": ap_from_matches(all_scores, tp_local, num_gt, thr), "num_gt": int(num_gt), "num_pred": int(len(all_scores))}
    if per_scenario:
        per: dict = {}
        for (name, ngt), sc, tp in zip(scn, scores, tps):
            rec = per.setdefault(name, {"num_gt": 0, "scores": [], "tp": [[] for _ in thr]})
            rec["num_gt"] += ngt
            rec["scores"].extend(np.round(sc, 6).tolist())
            for k in range(len(thr)):
                rec["tp"][k].extend(tp[k].astype(int).tolist())
        for rec in per.values():
            rec["ap"] = ap_from_matches(np.asarray(rec["scores"]), np.asarray(rec["tp"], dtype=bool).reshape(len(thr), -1),
                                        rec["num_gt"], thr)
        out["thresholds"] = [f"{t:g}" for t in thr]
        out["per_scenario"] = per
    return out
