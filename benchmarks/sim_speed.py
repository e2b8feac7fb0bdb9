"""Simulator speed: agent-frames per second per preset (ray casting + writing), one process.

    python benchmarks/sim_speed.py --json bench_out/sim_speed.json
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--presets", default="tiny,demo,opv2v-like,v2xset-like")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    from world4v2x.sim import PRESETS, simulate_scenario
    from world4v2x.sim.lidar import cast

    res = {}
    for name in a.presets.split(","):
        p = PRESETS[name]
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            info = simulate_scenario(p, Path(tmp), "train", 0, 0, a.frames)
            dt = time.perf_counter() - t0
        agent_frames = info["agents"] * info["frames"]
        # ray casting alone for one 4-agent frame at this preset's LiDAR (the simulator's hot loop)
        rng = np.random.default_rng(0)
        boxes = np.c_[rng.uniform(-60, 60, (60, 2)), np.full(60, -1.1), rng.uniform(4, 5, 60), rng.uniform(1.8, 2.1, 60),
                      np.full(60, 1.6), rng.uniform(-np.pi, np.pi, 60)]
        dirs = p.lidar.directions()
        t0 = time.perf_counter()
        for _ in range(4):
            cast(p.lidar, dirs, 1.9, boxes, np.arange(60))
        cast4 = time.perf_counter() - t0
        res[name] = {"agent_frames_per_s": agent_frames / dt, "scenario_frames_per_s": info["frames"] / dt,
                     "agents": info["agents"], "points_per_agent_frame": info["points"] / agent_frames,
                     "channels": p.lidar.channels, "raycast_4_agents_60_vehicles_s": cast4}
    print("| preset | channels | agents | points/agent-frame | agent-frames/s (cast + write) | ray cast, 4 agents x 60 boxes |")
    print("|---|---|---|---|---|---|")
    for n, r in res.items():
        print(f"| {n} | {r['channels']} | {r['agents']} | {r['points_per_agent_frame']:.0f} | {r['agent_frames_per_s']:.1f} | "
              f"{1000 * r['raycast_4_agents_60_vehicles_s']:.0f} ms |")
    write_json(a.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
