"""Where the ghosts lie on simulated data: on a road, at the kerb, inside a building, or off-street.

Each reported detection (score >= the threshold) of a saved evaluation is placed in the world
(the frame's ego pose) and labelled by what the simulator's town has there (the town regenerated
from the scenario's data_protocol.yaml: `world4v2x.sim.simulate.town_of`): a vehicle can be on a
road or at the kerb, never inside a building or off-street. Prints, per label, the ghosts (the
eval's definition: at least 2 m from every vehicle of the world state) and the other detections
per frame, and the ghosts' persistence.

    world4v2x eval CKPT --data data/urban --gt recent --setting async --save-predictions --out runs/x
    python scripts/ghosts_where.py runs/x --data data/urban [--setting async] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from world4v2x.eval.ghosts import frame_ghosts, ghost_counts
from world4v2x.eval.predictions import load_predictions
from world4v2x.sim.simulate import town_of
from world4v2x.sim.town import GROUND_CLASSES, ground_class


def label_frames(frames, data: Path, split: str, score: float) -> dict:
    """{label: {"ghosts": n, "other": n, "frames": [...frames holding only that label's ghosts]}}"""
    towns, out = {}, {k: {"ghosts": 0, "other": 0, "frames": []} for k in GROUND_CLASSES}
    for fr in frames:
        if fr.get("world_boxes") is None or fr.get("ego_pose") is None:
            raise ValueError(f"{fr['scenario']} frame {fr['frame']}: no world state in the saved predictions "
                             "(simulated data writes world_state.json; re-run the eval with --save-predictions)")
        if fr["scenario"] not in towns:
            towns[fr["scenario"]] = town_of(data / split / fr["scenario"])
        town, layout = towns[fr["scenario"]]
        pb = np.asarray(fr["pred_boxes"], np.float64).reshape(-1, 7)
        ps = np.asarray(fr["pred_scores"], np.float64).reshape(-1)
        pose = np.asarray(fr["ego_pose"], np.float64)
        lab = ground_class(town, layout, pb[:, :2] @ pose[:2, :2].T + pose[:2, 3])
        ghost = frame_ghosts(pb, ps, fr["world_boxes"], score)
        for k in GROUND_CLASSES:
            m = lab == k
            out[k]["ghosts"] += int((m & ghost).sum())
            out[k]["other"] += int((m & ~ghost & (ps >= score)).sum())
            out[k]["frames"].append({**fr, "pred_boxes": pb[m & ghost], "pred_scores": ps[m & ghost]})
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="an evaluation folder written with --save-predictions")
    ap.add_argument("--data", required=True, type=Path, help="the simulated dataset root it was evaluated on")
    ap.add_argument("--split", default="test")
    ap.add_argument("--setting", default="async", choices=["sync", "async"])
    ap.add_argument("--score", type=float, default=0.2, help="the report's score threshold")
    ap.add_argument("--json", type=Path, help="also write the table here")
    a = ap.parse_args()
    frames = load_predictions(f"{a.run}/predictions/{a.setting}")["frames"]
    res = label_frames(frames, a.data, a.split, a.score)
    n = len(frames)
    table = {}
    print(f"{a.run} ({a.setting}, {n} frames, score >= {a.score}): per frame")
    print(f"{'ground':12s} {'ghosts':>7s} {'other':>7s} {'mean frames':>12s}")
    for k, v in res.items():
        gc = ghost_counts(v["frames"], a.score) or {}
        tracks = sum(x["tracks"] for x in gc.values())
        mean = v["ghosts"] / tracks if tracks else 0.0
        table[k] = {"ghosts_per_frame": v["ghosts"] / n, "other_per_frame": v["other"] / n, "mean_frames": mean}
        print(f"{k:12s} {v['ghosts'] / n:7.2f} {v['other'] / n:7.2f} {mean:12.1f}")
    if a.json:
        a.json.write_text(json.dumps({"run": str(a.run), "setting": a.setting, "frames": n, "ground": table}, indent=1))


if __name__ == "__main__":
    main()
