"""A box-level memory to measure the world model against: constant-velocity track coasting on saved
predictions (evaluation only; no model runs).

Tracking-by-detection keeps a track alive through missed detections by predicting it forward; here
that is the memory a frame-wise detector can be given for free. Per scenario, in frame order, in the
world frame (the saved ``ego_pose``): every track is moved by its velocity, the frame's detections
are matched to the predicted tracks greedily by score within ``--gate`` metres of centre distance
(a match takes the detection's box and score and updates the velocity, half old, half the new
displacement), unmatched detections start tracks, and a track matched in at least ``--min-hits``
frames that goes unmatched is reported at its predicted box for up to ``--frames`` frames with its
last score times ``--decay`` per missed frame (not where a detection of the frame lies within the
gate, not outside the evaluation range). ``--frames 20`` is the urban ground truth's window.

    python scripts/coast.py RUN/predictions/async --out DIR [--frames 20] [--decay 0.9] [--gate 2.0]
        [--min-hits 2]

DIR is an evaluation folder (``DIR/predictions/<setting>/``): ``world4v2x compare DIR RUN`` gives
what coasting changes with paired intervals. Predictions saved without the world state get the
poses from the dataset their context names.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from world4v2x.geometry.boxes import boxes_in_range, transform_boxes
from world4v2x.geometry.transforms import invert_rigid


def coast_frames(frames: list, frames_kept: int = 20, decay: float = 0.9, gate: float = 2.0, min_hits: int = 2,
                 eval_range=None) -> list:
    """The frames (stream order, each with ``scenario``, ``pred_boxes``, ``pred_scores``,
    ``ego_pose``) with each frame's coasted boxes appended; returns new frame dicts (the input is
    not changed) and adds ``coasted`` (how many of the frame's boxes are coasted)."""
    if frames_kept < 1 or not 0.0 < decay <= 1.0 or gate <= 0 or min_hits < 1:
        raise ValueError(f"coasting needs frames >= 1, 0 < decay <= 1, gate > 0, min-hits >= 1 (got {frames_kept}, "
                         f"{decay}, {gate}, {min_hits})")
    out, tracks, scn = [], [], None
    for f in frames:
        if f.get("ego_pose") is None:
            raise ValueError(f"{f['scenario']} frame {f['frame']}: no ego_pose (saved predictions of simulated data "
                             "carry one; real data: attach the poses first)")
        if f["scenario"] != scn:
            scn, tracks = f["scenario"], []
        pose = np.asarray(f["ego_pose"], np.float64)
        boxes = np.asarray(f["pred_boxes"], np.float64).reshape(-1, 7)
        scores = np.asarray(f["pred_scores"], np.float64).reshape(-1)
        det_world = transform_boxes(boxes, pose)
        world = det_world.copy()
        for t in tracks:  # predict: constant velocity (world frame, metres per frame)
            t["prev"] = t["box"][:2].copy()
            t["box"][:2] += t["vel"]
        free = list(range(len(tracks)))
        for i in np.argsort(-scores, kind="stable"):
            if not free:
                break
            d = [math.hypot(*(world[i, :2] - tracks[j]["box"][:2])) for j in free]
            k = int(np.argmin(d))
            if d[k] < gate:
                t = tracks[free.pop(k)]
                step = world[i, :2] - t["prev"]
                t["vel"] = step if t["hits"] == 1 else 0.5 * t["vel"] + 0.5 * step
                t.update(box=world[i].copy(), score=float(scores[i]), hits=t["hits"] + 1, misses=0, matched=True)
                world[i, 0] = np.nan  # taken
        for j in free:
            tracks[j]["misses"] += 1
            tracks[j]["matched"] = False
        for i in range(len(world)):
            if not np.isnan(world[i, 0]):
                tracks.append({"box": world[i].copy(), "vel": np.zeros(2), "score": float(scores[i]),
                               "hits": 1, "misses": 0, "matched": True, "prev": None})
        tracks = [t for t in tracks if t["misses"] <= frames_kept]
        coast = [t for t in tracks if not t["matched"] and t["hits"] >= min_hits
                 and (len(det_world) == 0 or np.hypot(*(det_world[:, :2] - t["box"][:2]).T).min() >= gate)]
        extra = transform_boxes(np.stack([t["box"] for t in coast]), invert_rigid(pose)) if coast else np.zeros((0, 7))
        extra_scores = np.asarray([t["score"] * decay ** t["misses"] for t in coast], np.float64)
        if eval_range is not None and len(extra):
            keep = boxes_in_range(extra, eval_range)
            extra, extra_scores = extra[keep], extra_scores[keep]
        g = dict(f)
        g["pred_boxes"] = np.concatenate([boxes, extra]) if len(extra) else boxes
        g["pred_scores"] = np.concatenate([scores, extra_scores]) if len(extra) else scores
        g["coasted"] = len(extra)
        out.append(g)
    return out


def main(argv=None) -> int:
    from world4v2x.config import config_from_dict, upgrade_stored
    from world4v2x.data import CoopDataset
    from world4v2x.engine.evaluate import attach_world, results_from_predictions
    from world4v2x.eval.predictions import load_predictions, save_predictions

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("predictions", type=Path, help="a predictions/<setting> folder of eval --save-predictions")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--frames", type=int, default=20, help="missed frames a track is reported for")
    ap.add_argument("--decay", type=float, default=0.9, help="score factor per missed frame")
    ap.add_argument("--gate", type=float, default=2.0, help="centre distance of a match, metres")
    ap.add_argument("--min-hits", type=int, default=2, help="matched frames before a track is coasted")
    a = ap.parse_args(argv)
    pred = load_predictions(a.predictions)
    ctx = pred["context"]
    cfg = config_from_dict(upgrade_stored(ctx["config"]), f"{a.predictions}: the stored config")
    frames = pred["frames"]
    if frames and frames[0].get("ego_pose") is None:
        res = ctx["results"]
        base = CoopDataset(cfg.data, cfg.wild, res["split"], root=res["dataset"])
        if not attach_world(frames, base):
            raise SystemExit(f"error: {a.predictions}: no ego poses saved and {res['dataset']} does not hold its frames")
    frames = coast_frames(frames, a.frames, a.decay, a.gate, a.min_hits, cfg.data.eval_range)
    stems = {}
    for f in frames:
        stems.setdefault(f["scenario"], {})[f["frame"]] = f["stem"]
    stems = {s: [d.get(i, "") for i in range(max(d) + 1)] for s, d in stems.items()}
    run = {"frames": frames, "bytes": [f["bytes"] for f in frames], "latency_ms": [f["latency_ms"] for f in frames]}
    ctx = {**ctx, "coasting": {"frames": a.frames, "decay": a.decay, "gate": a.gate, "min_hits": a.min_hits,
                               "from": str(a.predictions)}}
    idx = save_predictions(run, a.out / "predictions", pred["setting"], ctx, stems)
    r = results_from_predictions(idx.parent)
    n = sum(f["coasted"] for f in frames)
    print(f"{idx.parent}: {n} coasted boxes ({n / max(1, len(frames)):.2f} per frame); AP@0.7 "
          f"{100 * r['ap']['0.7']['global']:.2f} (local {100 * r['ap']['0.7']['local']:.2f}), AP@0.5 "
          f"{100 * r['ap']['0.5']['global']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
