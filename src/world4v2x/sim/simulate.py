"""Writes OPV2V/V2XSet-format datasets from the CARLA-free simulator (DESIGN.md sec. 6).

``<out>/{train,validate,test}/<YYYY_MM_DD_HH_MM_SS>/{data_protocol.yaml, <agent>/<stem>.pcd|yaml}``
with CARLA-like positive ids for vehicles, negative ids for roadside units, 6-digit stems
stepping by 2 at 10 Hz and every key the real frame yaml has.
"""

from __future__ import annotations

import datetime as _dt
import logging
import os
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import yaml

from ..io import write_pcd
from ..io.world_state import write_world_state
from .lidar import LidarSpec, cast
from .town import DT, URBAN_VEHICLE_TYPES, VEHICLE_TYPES, Layout, Town, Traffic, make_patches, make_town, spawn_traffic, step_traffic

log = logging.getLogger(__name__)

_Dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
CAV_LIDAR_HEIGHT = 1.9
RSU_LIDAR_HEIGHT = 4.5


@dataclass
class SimPreset:
    """Everything a preset fixes; written into each scenario's data_protocol.yaml."""

    name: str
    lidar: LidarSpec
    rsu_lidar: LidarSpec
    scenarios: dict = field(default_factory=lambda: {"train": 4, "validate": 1, "test": 1})
    frames: int = 40
    cavs: tuple = (2, 3)  # min, max
    rsus: tuple = (0, 0)
    half_length: float = 150.0
    moving: tuple = (25, 40)
    parked: tuple = (6, 12)
    patches: tuple = (1, 3)
    warmup_steps: int = 30
    layout: Layout = field(default_factory=Layout)
    vehicle_types: tuple = tuple(VEHICLE_TYPES)


PRESETS = {
    "tiny": SimPreset(
        "tiny",
        LidarSpec(channels=16, fov_up=2, fov_down=-25, max_range=40, azimuth_steps=360),
        LidarSpec(channels=16, fov_up=0, fov_down=-30, max_range=40, azimuth_steps=360),
        scenarios={"train": 2, "validate": 1, "test": 1},
        frames=6, cavs=(2, 2), rsus=(1, 1), half_length=60, moving=(8, 10), parked=(2, 3),
        patches=(1, 1), warmup_steps=10,
    ),
    "demo": SimPreset(
        "demo",
        LidarSpec(channels=32, fov_up=2, fov_down=-25, max_range=70, azimuth_steps=720),
        LidarSpec(channels=32, fov_up=0, fov_down=-30, max_range=70, azimuth_steps=720),
        # test: >= 8 scenarios / 3,000 GT boxes and validation >= 3 scenarios, so that a gain can be
        # told from noise (paired bootstrap over scenarios) and best.pt means something
        scenarios={"train": 10, "validate": 3, "test": 8},
        frames=40, cavs=(2, 3), rsus=(0, 1), half_length=110, moving=(22, 32), parked=(6, 10),
        patches=(1, 3), warmup_steps=30,
    ),
    # built for occlusion: one lane per direction between continuous blocks at the kerb, every
    # town with intersections, parked vehicles along both kerbs, buses and trucks in the mix,
    # the ego and one more CAV, an RSU at an intersection corner in about half the towns, the demo
    # LiDAR. Scenarios of 8 s (80 frames; OPV2V's run longer still), so that most frames have a
    # full window of data.recent_frames behind them; train + validate hold about demo's frames
    # (7 x 80 = 560 against 13 x 40 = 520)
    "urban": SimPreset(
        "urban",
        LidarSpec(channels=32, fov_up=2, fov_down=-25, max_range=70, azimuth_steps=720),
        LidarSpec(channels=32, fov_up=0, fov_down=-30, max_range=70, azimuth_steps=720),
        scenarios={"train": 5, "validate": 2, "test": 8},
        frames=80, cavs=(2, 2), rsus=(0, 1), half_length=90, moving=(28, 36), parked=(10, 16),
        patches=(0, 1), warmup_steps=30,
        layout=Layout(kinds=(("intersection", 0.35), ("grid", 0.65)), lanes=1, setback=2.8, setback_jitter=0.8,
                      block_width=(8.0, 24.0), block_gap=(1.0, 4.0), block_prob=0.95, height=(8.0, 30.0),
                      cross_prob=0.95, cross_gap=(1.0, 4.0), parked_gap=1.5, corner_clear=1.0),
        vehicle_types=tuple(URBAN_VEHICLE_TYPES),
    ),
    "opv2v-like": SimPreset(
        "opv2v-like",
        LidarSpec(channels=64, fov_up=2, fov_down=-25, max_range=120, azimuth_steps=1024),
        LidarSpec(channels=64, fov_up=2, fov_down=-25, max_range=120, azimuth_steps=1024),
        scenarios={"train": 6, "validate": 2, "test": 2},
        frames=60, cavs=(2, 5), rsus=(0, 0), half_length=180, moving=(35, 55), parked=(8, 14),
        patches=(1, 3),
    ),
    "v2xset-like": SimPreset(
        "v2xset-like",
        LidarSpec(channels=32, fov_up=2, fov_down=-25, max_range=120, azimuth_steps=1024),
        LidarSpec(channels=32, fov_up=0, fov_down=-30, max_range=120, azimuth_steps=1024),
        scenarios={"train": 6, "validate": 2, "test": 2},
        frames=60, cavs=(2, 4), rsus=(1, 2), half_length=180, moving=(35, 55), parked=(8, 14),
        patches=(1, 3),
    ),
}


def _camera_block(pose6):
    """Camera entries shaped like the real dumps (front, right, left, back); not used downstream."""
    out = {}
    intr = [[335.639852470912, 0.0, 400.0], [0.0, 335.639852470912, 300.0], [0.0, 0.0, 1.0]]
    for k, (fx, fy, yaw) in enumerate([(2.5, 0.0, 0.0), (0.0, 0.3, 100.0), (0.0, -0.3, -100.0), (-2.0, 0.0, 180.0)]):
        c = [float(pose6[0] + fx), float(pose6[1] + fy), 1.04, 0.0, float(pose6[4] + yaw), 0.0]
        ext = np.eye(4)
        ext[:3, 3] = [fx, fy, -0.9]
        out[f"camera{k}"] = {"cords": c, "extrinsic": ext.tolist(), "intrinsic": intr}
    return out


def _vehicle_entry(tr: Traffic, i: int) -> dict:
    yaw = float(np.degrees(tr.yaw[i]))
    fwd = 0.05  # the bounding box sits slightly ahead of the actor origin, as in CARLA
    c = [fwd * float(np.cos(tr.yaw[i])), fwd * float(np.sin(tr.yaw[i])), float(tr.half[i, 2])]
    return {
        "angle": [0.0, round(yaw, 4), 0.0],
        "center": [round(c[0], 5), round(c[1], 5), round(c[2], 4)],
        "extent": [round(float(v), 4) for v in tr.half[i]],
        # location + center (world axes) is the box centre (tr.x, tr.y, half height)
        "location": [round(float(tr.x[i]) - c[0], 5), round(float(tr.y[i]) - c[1], 5), 0.0],
        "speed": round(float(tr.v[i] * 3.6), 3),
    }


def _scenario_name(split: str, k: int, seed: int) -> str:
    base = _dt.datetime(2021, 8, 16, 9, 0, 0) + _dt.timedelta(days={"train": 0, "validate": 10, "test": 20}[split])
    t = base + _dt.timedelta(minutes=37 * k + (seed % 997), seconds=(seed * 7 + k * 13) % 60)
    return t.strftime("%Y_%m_%d_%H_%M_%S")


def _agent_boxes(tr: Traffic, town, extra: np.ndarray):
    """All scene boxes (x, y, z_centre, dx, dy, dz, yaw) in the world, with ids (buildings < -1000)."""
    veh = np.stack([tr.x, tr.y, tr.half[:, 2], 2 * tr.half[:, 0], 2 * tr.half[:, 1], 2 * tr.half[:, 2], tr.yaw], axis=1)
    b = np.concatenate([veh, town.buildings, extra])
    ids = np.concatenate([tr.ids, -1000 - np.arange(len(town.buildings) + len(extra))])
    return b, ids


def _nearest(values, x: float) -> float:
    """The element of ``values`` nearest to ``x`` (an RSU's intersection among the crossings)."""
    v = np.asarray(values, dtype=float)
    return float(v[np.argmin(np.abs(v - x))])


def _to_sensor(boxes: np.ndarray, sx, sy, syaw) -> np.ndarray:
    c, s = np.cos(syaw), np.sin(syaw)
    dx, dy = boxes[:, 0] - sx, boxes[:, 1] - sy
    out = boxes.copy()
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    out[:, 6] = boxes[:, 6] - syaw
    return out


SPLIT_STREAM = {"train": 0, "validate": 1, "test": 2}  # each scenario's random stream: [seed, split, index]


def town_of(scn_dir) -> tuple[Town, Layout]:
    """The town a simulated scenario was drawn in (roads and buildings, world frame) and its layout,
    regenerated from ``<scn_dir>/data_protocol.yaml`` (seed, preset, index; the split is the parent
    folder's name): the simulator draws the town first from the scenario's own random stream, so
    nothing of it needs storing beside the OPV2V files."""
    path = Path(scn_dir) / "data_protocol.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not found (a scenario written by `world4v2x simulate` has one)")
    with open(path) as fh:
        proto = yaml.safe_load(fh) or {}
    world, sim = proto.get("world") or {}, proto.get("simulator") or {}
    if sim.get("name") != "world4v2x-sim" or sim.get("preset") not in PRESETS:
        raise ValueError(f"{path}: simulator.name/preset: expected world4v2x-sim and one of {', '.join(PRESETS)}, "
                         f"got {sim.get('name')!r}/{sim.get('preset')!r}")
    split = path.parent.parent.name
    if split not in SPLIT_STREAM:
        raise ValueError(f"{path}: the scenario's folder lies in '{split}', expected a split folder "
                         f"({', '.join(SPLIT_STREAM)}): the split is part of its random stream")
    for key in ("seed", "scenario_index", "cross_roads_x"):
        if key not in world:
            raise ValueError(f"{path}: world.{key}: missing")
    preset = PRESETS[sim["preset"]]
    rng = np.random.default_rng([int(world["seed"]), SPLIT_STREAM[split], int(world["scenario_index"])])
    town = make_town(rng, preset.half_length, preset.layout)
    if not np.allclose(town.cross_x, world["cross_roads_x"]) or town.kind != world.get("town"):
        raise ValueError(f"{path}: world.town/cross_roads_x: the regenerated town ({town.kind}, {town.cross_x}) differs "
                         f"from the recorded one ({world.get('town')}, {world['cross_roads_x']}): written by another "
                         "version of the simulator")
    return town, preset.layout


def simulate_scenario(preset: SimPreset, out_dir: Path, split: str, k: int, seed: int, frames: int) -> dict:
    """Simulates and writes one scenario; returns counts for the summary."""
    rng = np.random.default_rng([seed, SPLIT_STREAM[split], k])
    town = make_town(rng, preset.half_length, preset.layout)
    tr = spawn_traffic(rng, town, int(rng.integers(*np.add(preset.moving, (0, 1)))),
                       int(rng.integers(*np.add(preset.parked, (0, 1)))), lanes=preset.layout.lanes,
                       types=list(preset.vehicle_types), parked_gap=preset.layout.parked_gap)
    patches = make_patches(rng, town, int(rng.integers(*np.add(preset.patches, (0, 1)))))
    t_sim = 0.0
    for _ in range(preset.warmup_steps):
        step_traffic(tr, town, t_sim, rng)
        patches.step()
        t_sim += DT
    # CAVs: moving vehicles close to a seed vehicle near the town centre, so they cooperate
    moving = np.nonzero(~tr.parked)[0]
    centre = moving[np.argmin(np.hypot(tr.x[moving], tr.y[moving]))]
    d = np.hypot(tr.x[moving] - tr.x[centre], tr.y[moving] - tr.y[centre])
    n_cav = int(rng.integers(preset.cavs[0], preset.cavs[1] + 1))
    near = moving[np.argsort(d)][: max(n_cav * 2, n_cav)]
    cavs = [int(centre)] + [int(i) for i in rng.permutation(near[near != centre])[: n_cav - 1]]
    n_rsu = int(rng.integers(preset.rsus[0], preset.rsus[1] + 1)) if town.rsu_spots else 0
    spots = [town.rsu_spots[i] for i in rng.permutation(len(town.rsu_spots))[:n_rsu]]
    rsu_ids = [-(j + 1) for j in range(len(spots))]
    # a spinning roadside LiDAR keeps yaw 0; a directional one faces the centre of its intersection
    directional = preset.rsu_lidar.azimuth_fov < 360.0
    facing = [float(np.arctan2(0.0 - y, _nearest(town.cross_x, x) - x)) if directional else 0.0 for x, y in spots]
    poles = np.array([[x, y, RSU_LIDAR_HEIGHT / 2 - 0.3, 0.3, 0.3, RSU_LIDAR_HEIGHT - 0.6, 0.0] for x, y in spots]).reshape(-1, 7)

    name = _scenario_name(split, k, seed)
    scn_dir = out_dir / split / name
    agent_ids = [int(tr.ids[i]) for i in cavs] + rsu_ids
    for a in agent_ids:
        (scn_dir / str(a)).mkdir(parents=True, exist_ok=True)
    protocol = {
        "world": {"town": town.kind, "seed": int(seed), "scenario_index": int(k), "half_length": float(town.half_length),
                  "cross_roads_x": [float(c) for c in town.cross_x], "weather_patches": int(len(patches.radius))},
        "simulator": {"name": "world4v2x-sim", "preset": preset.name, "fixed_delta_seconds": DT,
                      "lidar": asdict(preset.lidar), "rsu_lidar": asdict(preset.rsu_lidar)},
        "agents": {"cav": [int(tr.ids[i]) for i in cavs], "rsu": rsu_ids},
    }
    with open(scn_dir / "data_protocol.yaml", "w") as fh:
        yaml.dump(protocol, fh, Dumper=_Dumper, sort_keys=False)

    dirs_cav = preset.lidar.directions()
    dirs_rsu = preset.rsu_lidar.directions()
    first_stem = 68 + 2 * int(rng.integers(0, 40))
    n_points = 0
    world_frames = {}
    cav_ids = {int(tr.ids[i]) for i in cavs}
    for f in range(frames):
        stem = f"{first_stem + 2 * f:06d}"
        boxes, ids = _agent_boxes(tr, town, poles)
        hits_now: dict = {}
        sensors = [(int(tr.ids[i]), tr.x[i], tr.y[i], tr.yaw[i], CAV_LIDAR_HEIGHT, preset.lidar, dirs_cav, False, i)
                   for i in cavs]
        sensors += [(rid, x, y, yaw, RSU_LIDAR_HEIGHT, preset.rsu_lidar, dirs_rsu, True, None)
                    for rid, (x, y), yaw in zip(rsu_ids, spots, facing)]
        for aid, sx, sy, syaw, h, spec, dirs, is_rsu, vi in sensors:
            g = np.random.default_rng([seed, k, f, aid + 2**31])
            local = _to_sensor(boxes, sx, sy, syaw)
            local[:, 2] -= h  # box centres relative to the sensor height
            depth, hit = cast(spec, dirs, h, local, ids)
            ok = np.isfinite(depth) & spec.in_fov(dirs)
            pts_dir = dirs[ok]
            dd = depth[ok]
            hid = hit[ok]
            # world position of each return decides whether it lies in a degraded patch
            wx = sx + np.cos(syaw) * pts_dir[:, 0] * dd - np.sin(syaw) * pts_dir[:, 1] * dd
            wy = sy + np.sin(syaw) * pts_dir[:, 0] * dd + np.cos(syaw) * pts_dir[:, 1] * dd
            inpatch = patches.inside(wx, wy)
            keep = g.random(len(dd)) >= np.where(inpatch, spec.patch_dropout, spec.dropout)
            noise = g.normal(0, 1, len(dd)) * np.where(inpatch, spec.patch_noise, spec.range_noise)
            r = np.maximum(dd + noise, 0.5)
            refl = np.where(hid == -1, 0.35, np.where(hid <= -1000, 0.5, 0.8))
            inten = np.clip(refl * np.exp(-0.004 * r) + g.normal(0, 0.03, len(r)), 0, 1)
            pts = np.concatenate([pts_dir * r[:, None], inten[:, None]], axis=1)[keep].astype(np.float32)
            hid = hid[keep]
            vid, cnt = np.unique(hid[hid >= 0], return_counts=True)
            for v, c in zip(vid.tolist(), cnt.tolist()):
                hits_now.setdefault(int(v), {})[str(aid)] = int(c)
            n_points += len(pts)
            write_pcd(scn_dir / str(aid) / f"{stem}.pcd", pts)
            seen = set(int(v) for v in np.unique(hid) if v >= 0) - set(agent_ids)
            pose = [float(sx), float(sy), float(h), 0.0, float(np.degrees(syaw)), 0.0]
            if is_rsu:
                true_pos, pred, speed, plan = pose, pose, 0.0, []
            else:
                true_pos = [float(sx), float(sy), 0.03, 0.0, float(np.degrees(syaw)), 0.0]
                pred = [true_pos[0] + float(g.normal(0, 0.3)), true_pos[1] + float(g.normal(0, 0.3)), 0.03, 0.0,
                        true_pos[4] + float(g.normal(0, 0.5)), 0.0]
                speed = float(tr.v[vi] * 3.6)
                rt = town.routes[tr.route[vi]]
                ahead = np.minimum(tr.s[vi] + np.arange(1, 11) * max(tr.v[vi], 1.0), rt.length)
                px, py, _ = rt.at(ahead)
                plan = [[round(float(a), 3), round(float(b), 3), round(speed, 3)] for a, b in zip(px, py)]
            by_id = {int(v): j for j, v in enumerate(tr.ids)}
            meta = {
                **_camera_block(pose),
                "ego_speed": round(speed, 3),
                "lidar_pose": [round(v, 6) for v in pose],
                "plan_trajectory": plan,
                "predicted_ego_pos": [round(v, 6) for v in pred],
                "true_ego_pos": [round(v, 6) for v in true_pos],
                "vehicles": {v: _vehicle_entry(tr, by_id[v]) for v in sorted(seen)},
                "RSU": bool(is_rsu),
            }
            tmp = scn_dir / str(aid) / f"{stem}.yaml.tmp"
            with open(tmp, "w") as fh:
                yaml.dump(meta, fh, Dumper=_Dumper, sort_keys=False)
            os.replace(tmp, scn_dir / str(aid) / f"{stem}.yaml")
        # the whole world at this frame: every vehicle, CAV or not, and the returns each agent got
        world_frames[stem] = {int(v): {**_vehicle_entry(tr, j), "cav": int(v) in cav_ids, "hits": hits_now.get(int(v), {})}
                              for j, v in enumerate(tr.ids.tolist())}
        # the datasets store one frame per 100 ms (stems step by 2 over CARLA's 20 Hz ticks)
        step_traffic(tr, town, t_sim, rng)
        patches.step()
        t_sim += DT
    write_world_state(scn_dir, agent_ids, world_frames)
    return {"scenario": f"{split}/{name}", "agents": len(agent_ids), "frames": frames, "points": n_points}


def _job(args):
    return simulate_scenario(*args)


def simulate_dataset(out, preset: str, scenarios: int | None = None, frames: int | None = None, seed: int = 0,
                     workers: int = 1, progress: bool = True, splits=None) -> list[dict]:
    """Writes a whole dataset. ``scenarios`` overrides the train count (validate/test scale with it);
    ``splits`` (e.g. ``["test"]``) writes only those splits (same scenarios as a full run)."""
    from tqdm import tqdm

    if preset not in PRESETS:
        raise ValueError(f"unknown simulator preset '{preset}' (choose from {', '.join(PRESETS)})")
    p = PRESETS[preset]
    counts = dict(p.scenarios)
    if scenarios is not None:
        if scenarios < 1:
            raise ValueError("--scenarios must be >= 1")
        counts = {"train": scenarios, "validate": max(1, scenarios // 4), "test": max(1, scenarios // 4)}
    if splits is not None:
        unknown = set(splits) - set(counts)
        if unknown or not splits:
            raise ValueError(f"--splits: unknown split(s) {sorted(unknown)} (choose from {', '.join(counts)})")
        counts = {k: v for k, v in counts.items() if k in splits}
    n_frames = frames if frames is not None else p.frames
    if n_frames < 1:
        raise ValueError("--frames must be >= 1")
    out = Path(out)
    jobs = [(p, out, split, k, seed, n_frames) for split, n in counts.items() for k in range(n)]
    results = []
    if workers > 1:
        with get_context("spawn").Pool(workers) as pool:
            for r in tqdm(pool.imap(_job, jobs), total=len(jobs), desc=f"simulate {preset}", disable=not progress):
                results.append(r)
    else:
        for j in tqdm(jobs, desc=f"simulate {preset}", disable=not progress):
            results.append(_job(j))
    return results
