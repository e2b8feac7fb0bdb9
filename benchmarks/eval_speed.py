"""AP (both orders, IoU 0.3/0.5/0.7) plus NMS over an OPV2V-sized test split, against a shapely reference.

    python benchmarks/eval_speed.py --json bench_out/eval_speed.json

2,719 frames (the OPV2V test split), 50 GT boxes and 100 detections each (before NMS: 150
raw boxes, 100 of them near GT). Ours runs the whole split; the shapely reference (OpenCOOD's
method: a Polygon per box, Python loops over pairs for NMS and matching) runs on a subset in the
same process, and both are reported per frame.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402

import numpy as np


def make_frames(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n):
        gt = np.c_[rng.uniform(-130, 130, (50, 2)), np.full(50, -1.0), rng.uniform(3.8, 5, 50), rng.uniform(1.7, 2.1, 50),
                   np.full(50, 1.5), rng.uniform(-np.pi, np.pi, 50)]
        near = gt[rng.integers(0, 50, 100)] + np.c_[rng.normal(0, 0.4, (100, 2)), np.zeros((100, 4)), rng.normal(0, 0.1, 100)]
        far = np.c_[rng.uniform(-130, 130, (50, 2)), np.full(50, -1.0), rng.uniform(3.8, 5, 50), rng.uniform(1.7, 2.1, 50),
                    np.full(50, 1.5), rng.uniform(-np.pi, np.pi, 50)]
        raw = np.concatenate([near, far])
        frames.append((raw, rng.uniform(0, 1, len(raw)), gt))
    return frames


def ours(frames, thr):
    from world4v2x.eval import evaluate, rotated_nms

    out = []
    for raw, sc, gt in frames:
        keep = rotated_nms(raw, sc, 0.15)[:100]
        out.append({"pred_boxes": raw[keep], "pred_scores": sc[keep], "gt_boxes": gt})
    return evaluate(out, thr)


def shapely_reference(frames, thr):
    from shapely.geometry import Polygon

    from world4v2x.eval import voc_ap
    from world4v2x.geometry import boxes_to_bev_corners

    tps = {t: [] for t in thr}
    scores_all, n_gt = [], 0
    for raw, sc, gt in frames:
        polys = [Polygon(c) for c in boxes_to_bev_corners(raw)]
        order = np.argsort(-sc, kind="stable")
        keep = []
        for i in order:
            if all(polys[i].intersection(polys[j]).area / polys[i].union(polys[j]).area <= 0.15 for j in keep):
                keep.append(i)
        keep = keep[:100]
        gpolys = [Polygon(c) for c in boxes_to_bev_corners(gt)]
        for t in thr:
            used = [False] * len(gt)
            for i in keep:
                ious = [(-1 if used[j] else polys[i].intersection(g).area / polys[i].union(g).area) for j, g in enumerate(gpolys)]
                j = int(np.argmax(ious))
                ok = ious[j] >= t
                if ok:
                    used[j] = True
                tps[t].append(ok)
        scores_all.extend(sc[keep])
        n_gt += len(gt)
    g = np.argsort(-np.asarray(scores_all), kind="stable")
    return {f"{t:g}": {"local": voc_ap(np.array(tps[t]), n_gt), "global": voc_ap(np.array(tps[t])[g], n_gt)} for t in thr}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=2719)
    ap.add_argument("--reference-frames", type=int, default=60)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    thr = (0.3, 0.5, 0.7)
    import shapely.geometry  # noqa: F401  (imports are not part of either timing)
    import world4v2x.eval  # noqa: F401

    frames = make_frames(a.frames)
    t0 = time.perf_counter()
    res = ours(frames, thr)
    t_ours = time.perf_counter() - t0
    sub = frames[: a.reference_frames]
    t0 = time.perf_counter()
    ref = shapely_reference(sub, thr)
    t_ref = time.perf_counter() - t0
    ours_sub = ours(sub, thr)["ap"]
    agree = max(abs(ours_sub[k][o] - ref[k][o]) for k in ref for o in ("local", "global"))
    out = {"frames": a.frames, "ours_s": t_ours, "ours_ms_per_frame": 1000 * t_ours / a.frames,
           "shapely_ms_per_frame": 1000 * t_ref / len(sub), "reference_frames": len(sub),
           "speedup": (t_ref / len(sub)) / (t_ours / a.frames), "max_ap_difference_vs_reference": agree, "ap": res["ap"]}
    print("| implementation | ms per frame (NMS + matching at 3 IoU) | whole split |\n|---|---|---|")
    print(f"| world4v2x (vectorised IoU) | {out['ours_ms_per_frame']:.1f} | {t_ours:.1f} s for {a.frames} frames |")
    print(f"| shapely loops (OpenCOOD's method) | {out['shapely_ms_per_frame']:.1f} | "
          f"~{out['shapely_ms_per_frame'] * a.frames / 1000:.0f} s (from {len(sub)} frames) |")
    print(f"speed-up {out['speedup']:.1f}x; AP agreement on the shared frames: max |diff| = {agree:.2e}")
    write_json(a.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
