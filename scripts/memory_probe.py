"""Where the memory of a hidden car goes, on simulated data: per vehicle-frame, the model's maps at
the vehicle's centre cell, by visibility class, occlusion age and motion.

Each scenario is streamed as evaluation streams it (memory reset at its start, carried frame to
frame). At the BEV cell of every in-range vehicle (``data.gt: all``: its class and its ``gt_age``,
frames since a member agent last hit it) it reads, in the order the frame computes them: |X^|
(the fused current map, mean over channels), |h| (the belief), g (Phi's gate, mean over channels:
the share of h taken from the history-consistent branch rather than from X^), |H| (the top ConvGRU
state), M^ (the observability that mixes CDR's two predictions, eq. 7), |F| (the refined map the
head sees, fed to the next frame's Phi unless ``model.tce.feedback`` feeds X^) and the heatmap
score (the best of the 3 x 3 cells around the cell), and O^ (the measured observability the
memory's gates read, with `model.tce.observed_gates` only; beside it Fr^, the free space they read with
`model.tce.free_space`, and R^, where a car-height return lay lately and nobody sees now, with
`model.tce.evidence_frames`); the same at 20 random cells per frame at
least 5 m from every vehicle ("empty ground"). Parked: the world state's speed under 1 km/h.
Beside the medians, each vehicle group's recall@0.5: the share of its vehicles matched at IoU 0.5
by the boxes evaluation reports (the checkpoint's post-processing, its evidence gate included;
the greedy matching of the AP). Prints the table; ``--json`` writes it.

    python scripts/memory_probe.py checkpoints/urban/world4v2x.pt --data data/urban [--split test]
        [--scenarios NAME ...] [--setting async] [--json FILE] [key=value ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from world4v2x.data import CoopDataset
from world4v2x.data.dataset import AGE_BINS, GT_CLASSES, age_bin_index, age_bin_label
from world4v2x.engine.evaluate import run_stream, wild_for
from world4v2x.engine.inference import load_trained
from world4v2x.eval.ap import match_frame

MAPS = ("heat", "|X^|", "|h|", "g", "|H|", "M^", "|F|")
OBSERVED = "O^"  # read beside them where the memory's gates read it (model.tce.observed_gates)
FREE = "Fr^"  # and the free space beside it (model.tce.free_space)
RECENT = "R^"  # and where a car-high return lay lately and nobody sees now (model.tce.evidence_frames)


def cell_values(maps: dict, lidar_range, x: float, y: float) -> list | None:
    """The ``maps`` (``MAPS`` first, the heatmap first of them) at the BEV cell of (x, y) (ego
    frame), None outside the grid."""
    h, w = maps["M^"].shape
    ix = int(np.floor((x - lidar_range[0]) / (lidar_range[3] - lidar_range[0]) * w))
    iy = int(np.floor((y - lidar_range[1]) / (lidar_range[4] - lidar_range[1]) * h))
    if not (0 <= ix < w and 0 <= iy < h):
        return None
    heat = maps["heat"][max(0, iy - 1):iy + 2, max(0, ix - 1):ix + 2].max()
    return [float(heat)] + [float(v[iy, ix]) for k, v in maps.items() if k != "heat"]


def probe(checkpoint, data, split: str = "test", scenarios=None, setting: str = "async", overrides=()) -> dict:
    """{group: {"n": count, map: median, "recall@0.5": share}} over the scenarios (all of the
    split when None); ``overrides``: what ``eval`` accepts on a checkpoint (post.*, ...)."""
    model, cfg, _ = load_trained(checkpoint, ["data.gt=all", *overrides], str(data))
    if model.tce is None:
        raise ValueError(f"{checkpoint}: a model without memory (no TCE) has no belief to probe")
    wild = wild_for(cfg, setting)
    base = CoopDataset(cfg.data, wild, split)
    vis, occ = GT_CLASSES.index("visible"), GT_CLASSES.index("occluded_recent")
    r = cfg.data.lidar_range
    names = MAPS + ((OBSERVED,) if cfg.model.tce.observed_gates else ()) + ((FREE,) if cfg.model.tce.free_space else ()) \
        + ((RECENT,) if cfg.model.tce.evidence_frames else ())
    groups: dict[str, list] = {}
    seen = {}  # Phi's gate of the frame, caught where the model computes it
    worlds = {}
    for scn in [base.find_scenario(s) for s in scenarios] if scenarios else base.scenarios:
        worlds[scn.name] = (scn, base.world_state(scn))  # data.gt=all: the dataset refuses a split without one

    def read(fin, out, boxes, scores):  # run_stream's per-frame hook: the maps at every vehicle's cell
        scn, world = worlds[fin.scenario]
        _, _, gt_of = match_frame(boxes, scores, fin.gt_boxes, (0.5,), return_gt=True)
        found = set(gt_of[0][gt_of[0] >= 0].tolist())
        maps = {"heat": torch.sigmoid(out.maps["heatmap"][0, 0]), "|X^|": out.x_hat[0].abs().mean(0),
                "|h|": out.belief[0].abs().mean(0), "g": seen["g"][0].float().mean(0),
                "|H|": out.state.hidden[-1][0].abs().mean(0), "M^": out.m_hat[0, 0],
                "|F|": out.recon[0].abs().mean(0)}
        if OBSERVED in names:
            maps[OBSERVED] = seen[OBSERVED][0, 0]
        if FREE in names:
            maps[FREE] = seen[OBSERVED][0, 1]
        if RECENT in names:
            maps[RECENT] = seen[OBSERVED][0, -1]
        maps = {k: v.float().cpu().numpy() for k, v in maps.items()}
        now = world["frames"][scn.stems[fin.frame]]
        bins = age_bin_index(fin.gt_age)
        for j, (box, gid, c, k) in enumerate(zip(fin.gt_boxes, fin.gt_ids, fin.gt_class, bins)):
            if c not in (vis, occ):
                continue
            v = cell_values(maps, r, box[0], box[1])
            if v is None:
                continue
            motion = "parked" if float(now[str(int(gid))]["speed"]) < 1.0 else "moving"
            name = f"visible {motion}" if c == vis else f"occluded_recent {motion} {age_bin_label(*AGE_BINS[k])}"
            groups.setdefault(name, []).append(v + [float(j in found)])
        rng = np.random.default_rng(fin.seed)
        for _ in range(20):
            x, y = rng.uniform(r[0], r[3]), rng.uniform(r[1], r[4])
            if len(fin.gt_boxes) and np.hypot(fin.gt_boxes[:, 0] - x, fin.gt_boxes[:, 1] - y).min() < 5.0:
                continue
            v = cell_values(maps, r, x, y)
            if v is not None:
                groups.setdefault("empty ground", []).append(v)

    def caught(mod, args, out):  # Phi's gate for Phi's inputs, and O^ where the gates read it
        seen["g"] = mod.gate_of(*args)
        seen[OBSERVED] = args[3]

    hook = model.tce.phi.register_forward_hook(caught)
    try:
        run_stream(model, cfg, split, wild, progress=False, keep_outputs=read, scenarios=list(worlds))
    finally:
        hook.remove()
    out = {}
    nm = len(names)

    def order(name):  # empty ground, the visible, then the hidden by motion and age
        bin_of = {age_bin_label(*b): i for i, b in enumerate(AGE_BINS)}
        return (name.startswith("occluded"), name.startswith("visible"), name.split(" ")[1] if " " in name else "",
                bin_of.get(name.split(" ")[-1], -1))

    for k, v in sorted(groups.items(), key=lambda kv: order(kv[0])):
        v = np.asarray(v)
        out[k] = {"n": len(v), **dict(zip(names, np.median(v[:, :nm], axis=0).round(4).tolist()))}
        if v.shape[1] > nm:
            out[k]["recall@0.5"] = round(float(v[:, nm].mean()), 4)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--scenarios", nargs="*")
    ap.add_argument("--setting", default="async", choices=["sync", "async"])
    ap.add_argument("--json", type=Path)
    ap.add_argument("overrides", nargs="*", help="key=value, as eval takes them (post.evidence_frames=20)")
    a = ap.parse_args(argv)
    res = probe(a.checkpoint, a.data, a.split, a.scenarios, a.setting, a.overrides)
    names = [k for k in MAPS + (OBSERVED, FREE, RECENT) if k in next(iter(res.values()), {})]
    print(f"{'group (medians at the centre cell)':40s} {'n':>5s} " + " ".join(f"{k:>6s}" for k in names) + "  recall@0.5")
    for k, v in res.items():
        rec = f"  {100 * v['recall@0.5']:9.1f} %" if "recall@0.5" in v else ""
        print(f"{k:40s} {v['n']:5d} " + " ".join(f"{v[m]:6.3f}" for m in names) + rec)
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
