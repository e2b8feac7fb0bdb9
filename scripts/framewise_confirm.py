"""Evaluation-only test of an objectness the memory cannot inflate: World4V2X's boxes that have a
return behind them in the current frame must be confirmed by a frame-wise model; boxes that only
the memory holds (evidence in the gate's window, none now) are kept as they are.

Inputs are three runs of ``world4v2x eval --save-predictions`` on the same split and setting:
World4V2X with the evidence gate of the window (``post.evidence_frames=K``), the same model with
a one-frame gate (``post.evidence_frames=1``: its boxes are those with a return now) and a
frame-wise model (Model 3). A box of the first run is "current" when the second run holds it too
(the two streams are the same deterministic run, so its boxes are equal to the last bit); a
current box is kept only where the frame-wise model has a box of score >= --min-score whose centre
lies within --radius metres. The result is written as a predictions folder that ``world4v2x
compare`` and ``table`` read as they read any other:

    python scripts/framewise_confirm.py RUN_K RUN_K1 RUN_M3 --out OUT [--radius 2.0] [--min-score 0.2]
    world4v2x compare OUT/predictions/async RUN_M3/predictions/async
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from world4v2x.eval.predictions import load_predictions, save_predictions


def _setting_folder(run: Path, setting: str) -> Path:
    p = Path(run) / "predictions" / setting
    if not (p / "index.json").is_file():
        sys.exit(f"error: {p}: no saved predictions (run `world4v2x eval ... --save-predictions`)")
    return p


def _key(box) -> bytes:
    return np.asarray(box, np.float32).tobytes()


def combine(gated: dict, current: dict, framewise: dict, radius: float, min_score: float) -> tuple[list, dict]:
    """Frames of ``gated`` with its current boxes confirmed by ``framewise``; counts of what was kept."""
    def by_frame(p):
        return {(f["scenario"], f["frame"]): f for f in p["frames"]}

    cur, fw = by_frame(current), by_frame(framewise)
    counts = {"boxes": 0, "current": 0, "current_kept": 0, "memory_only": 0}
    frames = []
    for f in gated["frames"]:
        k = (f["scenario"], f["frame"])
        if k not in cur or k not in fw:
            sys.exit(f"error: frame {k} of the gated run is missing from the other runs (not the same split)")
        now = {_key(b) for b in cur[k]["pred_boxes"]}
        m = fw[k]
        mc = m["pred_boxes"][m["pred_scores"] >= min_score][:, :2]
        keep = np.ones(len(f["pred_scores"]), bool)
        for i, b in enumerate(f["pred_boxes"]):
            counts["boxes"] += 1
            if _key(b) in now:
                counts["current"] += 1
                ok = bool(len(mc)) and float(np.min(np.hypot(*(mc - b[:2]).T))) <= radius
                keep[i] = ok
                counts["current_kept"] += ok
            else:
                counts["memory_only"] += 1
        frames.append({**f, "pred_boxes": f["pred_boxes"][keep], "pred_scores": f["pred_scores"][keep]})
    return frames, counts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("gated", type=Path, help="World4V2X, post.evidence_frames=K, --save-predictions")
    ap.add_argument("current", type=Path, help="the same model, post.evidence_frames=1")
    ap.add_argument("framewise", type=Path, help="a frame-wise model (Model 3)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--setting", default="async")
    ap.add_argument("--radius", type=float, default=2.0, help="metres between centres (default 2.0, picked on the demo validation split)")
    ap.add_argument("--min-score", type=float, default=0.2, help="the frame-wise box's score (default 0.2, its report threshold)")
    a = ap.parse_args()
    runs = [load_predictions(_setting_folder(r, a.setting)) for r in (a.gated, a.current, a.framewise)]
    frames, counts = combine(*runs, a.radius, a.min_score)
    ctx = dict(runs[0]["context"])
    ctx["results"] = {**ctx["results"], "model": {**ctx["results"].get("model", {}),
                                                  "framewise_confirm": {"framewise": str(a.framewise), "radius": a.radius,
                                                                        "min_score": a.min_score}}}
    stems = {}
    for f in frames:
        stems.setdefault(f["scenario"], {})[f["frame"]] = f["stem"]
    stems = {s: [d.get(i, "") for i in range(max(d) + 1)] for s, d in stems.items()}
    run = {"frames": frames, "bytes": [f["bytes"] for f in frames], "latency_ms": [f["latency_ms"] for f in frames]}
    save_predictions(run, a.out / "predictions", a.setting, ctx, stems)
    print(json.dumps(counts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
