"""What a perfect memory could recall of the hidden cars, on simulated data (no model runs).

For every ``occluded_recent`` vehicle-frame of a split (``data.gt: all``, the classes and
``gt_age`` of ``--gt recent``: in range, no member agent hits it now, one did ``gt_age`` frames ago),
the world state's box of the vehicle where a member agent last hit it is put forward to now in two
ways, each the box a memory would report if it had kept exactly what was seen:

- hold: the last-seen box, unchanged (a memory that believes the car is where it was);
- constant velocity: the last-seen box moved on by ``gt_age`` times its displacement over the
  frame before it was last seen (the last-seen box where there is no frame before).

The share of the vehicle-frames whose box overlaps the true one at BEV IoU 0.5 (0.7) is the
recall at that IoU a memory of that kind cannot exceed without predicting more than it saw. By
occlusion age (the bins of ``recall_by_age``) and motion (parked: the world state's speed under
1 km/h now, as ``memory_probe.py`` splits them). Prints the table; ``--json`` writes it.

With ``--predictions RUN/predictions/<setting>`` (an evaluation with ``--gt recent
--save-predictions``) it also asks what the run's own memory kept: per occluded_recent
vehicle-frame, whether the run found the vehicle at the frame a member agent last hit it (the AP's
greedy matching at IoU 0.5 of that frame), or in any of the ``--window`` frames before it, whether
it finds it now, and whether its own latest box of those frames, held in the world frame (the saved
ego poses), would still match now at IoU 0.5: the recall a memory of the run's own detections
could reach by holding them.

    python scripts/memory_ceiling.py --data data/urban [--split test] [--config urban] [--json FILE]
        [--predictions RUN/predictions/async] [key=value ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from world4v2x.config import load_config
from world4v2x.data import CoopDataset
from world4v2x.data.dataset import AGE_BINS, GT_CLASSES, age_bin_index, age_bin_label
from world4v2x.eval.ap import match_frame
from world4v2x.eval.predictions import PredictionsError, load_predictions
from world4v2x.geometry.boxes import transform_boxes, vehicles_to_boxes
from world4v2x.geometry.iou import bev_iou
from world4v2x.geometry.transforms import invert_rigid

WORLD = np.zeros(6)  # the identity pose: boxes in the world frame
PARKED_KMH = 1.0
KINDS = ("hold", "constant velocity")
GROUPS = ("all", "parked", "moving")
LABELS = [age_bin_label(a, b) for a, b in AGE_BINS] + ["all ages"]  # the age bins, then every age


def _box(vehicle: str, entry: dict) -> np.ndarray:
    return vehicles_to_boxes({int(vehicle): entry}, WORLD)[0][0]


def ceiling(data, config: str = "urban", split: str = "test", overrides=()) -> dict:
    """{"objects": N, "groups": {group: {age bin label | "all ages": {"n", "<kind> recall@<iou>"}}}}
    over the split's evaluation streams (test ego, sync: the member set is the same in async)."""
    cfg = load_config(config, [f"data.root={data}", "data.gt=all", *overrides])
    sync = dataclasses.replace(cfg.wild, setting="sync")
    ds = CoopDataset(cfg.data, sync, split)
    occ = GT_CLASSES.index("occluded_recent")
    counts = {g: {lab: np.zeros(5, np.int64) for lab in LABELS} for g in GROUPS}  # n, hold .5/.7, cv .5/.7
    for scn, t, ego in ds.stream():  # data.gt=all: the dataset refused a scenario without a world state
        frames = ds.world_state(scn)["frames"]
        ids, cls, age = ds.visibility(scn, t, ego, sync)
        for v, a, b in zip(ids[cls == occ].tolist(), age[cls == occ].tolist(), age_bin_index(age[cls == occ]).tolist()):
            key = str(v)
            now_e, last_e = frames[scn.stems[t]][key], frames[scn.stems[t - a]][key]
            now, hold = _box(key, now_e), _box(key, last_e)
            before = frames[scn.stems[t - a - 1]].get(key) if t - a - 1 >= 0 else None
            cv = hold.copy()
            if before is not None:
                cv[:2] += a * (hold[:2] - _box(key, before)[:2])
            iou = bev_iou(np.stack([hold, cv]), now[None])[:, 0]
            hit = np.array([1, iou[0] >= 0.5, iou[0] >= 0.7, iou[1] >= 0.5, iou[1] >= 0.7], np.int64)
            motion = "parked" if float(now_e.get("speed", 0.0)) < PARKED_KMH else "moving"
            for g in ("all", motion):
                counts[g]["all ages"] += hit
                if b >= 0:
                    counts[g][LABELS[b]] += hit
    out = {"objects": int(counts["all"]["all ages"][0]), "split": split, "data": str(data),
           "recent_frames": cfg.data.recent_frames, "groups": {}}
    for g in GROUPS:
        out["groups"][g] = {}
        for lab in LABELS:
            c = counts[g][lab]
            row = {"n": int(c[0])}
            for j, kind in enumerate(KINDS):
                for k, iou in enumerate((0.5, 0.7)):
                    row[f"{kind} recall@{iou}"] = float(c[1 + 2 * j + k] / c[0]) if c[0] else None
            out["groups"][g][lab] = row
    return out


OWN = ("found then", "found before", "found now", "found now if found before", "own box held recall@0.5")


def own_memory(predictions, window: int = 20) -> dict:
    """{"objects": N, "rows": {age bin label | "all ages": {"n", "found then", "found before", "found
    now", "found now if found before", "own box held recall@0.5"}}} from a saved evaluation: "then"
    the frame a member agent last hit the vehicle, "before" that frame or one of the ``window``
    frames before it (shares in [0, 1]; a share of no vehicle-frames is None)."""
    doc = load_predictions(predictions)
    frames = doc["frames"]
    if not frames or frames[0]["gt_age"] is None or frames[0]["gt_class"] is None:
        raise PredictionsError(f"{predictions}: no ground-truth classes and ages (evaluate with --gt recent "
                               "--save-predictions)")
    if "ego_pose" not in frames[0]:
        raise PredictionsError(f"{predictions}: no ego poses (simulated data with a world state only)")
    at = {(f["scenario"], f["frame"]): f for f in frames}
    match = {}  # (scenario, frame) -> {gt id: index of the detection matched at IoU 0.5}
    for key, f in at.items():
        order, _, gt_of = match_frame(f["pred_boxes"], f["pred_scores"], f["gt_boxes"], (0.5,), return_gt=True)
        ids = f["gt_ids"].tolist()
        match[key] = {ids[j]: int(order[d]) for d, j in enumerate(gt_of[0].tolist()) if j >= 0}
    occ = GT_CLASSES.index("occluded_recent")
    counts = {lab: np.zeros(6, np.int64) for lab in LABELS}  # n, then, before, now, now and before, held
    for key, f in at.items():
        hidden = np.nonzero(f["gt_class"] == occ)[0]
        for j, b in zip(hidden.tolist(), age_bin_index(f["gt_age"][hidden]).tolist()):
            gid, last = int(f["gt_ids"][j]), key[1] - int(f["gt_age"][j])
            # the latest frame up to the last hit in which the run found the vehicle
            seen = next(((key[0], k) for k in range(last, max(last - window, 0) - 1, -1)
                         if gid in match.get((key[0], k), {})), None)
            now = gid in match[key]
            held = False
            if seen is not None:  # the run's box of then, world frame, into the ego frame of now
                d = match[seen][gid]
                box = transform_boxes(transform_boxes(at[seen]["pred_boxes"][d:d + 1], at[seen]["ego_pose"]),
                                      invert_rigid(f["ego_pose"]))
                held = bool(bev_iou(box, f["gt_boxes"][j:j + 1])[0, 0] >= 0.5)
            hit = np.array([1, seen is not None and seen[1] == last, seen is not None, now, now and seen is not None,
                            held], np.int64)
            counts["all ages"] += hit
            if b >= 0:
                counts[LABELS[b]] += hit
    rows = {}
    for lab, c in counts.items():
        n, before = int(c[0]), int(c[2])
        rows[lab] = {"n": n, "found then": c[1] / n if n else None, "found before": c[2] / n if n else None,
                     "found now": c[3] / n if n else None, "found now if found before": c[4] / before if before else None,
                     "own box held recall@0.5": c[5] / n if n else None}
    return {"objects": int(counts["all ages"][0]), "predictions": str(predictions), "window": window, "rows": rows}


def own_table(res: dict) -> str:
    """The markdown table of ``own_memory``'s result."""
    lines = ["| frames out of sight | objects | " + " | ".join(OWN) + " |", "|---" * (2 + len(OWN)) + "|"]
    for lab, row in res["rows"].items():
        vals = ["-" if row[c] is None else f"{100 * row[c]:.1f} %" for c in OWN]
        lines.append(f"| {lab} | {row['n']} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def table(res: dict) -> str:
    """The markdown table of ``ceiling``'s result: one row per motion group and age bin."""
    cols = [f"{k} recall@{i}" for k in KINDS for i in (0.5, 0.7)]
    lines = ["| group | frames out of sight | objects | " + " | ".join(cols) + " |", "|---" * (3 + len(cols)) + "|"]
    for g, rows in res["groups"].items():
        for lab, row in rows.items():
            vals = ["-" if row[c] is None else f"{100 * row[c]:.1f} %" for c in cols]
            lines.append(f"| {g} | {lab} | {row['n']} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--config", default="urban", help="the config whose data section defines range and window")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--predictions", type=Path, help="a saved evaluation's predictions/<setting> folder")
    ap.add_argument("--window", type=int, default=20, help="frames before the last hit searched for the run's box")
    ap.add_argument("overrides", nargs="*", help="key=value for the config (data.recent_frames=10)")
    a = ap.parse_args(argv)
    res = ceiling(a.data, a.config, a.split, a.overrides)
    print(f"{res['objects']} occluded_recent vehicle-frames ({a.data}, {a.split}; window {res['recent_frames']} frames)")
    print(table(res))
    if a.predictions:
        res["own_memory"] = own_memory(a.predictions, a.window)
        print(f"\nthe run's own memory ({a.predictions}): {res['own_memory']['objects']} occluded_recent vehicle-frames")
        print(own_table(res["own_memory"]))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
