"""Loader throughput: PCD parse speed and cooperative samples per second, from ASCII and from the cache.

    python benchmarks/data_loading.py --json bench_out/data_loading.json

Writes a scenario of 5 agents x F frames with about 100k points per agent (the OPV2V scale) in
the exact dataset layout, then measures (1) ASCII and binary PCD parsing in points per second,
(2) ``CoopDataset.sample`` + voxelisation per second from ASCII PCD, (3) the same after
``prepare`` (binary cache).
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
import yaml


def make_dataset(root: Path, frames: int, points: int) -> None:
    from world4v2x.io import write_pcd

    scn = root / "test" / "2021_08_22_21_41_24"
    rng = np.random.default_rng(0)
    for a in range(5):
        d = scn / str(100 + a)
        d.mkdir(parents=True)
        for t in range(frames):
            stem = f"{68 + 2 * t:06d}"
            r = rng.uniform(3, 100, points)
            az = rng.uniform(-np.pi, np.pi, points)
            pts = np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(-2, 1, points), rng.uniform(0, 1, points)], 1)
            write_pcd(d / f"{stem}.pcd", pts.astype(np.float32))
            veh = {int(1000 + k): {"location": [float(x), float(y), 0.0], "center": [0, 0, 0.75], "angle": [0, 0, 0],
                                   "extent": [2.2, 1.0, 0.75], "speed": 0} for k, (x, y) in enumerate(rng.uniform(-40, 40, (30, 2)))}
            meta = {"lidar_pose": [10.0 * a, 0, 1.9, 0, 0, 0], "vehicles": veh, "ego_speed": 0.0, "true_ego_pos": [0] * 6,
                    "predicted_ego_pos": [0] * 6, "plan_trajectory": [], "RSU": False}
            (d / f"{stem}.yaml").write_text(yaml.safe_dump(meta))


def samples_per_second(root: Path, cfg) -> float:
    from world4v2x.data import CoopDataset, StreamDataset

    ds = StreamDataset(CoopDataset(cfg.data, cfg.wild, "test", root=root), cfg)
    t0 = time.perf_counter()
    for i in range(len(ds)):
        ds[i]
    return len(ds) / (time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    from world4v2x.config import load_config
    from world4v2x.data import prepare_cache
    from world4v2x.io import read_pcd, write_pcd

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        make_dataset(root, a.frames, a.points)
        pcds = sorted(root.rglob("*.pcd"))
        t0 = time.perf_counter()
        n = sum(len(read_pcd(p)) for p in pcds)
        ascii_pps = n / (time.perf_counter() - t0)
        binp = root / "b.pcd"
        write_pcd(binp, read_pcd(pcds[0]), binary=True)
        t0 = time.perf_counter()
        for _ in range(10):
            read_pcd(binp)
        bin_pps = 10 * a.points / (time.perf_counter() - t0)
        cfg = load_config("opv2v", [f"data.root={root}", "data.eval_range=[-140, -40, -3, 140, 40, 1]"])
        cfg.data.use_cache = False
        ascii_sps = samples_per_second(root, cfg)
        t0 = time.perf_counter()
        prepare_cache(root, progress=False)
        prep_s = time.perf_counter() - t0
        cfg.data.use_cache = True
        cache_sps = samples_per_second(root, cfg)
    res = {"points_per_agent": a.points, "agents": 5, "frames": a.frames,
           "pcd_ascii_points_per_s": ascii_pps, "pcd_binary_points_per_s": bin_pps,
           "samples_per_s_ascii": ascii_sps, "samples_per_s_cache": cache_sps, "prepare_s_per_agent_frame": prep_s / (5 * a.frames)}
    print("| measure | value |\n|---|---|")
    print(f"| ASCII PCD parse | {ascii_pps / 1e6:.2f} M points/s |")
    print(f"| binary PCD parse | {bin_pps / 1e6:.1f} M points/s |")
    print(f"| 5-agent sample + voxelise, from ASCII PCD | {ascii_sps:.2f} samples/s |")
    print(f"| 5-agent sample + voxelise, from the cache | {cache_sps:.2f} samples/s |")
    write_json(a.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
