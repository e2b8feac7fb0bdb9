"""Where the ghosts lie: in space a LiDAR ray of the frame saw through, or out of every ray's reach.

For each reported detection (score >= the threshold) of a saved evaluation, the share of its
footprint (the inner 80 % of its length and width) that is *observed free*: a ray of the frame
crossed the cell at car height (0.3-1.4 m above the ground), stopping 0.6 m short of its return.
Two maps: the ego's current cloud alone, and every member's cloud (in async the others' are
delayed). Prints the shares for the ghosts and for the other detections, and AP and ghosts per
frame after dropping the detections whose footprint is observed free beyond a share.

    world4v2x eval CKPT --data data/demo --setting async --save-predictions --out runs/x
    python scripts/ghosts_free_space.py runs/x --data data/demo --setting async
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from world4v2x.config import load_config
from world4v2x.data.dataset import CoopDataset
from world4v2x.eval.ap import evaluate
from world4v2x.eval.evidence import footprint_points, grid_index
from world4v2x.eval.ghosts import frame_ghosts, ghost_counts
from world4v2x.eval.predictions import load_predictions
from world4v2x.geometry import relative_transform, transform_points

CELL = 0.4
CAR_HEIGHT = (0.3, 1.4)
SENSOR_HEIGHT = {False: 1.9, True: 4.5}  # CAV, RSU (the simulator's mounts)


def free_map(origin, points, sensor_h, extent):
    """(H, W) bool over ``extent`` (x0, y0, x1, y1; ego frame): cells a ray from ``origin`` to one
    of ``points`` (N, 3) crossed at car height."""
    x0, y0, x1, y1 = extent
    w, h = int((x1 - x0) / CELL), int((y1 - y0) / CELL)
    free = np.zeros((h, w), bool)
    d = points - origin
    rho = np.hypot(d[:, 0], d[:, 1])
    d, rho = d[rho > 1.0], rho[rho > 1.0]
    f = np.arange(0.0, 1.0, 0.01)[None, :]  # fractions of the way along each ray
    for a in range(0, len(d), 4000):
        dd, rr = d[a:a + 4000], rho[a:a + 4000, None]
        z = sensor_h + dd[:, 2:3] * f
        ix = ((origin[0] + dd[:, 0:1] * f - x0) / CELL).astype(int)
        iy = ((origin[1] + dd[:, 1:2] * f - y0) / CELL).astype(int)
        m = (f < 1.0 - 0.6 / rr) & (z > CAR_HEIGHT[0]) & (z < CAR_HEIGHT[1]) & (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        free[iy[m], ix[m]] = True
    return free


def free_share(free, box, extent):
    """Share of the box's inner footprint (80 % of its length and width) in free cells."""
    x, y = footprint_points(box)
    ix, iy, ok = grid_index(x[0], y[0], extent[:2], (CELL, CELL), free.shape)
    return float(free[iy[ok], ix[ok]].mean()) if ok.any() else 0.0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="an evaluation folder written with --save-predictions")
    ap.add_argument("--data", required=True, help="the dataset root it was evaluated on")
    ap.add_argument("--setting", default="async", choices=["sync", "async"])
    ap.add_argument("--config", default="demo")
    ap.add_argument("--score", type=float, default=0.2, help="the report's score threshold")
    a = ap.parse_args()
    run = load_predictions(f"{a.run}/predictions/{a.setting}")
    cfg = load_config(a.config, [f"data.root={a.data}"])
    r = cfg.data.lidar_range
    extent = (r[0], r[1], r[3], r[4])
    ds = CoopDataset(cfg.data, dataclasses.replace(cfg.wild, setting=a.setting), "test")
    scns = {s.name: s for s in ds.scenarios}
    shares = {"ghost": [], "other": []}
    rules = {"none": None, "ego > 0.5": (0, 0.5), "ego > 0.3": (0, 0.3), "all > 0.5": (1, 0.5)}
    kept = {k: [] for k in rules}
    for fr in run["frames"]:
        s = ds.sample(scns[fr["scenario"]], fr["frame"], fr["ego_id"])
        ego_pose, maps = s.agents[0].pose, []
        for agent in s.agents:
            if not len(agent.points):
                continue
            t = relative_transform(agent.pose, ego_pose)
            maps.append(free_map(transform_points(np.zeros((1, 3)), t)[0],
                                 transform_points(agent.points[:, :3].astype(np.float64), t), SENSOR_HEIGHT[agent.is_rsu], extent))
        h, w = int((extent[3] - extent[1]) / CELL), int((extent[2] - extent[0]) / CELL)
        ego_free = maps[0] if maps and len(s.agents[0].points) else np.zeros((h, w), bool)
        all_free = np.logical_or.reduce(maps) if maps else ego_free
        pb = np.asarray(fr["pred_boxes"], np.float64).reshape(-1, 7)
        ps = np.asarray(fr["pred_scores"], np.float64).reshape(-1)
        sh = np.array([[free_share(ego_free, b, extent), free_share(all_free, b, extent)] for b in pb]).reshape(-1, 2)
        ghost = frame_ghosts(pb, ps, fr["world_boxes"], a.score)
        for i in np.nonzero(ps >= a.score)[0]:
            shares["ghost" if ghost[i] else "other"].append(sh[i])
        for name, rule in rules.items():
            m = np.ones(len(pb), bool) if rule is None else sh[:, rule[0]] <= rule[1]
            kept[name].append({**{k: fr[k] for k in ("scenario", "frame", "gt_boxes", "world_boxes", "ego_pose")},
                               "dc_boxes": fr.get("dc_boxes"), "pred_boxes": pb[m], "pred_scores": ps[m]})
    for k, v in shares.items():
        v = np.array(v).reshape(-1, 2)
        if len(v):
            print(f"{k}: {len(v)} detections; footprint more than half observed free: ego's cloud {100 * (v[:, 0] > 0.5).mean():.0f} %, "
                  f"every member's {100 * (v[:, 1] > 0.5).mean():.0f} %")
    for name, frames in kept.items():
        res = evaluate(frames)["ap"]
        gc = ghost_counts(frames, a.score)
        g = sum(x["ghosts"] for x in gc.values()) / sum(x["frames"] for x in gc.values())
        print(f"drop free share {name}: AP@0.5 {100 * res['0.5']['global']:.2f} ({100 * res['0.5']['local']:.2f}), "
              f"AP@0.7 {100 * res['0.7']['global']:.2f} ({100 * res['0.7']['local']:.2f}), ghosts/frame {g:.2f}")


if __name__ == "__main__":
    main()
