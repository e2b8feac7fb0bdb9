import dataclasses
import filecmp

import numpy as np
import pytest
import yaml

from world4v2x.config import DataConfig, WildConfig
from world4v2x.data import CoopDataset, index_split, load_meta, load_points
from world4v2x.geometry import vehicles_to_boxes
from world4v2x.sim import PRESETS, simulate_dataset, simulate_scenario
from world4v2x.sim.lidar import LidarSpec, cast

WIDE = DataConfig(eval_range=[-200, -200, -5, 200, 200, 5])


def test_read_back_by_the_data_layer(tiny_data):
    for split in ("train", "validate", "test"):
        ds = CoopDataset(WIDE, WildConfig(setting="async"), split, root=tiny_data)
        for scn, t, ego in ds.stream():
            s = ds.sample(scn, t, ego)
            assert s.agents[0].agent_id == ego >= 0 and all(len(a.points) > 100 for a in s.agents)
    scns = [s for sp in ("train", "validate", "test") for s in index_split(tiny_data, sp)]
    for scn in scns:
        stems = [int(x) for x in scn.stems]
        assert all(len(x) == 6 for x in scn.stems) and np.all(np.diff(stems) == 2)
        assert (scn.path / "data_protocol.yaml").is_file()
        for a in scn.agents:
            meta = yaml.safe_load(scn.frame_path(a, 0, ".yaml").read_text())
            assert meta["RSU"] == (a < 0)
            for key in ("lidar_pose", "true_ego_pos", "predicted_ego_pos", "ego_speed", "plan_trajectory", "vehicles", "camera0"):
                assert key in meta
            assert not set(meta["vehicles"]) & set(scn.agents)  # CAVs are not listed
    assert any(scn.rsus for scn in scns) and all(r < 0 for scn in scns for r in scn.rsus)


def _box_contains(points, box, tol):
    c, s = np.cos(-box[6]), np.sin(-box[6])
    dx, dy = points[:, 0] - box[0], points[:, 1] - box[1]
    lx, ly = c * dx - s * dy, s * dx + c * dy
    return (np.abs(lx) <= box[3] / 2 + tol) & (np.abs(ly) <= box[4] / 2 + tol) & (np.abs(points[:, 2] - box[2]) <= box[5] / 2 + tol)


def test_points_of_hit_vehicles_lie_in_their_boxes(tmp_path):
    p = PRESETS["tiny"]
    clean = dataclasses.replace(p, lidar=dataclasses.replace(p.lidar, range_noise=0.0, patch_noise=0.0),
                                rsu_lidar=dataclasses.replace(p.rsu_lidar, range_noise=0.0, patch_noise=0.0))
    simulate_scenario(clean, tmp_path, "train", 1, 5, 3)
    (scn,) = index_split(tmp_path, "train")
    checked = 0
    for a in scn.agents:
        for t in range(len(scn)):
            meta = load_meta(scn.frame_path(a, t, ".yaml"))
            pts = load_points(scn.frame_path(a, t, ".pcd"))
            boxes, ids = vehicles_to_boxes(meta["vehicles"], meta["lidar_pose"])
            for b in boxes:
                near = _box_contains(pts, b, 0.3) & (pts[:, 2] > b[2] - b[5] / 2 + 0.05)
                inside = _box_contains(pts, b, 1e-3)
                assert near.sum() > 0  # listed -> hit at least once by this agent
                assert (inside | ~near).all()  # every return on the vehicle lies in its box
                checked += 1
    assert checked > 5


def test_fully_hidden_vehicle_gets_no_hits():
    spec = LidarSpec(channels=16, fov_up=2, fov_down=-25, max_range=60, azimuth_steps=720, dropout=0.0)
    boxes = np.array([
        [10.0, 0.0, 1.6 - 1.9, 8.0, 2.6, 3.2, 0.0],  # a truck ahead
        [20.0, 0.0, 0.75 - 1.9, 4.0, 1.8, 1.5, 0.0],  # a car right behind it
        [20.0, 10.0, 0.75 - 1.9, 4.0, 1.8, 1.5, 0.3],  # a visible car
    ])
    depth, hit = cast(spec, spec.directions(), 1.9, boxes, np.array([1, 2, 3]))
    ids = set(np.unique(hit).tolist())
    assert 1 in ids and 3 in ids and 2 not in ids
    assert -1 in ids  # ground returns
    ground = depth[hit == -1]
    dirs = spec.directions()[hit == -1]
    np.testing.assert_allclose(ground * dirs[:, 2], -1.9, atol=1e-9)


def test_directional_roadside_lidar_faces_its_intersection(tmp_path):
    p = PRESETS["tiny"]
    with pytest.raises(ValueError, match="azimuth_fov"):
        dataclasses.replace(p.rsu_lidar, azimuth_fov=0.0)
    directional = dataclasses.replace(p, rsu_lidar=dataclasses.replace(p.rsu_lidar, azimuth_fov=100.0))
    simulate_scenario(directional, tmp_path / "d", "test", 0, 11, 2)
    simulate_scenario(p, tmp_path / "s", "test", 0, 11, 2)
    (scn,) = index_split(tmp_path / "d", "test")
    (spin,) = index_split(tmp_path / "s", "test")
    protocol = yaml.safe_load((scn.path / "data_protocol.yaml").read_text())
    assert scn.rsus and protocol["simulator"]["rsu_lidar"]["azimuth_fov"] == 100.0
    cross = protocol["world"]["cross_roads_x"]
    for r in scn.rsus:
        meta = load_meta(scn.frame_path(r, 0, ".yaml"))
        x, y, _, _, yaw, _ = meta["lidar_pose"]
        cx = min(cross, key=lambda c: abs(c - x))
        # the sensor's x axis points at the centre of its intersection
        assert np.isclose(np.radians(yaw), np.arctan2(-y, cx - x), atol=1e-5)
        pts = load_points(scn.frame_path(r, 0, ".pcd"))
        az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
        assert len(pts) > 500 and np.abs(az).max() <= 50.0 + 1e-3
        full = load_points(spin.frame_path(r, 0, ".pcd"))
        assert len(pts) < 0.5 * len(full)  # the spinning one sees all around
    for a in scn.cavs:  # the vehicles' LiDARs are untouched
        assert scn.frame_path(a, 0, ".pcd").read_bytes() == spin.frame_path(a, 0, ".pcd").read_bytes()


def test_determinism(tmp_path):
    simulate_scenario(PRESETS["tiny"], tmp_path / "a", "test", 0, 11, 2)
    simulate_scenario(PRESETS["tiny"], tmp_path / "b", "test", 0, 11, 2)
    fa = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    fb = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert fa == fb and len(fa) > 4
    assert all(filecmp.cmp(tmp_path / "a" / f, tmp_path / "b" / f, shallow=False) for f in fa)
    simulate_scenario(PRESETS["tiny"], tmp_path / "c", "test", 0, 12, 2)
    other = sorted((tmp_path / "c").rglob("*.pcd"))[0].read_bytes()
    assert other != sorted((tmp_path / "a").rglob("*.pcd"))[0].read_bytes()


def test_presets_and_bad_arguments(tmp_path):
    assert {"tiny", "demo", "opv2v-like", "v2xset-like"} <= set(PRESETS)
    assert PRESETS["opv2v-like"].lidar.channels == 64 and PRESETS["opv2v-like"].lidar.max_range == 120
    assert PRESETS["v2xset-like"].lidar.channels == 32 and PRESETS["v2xset-like"].rsus[0] >= 1
    with pytest.raises(ValueError, match="unknown simulator preset"):
        simulate_dataset(tmp_path, "huge")
    with pytest.raises(ValueError, match="--frames"):
        simulate_dataset(tmp_path, "tiny", frames=0)


def test_town_of_regenerates_the_buildings_and_the_ground_of_each_scenario(urban, tmp_path):
    """The regenerated town is the one the LiDAR saw: every return above any vehicle's or pole's height
    lies on a regenerated building's footprint; every vehicle of the world state stands on a road or at
    the kerb, never inside a building or off-street; a scenario out of its split folder, or written
    with another seed, is refused by name."""
    import json
    import shutil

    import yaml

    from world4v2x.geometry import footprint_distance
    from world4v2x.geometry import pose_to_matrix, transform_points
    from world4v2x.io import read_pcd
    from world4v2x.sim.simulate import town_of
    from world4v2x.sim.town import ground_class

    scns = sorted(p for p in (urban / "test").iterdir() if p.is_dir())
    walls = labels = 0
    for scn in scns:
        town, layout = town_of(scn)
        assert len(town.buildings)
        agent = next(p for p in scn.iterdir() if p.is_dir() and not p.name.startswith("-"))
        stem = sorted(p.stem for p in agent.glob("*.pcd"))[0]
        meta = yaml.safe_load((agent / f"{stem}.yaml").read_text())
        pts = transform_points(read_pcd(agent / f"{stem}.pcd")[:, :3].astype(np.float64), pose_to_matrix(meta["lidar_pose"]))
        world = json.loads((scn / "world_state.json").read_text())["frames"][stem]
        xy = np.array([[e["location"][0] + e["center"][0], e["location"][1] + e["center"][1]] for e in world.values()])
        veh = np.array([[*p, 0, 2 * e["extent"][0], 2 * e["extent"][1], 0, np.radians(e["angle"][1])] for p, e in zip(xy, world.values())])
        # a return above the ground and off every vehicle hit a building (or a roadside pole)
        wall = pts[(pts[:, 2] > 0.5) & (footprint_distance(pts[:, :2], veh).min(axis=1) > 0.5)]
        far = footprint_distance(wall[:, :2], town.buildings).min(axis=1)
        walls += len(wall)
        assert np.mean(far < 0.5) > 0.99, np.sort(far)[-5:]  # the rest: returns on the roadside poles
        lab = ground_class(town, layout, xy)
        labels += len(lab)
        assert set(lab) <= {"road", "kerb"}, dict(zip(world, lab))
    assert walls > 1000 and labels > 50
    stray = tmp_path / "elsewhere" / scns[0].name
    shutil.copytree(scns[0], stray)
    with pytest.raises(ValueError, match="expected a split folder"):
        town_of(stray)
    other = tmp_path / "test" / scns[0].name
    shutil.copytree(scns[0], other)
    proto = yaml.safe_load((other / "data_protocol.yaml").read_text())
    proto["world"]["seed"] += 1
    (other / "data_protocol.yaml").write_text(yaml.safe_dump(proto))
    with pytest.raises(ValueError, match="cross_roads_x"):
        town_of(other)
    with pytest.raises(FileNotFoundError, match="data_protocol.yaml"):
        town_of(tmp_path)
