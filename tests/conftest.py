"""Shared fixtures: the fixture folder, a tiny simulated dataset, a hand-written dataset helper."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))

# ../shared/fixtures beside the checkout (CI lays shared/ there too, read-only)
FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures"


@pytest.fixture(scope="session")
def fixtures() -> Path:
    if not FIXTURES.is_dir():
        pytest.fail(f"fixtures folder not found at {FIXTURES}")
    return FIXTURES


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """The simulator's `tiny` preset (seconds to make), shared by the whole session."""
    from world4v2x.sim import simulate_dataset

    root = tmp_path_factory.mktemp("tiny")
    simulate_dataset(root, "tiny", seed=3, progress=False)
    return root


def write_frame(folder: Path, stem: str, pose, vehicles: dict, points: np.ndarray, rsu: bool = False) -> None:
    """Writes one agent-frame in the exact OPV2V layout (ASCII PCD via our Open3D-layout writer)."""
    from world4v2x.io import write_pcd

    folder.mkdir(parents=True, exist_ok=True)
    meta = {"lidar_pose": [float(v) for v in pose], "ego_speed": 10.0, "true_ego_pos": [float(v) for v in pose],
            "predicted_ego_pos": [float(v) for v in pose], "plan_trajectory": [], "vehicles": vehicles, "RSU": rsu}
    (folder / f"{stem}.yaml").write_text(yaml.safe_dump(meta))
    write_pcd(folder / f"{stem}.pcd", points)


def vehicle(x, y, yaw_deg=0.0, ext=(2.2, 1.0, 0.75)):
    return {"location": [float(x), float(y), 0.0], "center": [0.0, 0.0, float(ext[2])], "angle": [0.0, float(yaw_deg), 0.0],
            "extent": [float(e) for e in ext], "speed": 0.0}


@pytest.fixture
def handmade(tmp_path) -> Path:
    """A 6-frame scenario: CAVs 10 (ego at test) and 20, RSU -1, a far CAV 30 (out of range).

    Each agent at x = 10 * t along +x (CAV 20 sits 20 m ahead, the RSU at (0, 30), CAV 30 at 500 m).
    Vehicle 100 is seen by CAV 10, vehicle 200 by CAV 20 only.
    """
    root = tmp_path / "ds"
    scn = root / "test" / "2021_08_22_21_41_24"
    scn.mkdir(parents=True)
    (scn / "data_protocol.yaml").write_text("world: {}\n")
    rng = np.random.default_rng(0)
    for t in range(6):
        stem = f"{68 + 2 * t:06d}"
        x0 = 10.0 * t
        pts = np.c_[rng.uniform(-30, 30, (500, 3)), rng.uniform(0, 1, 500)].astype(np.float32)
        pts[:5, :2] = [[0.5, 0.2], [1.0, -0.5], [2.0, 0.0], [-1.0, 1.0], [0.0, 0.0]]  # own body returns
        write_frame(scn / "10", stem, [x0, 0, 1.9, 0, 0, 0], {100: vehicle(x0 + 15, 3)}, pts)
        write_frame(scn / "20", stem, [x0 + 20, 0, 1.9, 0, 0, 0], {200: vehicle(x0 + 35, -3), 100: vehicle(x0 + 15, 3)}, pts)
        write_frame(scn / "-1", stem, [0, 30, 4.5, 0, 0, 0], {}, pts, rsu=True)
        write_frame(scn / "30", stem, [x0 + 500, 0, 1.9, 0, 0, 0], {300: vehicle(x0 + 505, 0)}, pts)
    return root


@pytest.fixture(scope="session")
def urban(tmp_path_factory):
    """Four test scenarios of the urban preset (12 frames each, seconds to write)."""
    from world4v2x.sim import simulate_dataset

    root = tmp_path_factory.mktemp("urban")
    simulate_dataset(root, "urban", scenarios=16, frames=12, seed=4, progress=False, splits=["test"])  # test: 16 // 4
    return root
