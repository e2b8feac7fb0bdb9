"""OPV2V / V2XSet on disk: index, raw frame loading (with the optional cache) and samples.

Layout (DESIGN.md sec. 6)::

    <root>/<split>/<scenario>/<agent id>/<stem>.pcd + <stem>.yaml

A negative agent id is a roadside unit. Frames are positions in the sorted stem list (100 ms
each). ``prepare`` writes ``<stem>.npy`` (points) and ``<stem>.json`` (the yaml) beside the
originals; they are used when present and not older than their source.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import multiprocessing
import os
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..config import DataConfig, WildConfig
from ..geometry import boxes_to_corners, corners_in_range, pose_to_matrix, relative_transform, vehicles_to_boxes
from ..io import PCDError, read_pcd
from ..io.world_state import WORLD_STATE_FILE, WORLD_STATE_FORMAT

log = logging.getLogger(__name__)

SPLITS = ("train", "validate", "test")
_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class DatasetError(ValueError):
    """The dataset on disk is malformed; the message names the file and the problem."""


# ----------------------------------------------------------------------------------------------
# index
# ----------------------------------------------------------------------------------------------


@dataclass
class Scenario:
    """One scenario folder: its agents and the shared, sorted frame stems."""

    split: str
    name: str
    path: Path
    agents: list[int]
    stems: list[str]

    @property
    def cavs(self) -> list[int]:
        return sorted(a for a in self.agents if a >= 0)

    @property
    def rsus(self) -> list[int]:
        return sorted(a for a in self.agents if a < 0)

    def frame_path(self, agent: int, t: int, suffix: str) -> Path:
        return self.path / str(agent) / f"{self.stems[t]}{suffix}"

    def __len__(self) -> int:
        return len(self.stems)


def _agent_dirs(scn_path: Path) -> list[tuple[int, Path]]:
    out = []
    for p in sorted(scn_path.iterdir()):
        if not p.is_dir():
            continue
        try:
            aid = int(p.name)
        except ValueError:
            log.debug("skipping non-agent folder %s", p)
            continue
        if str(aid) != p.name:  # "0447" or "+5": would silently fold onto another id
            raise DatasetError(f"{p}: agent folder name is not a canonical CARLA id (expected e.g. '{aid}')")
        out.append((aid, p))
    return out


def opencood_agent_order(agents) -> list[int]:
    """OpenCOOD's agent order of a scenario: folder names sorted as strings, then the first entry
    moved to the end if it is negative (a roadside unit). Its first agent is OpenCOOD's ego; the
    first ``max_cav`` are the agents it uses at all (chosen when it indexes the data)."""
    names = sorted(str(a) for a in agents)
    if names and int(names[0]) < 0:
        names = names[1:] + names[:1]
    return [int(n) for n in names]


def index_split(root, split: str) -> list[Scenario]:
    """Scans ``root/split`` -> scenarios sorted by name. Raises DatasetError on a broken layout."""
    base = Path(root) / split
    if not base.is_dir():
        raise DatasetError(f"{base}: no such split folder (expected {Path(root)}/{{{','.join(SPLITS)}}})")
    scenarios = []
    for scn in sorted(p for p in base.iterdir() if p.is_dir()):
        agents = _agent_dirs(scn)
        if not agents:
            raise DatasetError(f"{scn}: scenario holds no agent folders (numeric CARLA ids)")
        stems_of = {}
        for aid, ap in agents:
            names = os.listdir(ap)
            yamls = {n[:-5] for n in names if n.endswith(".yaml")}
            pcds = {n[:-4] for n in names if n.endswith(".pcd")}
            if yamls - pcds:
                s = sorted(yamls - pcds)[0]
                raise DatasetError(f"{ap / (s + '.yaml')}: frame yaml without its .pcd")
            if pcds - yamls:
                s = sorted(pcds - yamls)[0]
                raise DatasetError(f"{ap / (s + '.pcd')}: point cloud without its .yaml")
            stems_of[aid] = sorted(yamls)
        ref_id, ref = agents[0][0], stems_of[agents[0][0]]
        if not ref:
            raise DatasetError(f"{scn / str(ref_id)}: agent folder holds no frames")
        for aid, stems in stems_of.items():
            if stems != ref:
                diff = sorted(set(stems) ^ set(ref))[:3]
                raise DatasetError(
                    f"{scn}: agents {ref_id} and {aid} have different frame lists "
                    f"({len(ref)} vs {len(stems)} frames; first differing stems {diff})"
                )
        if not any(a >= 0 for a, _ in agents):
            raise DatasetError(f"{scn}: no connected vehicle (only roadside units); no ego possible")
        scenarios.append(Scenario(split, scn.name, scn, sorted(stems_of), ref))
    if not scenarios:
        raise DatasetError(f"{base}: split holds no scenarios")
    return scenarios


# ----------------------------------------------------------------------------------------------
# raw frames (+ cache)
# ----------------------------------------------------------------------------------------------

_REQUIRED = ("lidar_pose", "vehicles")


def source_fingerprint(path: Path, data: bytes | None = None) -> dict:
    """Size and BLAKE2b content hash of a source file: what a cache must match to be trusted.

    Without ``data`` the file is read and hashed once per process and version of the file: the
    hash is kept under the file's identity and status (device, inode, size, modification and
    status-change times in ns; a write changes the status-change time, to the file system's
    time resolution, and cannot set it back), so a training that
    loads every frame many times hashes each source once, and a rewritten source is hashed anew."""
    if data is not None:
        return _fingerprint(data)
    path = Path(path)
    try:
        key = _stat_key(path)
        fp = _FINGERPRINTS.get(key)
        if fp is None:
            data = path.read_bytes()
            fp = _fingerprint(data)
            if _stat_key(path) == key and len(data) == key[3]:  # unchanged while it was read
                if len(_FINGERPRINTS) >= 200_000:
                    _FINGERPRINTS.clear()
                _FINGERPRINTS[key] = fp
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from exc
    return dict(fp)


_FINGERPRINTS: dict = {}  # _stat_key(path) -> fingerprint, this process's hashes of unchanged files


def _stat_key(path: Path) -> tuple:
    st = os.stat(path)
    return (str(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def _stat_key_if_any(path: Path) -> tuple | None:
    """``_stat_key`` of a file that may not exist (None then)."""
    try:
        return _stat_key(path)
    except FileNotFoundError:
        return None


def _fingerprint(data: bytes) -> dict:
    return {"size": len(data), "blake2b": hashlib.blake2b(data, digest_size=16).hexdigest()}


def _numbers(value, n: int, path: Path, what: str, layout: str = "") -> list[float]:
    """``value`` as ``n`` finite real numbers, else a DatasetError naming the file and the field."""
    if not (isinstance(value, list) and len(value) == n) or not all(
            isinstance(e, (int, float)) and not isinstance(e, bool) for e in value):
        got = repr(value)
        raise DatasetError(f"{path}: {what} must be {n} numbers{layout}, got {got if len(got) <= 80 else got[:77] + '...'}")
    try:
        out = [float(e) for e in value]
    except OverflowError:
        out = [math.inf]
    if not all(math.isfinite(e) for e in out):
        raise DatasetError(f"{path}: {what} holds NaN or infinite values")
    return out


def _check_meta(meta, path: Path) -> dict:
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: frame yaml must be a mapping")
    for k in _REQUIRED:
        if k not in meta:
            raise DatasetError(f"{path}: missing key '{k}'")
    _numbers(meta["lidar_pose"], 6, path, "'lidar_pose'", " [x, y, z, roll, yaw, pitch]")
    veh = meta["vehicles"] or {}
    if not isinstance(veh, dict):
        raise DatasetError(f"{path}: 'vehicles' must be a mapping of actor id -> box")
    ids = {}
    for vid, v in veh.items():
        if isinstance(vid, bool) or not isinstance(vid, (int, str)) or not str(vid).lstrip("-").isdigit():
            raise DatasetError(f"{path}: vehicle id {vid!r} is not an integer CARLA actor id")
        for k in ("location", "center", "angle", "extent"):
            if not isinstance(v, dict) or k not in v:
                raise DatasetError(f"{path}: vehicle {vid} lacks '{k}'")
            _numbers(v[k], 3, path, f"vehicle {vid} '{k}'")
        if not all(float(e) > 0 for e in v["extent"]):
            raise DatasetError(f"{path}: vehicle {vid} 'extent' must be positive half-sizes, got {v['extent']}")
        ids[int(vid)] = v
    meta["vehicles"] = ids
    return meta


def _speed(meta: dict, scn, agent: int, t: int) -> float:
    """The frame yaml's ``ego_speed`` (km/h; RSUs and files without it: 0), checked finite."""
    v = meta.get("ego_speed", 0.0)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise DatasetError(f"{scn.path}/{agent}/{scn.stems[t]}.yaml: 'ego_speed' must be a finite number (km/h), got {v!r}")
    return float(v)


CACHE_KEY = "_world4v2x_source"  # the source fingerprint inside a JSON metadata cache


def load_meta(path: Path, use_cache: bool = True) -> dict:
    """Frame yaml (or its JSON cache) -> dict with ``lidar_pose`` and ``vehicles`` (int keys).

    The cache is used only when the yaml's size and content hash equal those recorded in it at
    ``prepare`` time (a stale or foreign cache is ignored, whatever its modification time)."""
    cache = path.with_suffix(".json")
    if use_cache and cache.is_file():
        try:
            with open(cache) as fh:
                cached = json.load(fh)
        except (OSError, ValueError):
            cached = None  # unreadable cache: the source decides
        if isinstance(cached, dict) and cached.pop(CACHE_KEY, None) == source_fingerprint(path):
            return _check_meta(cached, cache)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from exc
    try:
        meta = yaml.load(raw, Loader=_Loader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise DatasetError(f"{path}: not valid YAML: {getattr(exc, 'problem', None) or exc}{where}") from exc
    return _check_meta(meta, path)


def _cached_points(cache: Path, fingerprint: dict) -> np.ndarray | None:
    """The points of a ``.npz`` cache whose recorded source fingerprint equals ``fingerprint``;
    None when there is no such cache or it belongs to another version of the source."""
    if not cache.is_file():
        return None
    try:
        with np.load(cache, allow_pickle=False) as z:
            if str(z["source_blake2b"]) != fingerprint["blake2b"] or int(z["source_size"]) != fingerprint["size"]:
                return None
            pts = z["points"]
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise DatasetError(f"{cache}: broken cache file ({exc}); delete it or re-run prepare") from exc
    if pts.ndim != 2 or pts.shape[1] != 4 or pts.dtype != np.float32:
        raise DatasetError(f"{cache}: cache holds {pts.dtype}{pts.shape}, expected float32 (N, 4)")
    return pts


def load_points(path: Path, use_cache: bool = True) -> np.ndarray:
    """Point cloud (or its .npz cache) -> (N, 4) float32 in the agent's LiDAR frame.

    The cache is used only when the source's size and content hash equal those recorded in it."""
    if use_cache:
        pts = _cached_points(path.with_suffix(".npz"), source_fingerprint(path))
        if pts is not None:
            return pts
    try:
        return read_pcd(path)
    except PCDError as exc:
        raise DatasetError(str(exc)) from exc


def prepare_cache(root, splits=SPLITS, progress: bool = True) -> int:
    """Writes the binary cache beside every frame of the given splits; returns frames written."""
    from tqdm import tqdm

    jobs = []
    for split in splits:
        if not (Path(root) / split).is_dir():
            continue
        for scn in index_split(root, split):
            for a in scn.agents:
                for t in range(len(scn)):
                    jobs.append((scn.frame_path(a, t, ".pcd"), scn.frame_path(a, t, ".yaml")))
    if not jobs:
        raise DatasetError(f"{root}: no split folders with frames found")
    n = 0
    for pcd, yml in tqdm(jobs, desc="prepare", disable=not progress):
        fp = source_fingerprint(pcd)
        if _cached_points(pcd.with_suffix(".npz"), fp) is None:
            try:
                pts = read_pcd(pcd)
            except PCDError as exc:
                raise DatasetError(str(exc)) from exc
            # temporary name then rename: an interrupted prepare never leaves a broken cache file
            tmp = pcd.with_name(pcd.stem + ".tmp.npz")
            _write(lambda: np.savez(tmp, points=pts, source_blake2b=np.array(fp["blake2b"]),
                                    source_size=np.array(fp["size"], np.int64)), tmp, pcd.with_suffix(".npz"))
        legacy = pcd.with_suffix(".npy")  # the cache format before fingerprints: never trusted again
        if legacy.is_file():
            legacy.unlink()
        meta = load_meta(yml, use_cache=False)
        meta["vehicles"] = {str(k): v for k, v in meta["vehicles"].items()}
        meta[CACHE_KEY] = source_fingerprint(yml)
        tmpj = yml.with_name(yml.stem + ".tmp.json")

        def dump(meta=meta, tmpj=tmpj):
            with open(tmpj, "w") as fh:
                json.dump(meta, fh)

        _write(dump, tmpj, yml.with_suffix(".json"))
        n += 1
    return n


def _write(fn, tmp: Path, final: Path) -> None:
    """Writes through ``tmp`` and renames; on failure the temporary file is removed and the
    previous ``final`` (if any) is left as it was."""
    try:
        fn()
        os.replace(tmp, final)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise DatasetError(f"{final.parent}: cannot write the cache beside the data ({exc})") from exc


# ----------------------------------------------------------------------------------------------
# samples
# ----------------------------------------------------------------------------------------------


@dataclass
class AgentFrame:
    """What one agent contributes to a cooperative frame (points in its own LiDAR frame)."""

    agent_id: int
    is_rsu: bool
    points: np.ndarray  # (N, 4) float32, own body removed
    pose: np.ndarray  # (6,) pose as transmitted: delayed and (async) noisy
    true_pose: np.ndarray  # (6,) pose at the frame the data comes from, without noise
    delay: int  # frames
    speed: float = 0.0  # km/h at the frame the data comes from (the yaml's ``ego_speed``; 0 if absent)


@dataclass
class Sample:
    """One cooperative frame for one ego; agents[0] is the ego."""

    split: str
    scenario: str
    frame: int
    stem: str
    ego_id: int
    agents: list[AgentFrame]
    gt_boxes: np.ndarray  # (M, 7) ego LiDAR frame at time t
    gt_ids: np.ndarray  # (M,) int64 actor ids
    ego_motion: np.ndarray  # (4, 4) T(ego at t-1 -> ego at t); identity at t = 0
    scenario_start: bool
    dropped: list[int] = field(default_factory=list)  # non-ego agents whose message was lost
    # with data.gt = "all" / "recent": per GT box its visibility class (index into GT_CLASSES)
    gt_class: np.ndarray | None = None
    # with data.gt = "recent": (K, 7) the don't-care boxes (vehicles no member agent saw recently)
    dc_boxes: np.ndarray | None = None
    # with data.gt = "all" / "recent": per GT box the frames since a member agent last hit it (0:
    # visible now or a CAV; 1..data.recent_frames: occluded_recent; -1: unseen)
    gt_age: np.ndarray | None = None

    @property
    def seed(self) -> int:
        """Deterministic per (scenario, frame) seed, e.g. for the CDR noise at inference."""
        return frame_seed(self.scenario, self.frame)


GT_CLASSES = ("visible", "occluded_recent", "unseen", "cav")
# how long an occluded_recent vehicle has been out of every member agent's sight: bins of its
# ``gt_age`` (frames since the last hit, 10 Hz); the last bin is open
AGE_BINS = ((1, 2), (3, 5), (6, 10), (11, None))


def age_bin_index(ages, bins=AGE_BINS) -> np.ndarray:
    """(M,) occlusion ages (``gt_age``) -> (M,) index of each one's bin in ``bins``, -1 outside them."""
    ages = np.asarray(ages, np.int64)
    idx = np.full(len(ages), -1, np.int64)
    for j, (a, b) in enumerate(bins):
        idx[(ages >= a) & ((ages <= b) if b is not None else True)] = j
    return idx


def age_bin_label(a: int, b: int | None) -> str:
    """A bin's name: ``1-2``, ..., ``11+`` for the open last bin."""
    return f"{a}-{b}" if b is not None else f"{a}+"


def load_world_state(scn: "Scenario") -> dict | None:
    """The simulator's ``<scenario>/world_state.json`` (every vehicle per frame, with the LiDAR
    returns each agent got), or None where the dataset has none (real OPV2V / V2XSet)."""
    path = scn.path / WORLD_STATE_FILE
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable world-state file ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != WORLD_STATE_FORMAT or not isinstance(doc.get("frames"), dict):
        raise DatasetError(f"{path}: not a world4v2x world-state file (key 'format' must be '{WORLD_STATE_FORMAT}')")
    missing = [s for s in scn.stems if s not in doc["frames"]]
    if missing:
        raise DatasetError(f"{path}: no entry for frame(s) {', '.join(missing[:3])} of the scenario")
    return doc


def frame_seed(scenario: str, frame: int) -> int:
    """The per-(scenario, frame) seed of a cooperative frame (stable across runs and machines)."""
    return (zlib.crc32(scenario.encode()) * 1_000_003 + frame) % (2**31 - 1)


def draw_rng(seed: int, scenario: str, frame: int, agent: int, purpose: int) -> np.random.Generator:
    """Generator for one (seed, scenario, frame, agent, purpose): reproducible, no global state."""
    return np.random.default_rng([seed & 0xFFFFFFFF, zlib.crc32(scenario.encode()), frame, agent + 2**31, purpose])


PURPOSE_NOISE, PURPOSE_LOSS, PURPOSE_VOXEL = 1, 2, 3


class CoopDataset:
    """Raw cooperative samples of one split (no batching, no tensors)."""

    def __init__(self, data: DataConfig, wild: WildConfig, split: str, root: str | None = None):
        self.data = data
        self.wild = wild
        self.split = split
        self.root = Path(root if root is not None else data.root)
        self.scenarios = index_split(self.root, split)
        self.stats = {"no_neighbour": 0, "empty_cloud": 0, "dropped_messages": 0}
        self._warned_rsu_ego: set = set()
        self._world: dict = {}
        self._metas: OrderedDict = OrderedDict()  # the last frame yamls read (``_meta``)
        if data.gt != "visible":
            self._check_world_states()

    def _check_world_states(self) -> None:
        """``data.gt`` other than ``visible`` needs every scenario's world state: read and checked
        when the split is opened, so a missing or broken file fails before the first frame."""
        for scn in self.scenarios:
            world = load_world_state(scn)
            if world is None:
                raise DatasetError(f"{scn.path}: no {WORLD_STATE_FILE} (real OPV2V / V2XSet data): only "
                                   f"data.gt=visible can be evaluated here (asked: data.gt={self.data.gt})")
            self._world[scn.name] = world

    def __repr__(self) -> str:
        n = sum(len(s) for s in self.scenarios)
        return f"CoopDataset({self.root}/{self.split}: {len(self.scenarios)} scenarios, {n} frames)"

    def prime_for_workers(self, num_workers: int) -> int:
        """Before a DataLoader with ``num_workers`` forked workers: hash every source file of the
        split (each frame's point cloud and yaml) into this process's fingerprint cache
        (``source_fingerprint``: once per process and file version), which a worker forked
        afterwards inherits. Without it each new worker (one per evaluation stream, one per
        training epoch) hashed again every file it read, about half of a demo frame's loading.
        Nothing to do without workers, without the cache, or where workers are not forked (they
        would not inherit it). A file that cannot be read is left to the read (its own error).
        Returns the files hashed or found in the cache."""
        # the start method in force, or the platform's default (the first listed), without fixing it
        method = multiprocessing.get_start_method(allow_none=True) or multiprocessing.get_all_start_methods()[0]
        if num_workers <= 0 or not self.data.use_cache or method != "fork":
            return 0
        n = 0
        for scn in self.scenarios:
            for a in scn.agents:
                for t in range(len(scn)):
                    for suffix in (".pcd", ".yaml"):
                        try:
                            source_fingerprint(scn.frame_path(a, t, suffix))
                            n += 1
                        except DatasetError:
                            pass
        return n

    def _meta(self, scn: Scenario, agent: int, t: int) -> dict:
        """``load_meta`` of one agent-frame (read-only for the callers), kept for the last
        frames read: a sample reads every agent's yaml, the delayed ones and the ego's previous
        one, and the next frames of a clip read most of them again. Kept under the status of the
        yaml and of its cache (``_stat_key``), so an edited file is read anew."""
        path = scn.frame_path(agent, t, ".yaml")
        try:
            key = (_stat_key(path), _stat_key_if_any(path.with_suffix(".json")) if self.data.use_cache else None)
        except OSError:
            return load_meta(path, self.data.use_cache)  # its own clear error
        meta = self._metas.get(key)
        if meta is None:
            meta = load_meta(path, self.data.use_cache)
            self._metas[key] = meta
            if len(self._metas) > 512:
                self._metas.popitem(last=False)
        else:
            self._metas.move_to_end(key)
        return meta

    def _points(self, scn: Scenario, agent: int, t: int) -> np.ndarray:
        path = scn.frame_path(agent, t, ".pcd")
        pts = load_points(path, self.data.use_cache)
        if len(pts) == 0:
            self.stats["empty_cloud"] += 1
            log.warning("%s: empty point cloud (agent contributes no pillars)", path)
            return pts
        bx0, bx1, by0, by1 = self.data.body_box
        body = (pts[:, 0] >= bx0) & (pts[:, 0] <= bx1) & (pts[:, 1] >= by0) & (pts[:, 1] <= by1)
        return pts[~body]

    def find_scenario(self, name: str | None) -> "Scenario":
        """A scenario of the split by folder name or by index (``"0"``); the first when None."""
        names = [s.name for s in self.scenarios]
        if name is None:
            return self.scenarios[0]
        if name in names:
            return self.scenarios[names.index(name)]
        if name.isdigit() and int(name) < len(names):
            return self.scenarios[int(name)]
        raise DatasetError(f"{self.root}/{self.split}: no scenario '{name}' (have {', '.join(names)}, or an index "
                           f"0..{len(names) - 1})")

    def test_ego(self, scn: Scenario) -> int:
        """The fixed ego at evaluation. ``data.protocol: world4v2x``: the smallest CAV id (never a
        roadside unit). ``opencood``: the first agent of OpenCOOD's string order (which can be an
        RSU when a scenario has two of them: warned)."""
        if self.data.protocol == "opencood":
            ego = opencood_agent_order(scn.agents)[0]
            if ego < 0 and scn.name not in self._warned_rsu_ego:
                self._warned_rsu_ego.add(scn.name)
                log.warning("%s/%s: OpenCOOD's rule makes roadside unit %d the ego (data.protocol=opencood)",
                            scn.split, scn.name, ego)
            return ego
        return scn.cavs[0]

    def _members(self, scn: Scenario, t: int, ego: int, metas_t: dict, wild: WildConfig) -> list[int]:
        """The agents of frame ``t``, ego first, by ``data.protocol``:

        - ``world4v2x``: agents within ``comm_range`` of the ego at t on their current true
          positions, nearest first, at most ``max_agents`` with the ego (the same set in sync and
          async);
        - ``opencood``: the first ``max_agents`` of OpenCOOD's string order (before any range
          check, the ego kept), then those whose transmitted pose (delayed and, in async, noisy,
          as OpenCOOD's loader computes it) lies within ``comm_range`` of the ego's pose, in that order.
        """
        d = self.data
        ego_xy = np.asarray(metas_t[ego]["lidar_pose"][:2], dtype=np.float64)
        if d.protocol == "opencood":
            order = opencood_agent_order(scn.agents)
            kept = order[: d.max_agents]
            if ego not in kept:  # a training ego outside OpenCOOD's cap: keep it, drop the last
                kept = [ego] + kept[: d.max_agents - 1]
            members = [ego]
            for a in kept:
                if a == ego:
                    continue
                pose = self.transmitted_pose(scn, t, a, wild, metas_t)
                if float(np.hypot(*(pose[:2] - ego_xy))) <= d.comm_range:
                    members.append(a)
            return members
        dist = {a: float(np.hypot(*(np.asarray(m["lidar_pose"][:2], dtype=np.float64) - ego_xy)))
                for a, m in metas_t.items() if a != ego}
        near = sorted((a for a, r in dist.items() if r <= d.comm_range), key=lambda a: (dist[a], a))
        return [ego] + near[: d.max_agents - 1]

    def _delayed_meta(self, scn: Scenario, t: int, a: int, metas_t: dict, wild: WildConfig):
        """(frame, yaml) a non-ego agent's message of frame ``t`` comes from: t - delay, clamped."""
        ta = max(t - wild.delay_frames, 0)
        return ta, metas_t[a] if ta == t and a in metas_t else self._meta(scn, a, ta)

    def transmitted_pose(self, scn: Scenario, t: int, a: int, wild: WildConfig, metas_t: dict | None = None) -> np.ndarray:
        """The (6,) pose non-ego agent ``a`` transmits for frame ``t``: delayed and, in async, noisy."""
        _, meta = self._delayed_meta(scn, t, a, metas_t or {}, wild)
        return self._with_pose_noise(np.asarray(meta["lidar_pose"], dtype=np.float64), scn, t, a, wild)

    def _with_pose_noise(self, true_pose: np.ndarray, scn: Scenario, t: int, a: int, wild: WildConfig) -> np.ndarray:
        """The pose a non-ego agent transmits: its (delayed) true pose plus, in async, pose noise
        drawn from the (seed, scenario, frame, agent) generator."""
        pose = true_pose.copy()
        if wild.noisy:
            g = draw_rng(wild.seed, scn.name, t, a, PURPOSE_NOISE)
            pose[0] += g.normal(0.0, wild.pose_noise_xy)
            pose[1] += g.normal(0.0, wild.pose_noise_xy)
            pose[4] += g.normal(0.0, wild.pose_noise_yaw)
        return pose

    def sample(self, scn: Scenario, t: int, ego: int, wild: WildConfig | None = None) -> Sample:
        """Builds the cooperative frame ``t`` of ``scn`` for ``ego`` under the wild setting."""
        wild = wild or self.wild
        d = self.data
        metas_t = {a: self._meta(scn, a, t) for a in scn.agents}
        ego_pose = np.asarray(metas_t[ego]["lidar_pose"], dtype=np.float64)
        members = self._members(scn, t, ego, metas_t, wild)
        if len(members) == 1:
            self.stats["no_neighbour"] += 1
            log.debug("%s/%s frame %d: ego %d has no neighbour in range", scn.split, scn.name, t, ego)

        # ground truth: current vehicles of all member agents, ego frame at t, deduplicated by id
        merged: dict = {}
        for a in members:
            merged.update(metas_t[a]["vehicles"])
        try:
            gt, ids = vehicles_to_boxes(merged, ego_pose)
        except (ValueError, TypeError) as exc:
            raise DatasetError(f"{scn.path} frame {scn.stems[t]}: bad vehicle entry: {exc}") from exc
        if len(gt):
            keep = corners_in_range(boxes_to_corners(gt), d.eval_range)
            gt, ids = gt[keep], ids[keep]
        gt_class = dc_boxes = gt_age = None
        if d.gt in ("all", "recent"):
            gt, ids, gt_class, gt_age = self._all_gt(scn, t, ego, ego_pose, members)
        if d.gt == "recent":  # ground truth that remembers: the unseen vehicles become don't-care
            seen = gt_class != GT_CLASSES.index("unseen")
            dc_boxes = gt[~seen].reshape(-1, 7)
            gt, ids, gt_class, gt_age = gt[seen], ids[seen], gt_class[seen], gt_age[seen]

        agents, dropped = [], []
        for a in members:
            is_ego = a == ego
            if not is_ego and wild.message_loss > 0:
                if draw_rng(wild.seed, scn.name, t, a, PURPOSE_LOSS).random() < wild.message_loss:
                    dropped.append(a)
                    continue
            ta, meta = (t, metas_t[a]) if is_ego else self._delayed_meta(scn, t, a, metas_t, wild)
            true_pose = np.asarray(meta["lidar_pose"], dtype=np.float64)
            pose = true_pose.copy() if is_ego else self._with_pose_noise(true_pose, scn, t, a, wild)
            agents.append(AgentFrame(a, a < 0, self._points(scn, a, ta), pose, true_pose, t - ta,
                                     _speed(meta, scn, a, ta)))
        self.stats["dropped_messages"] += len(dropped)

        return Sample(scn.split, scn.name, t, scn.stems[t], ego, agents, gt, ids, self.ego_motion(scn, t, ego), t == 0,
                      dropped, gt_class, dc_boxes, gt_age)

    def ego_motion(self, scn: Scenario, t: int, ego: int) -> np.ndarray:
        """(4, 4) T(ego at t-1 -> ego at t) from the frame yamls' true LiDAR poses (identity at
        frame 0), without reading a cloud."""
        if t == 0:
            return np.eye(4)
        prev, now = (np.asarray(self._meta(scn, ego, k)["lidar_pose"], dtype=np.float64) for k in (t - 1, t))
        return relative_transform(prev, now)

    def _all_gt(self, scn: Scenario, t: int, ego: int, ego_pose: np.ndarray, members: list):
        """``data.gt: all``: every vehicle of the world state within the evaluation range (ego
        frame at t), CAVs included, the ego itself excluded; with its visibility class and the
        frames since a member agent last hit it (0 visible now or a CAV, -1 unseen)."""
        world = self.world_state(scn)
        if world is None:
            raise DatasetError(f"{scn.path}: no {WORLD_STATE_FILE} (real OPV2V / V2XSet data): only data.gt=visible "
                               "can be evaluated here")
        now = world["frames"][scn.stems[t]]
        entries = {int(v): e for v, e in now.items() if int(v) != ego}
        if not entries:
            return np.zeros((0, 7)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
        try:
            gt, ids = vehicles_to_boxes(entries, ego_pose)
        except (ValueError, TypeError, KeyError) as exc:
            raise DatasetError(f"{scn.path / WORLD_STATE_FILE} frame {scn.stems[t]}: bad vehicle entry: {exc}") from exc
        keep = corners_in_range(boxes_to_corners(gt), self.data.eval_range) if len(gt) else np.zeros(0, bool)
        gt, ids = gt[keep], ids[keep]
        member_keys = {str(a) for a in members}
        # the window's frames, most recent first: (frames ago, that frame's vehicles)
        past = [(t - k, world["frames"][scn.stems[k]]) for k in range(t - 1, max(0, t - self.data.recent_frames) - 1, -1)]
        cls, age = np.zeros(len(ids), np.int64), np.zeros(len(ids), np.int64)
        for i, v in enumerate(ids.tolist()):
            e = now[str(v)]
            if e.get("cav"):
                cls[i] = GT_CLASSES.index("cav")
            elif member_keys & set(e.get("hits", {})):
                cls[i] = GT_CLASSES.index("visible")
            else:
                ago = next((a for a, f in past if member_keys & set(f.get(str(v), {}).get("hits", {}))), -1)
                cls[i] = GT_CLASSES.index("occluded_recent" if ago > 0 else "unseen")
                age[i] = ago
        return gt, ids, cls, age

    def visibility(self, scn: Scenario, t: int, ego: int, wild: WildConfig | None = None):
        """The vehicles of ``data.gt: all`` at frame ``t`` (in range, ego frame) as ((M,) ids,
        (M,) class indices into ``GT_CLASSES``, (M,) ``gt_age``), without reading a cloud."""
        wild = wild or self.wild
        metas_t = {a: self._meta(scn, a, t) for a in scn.agents}
        ego_pose = np.asarray(metas_t[ego]["lidar_pose"], dtype=np.float64)
        _, ids, cls, age = self._all_gt(scn, t, ego, ego_pose, self._members(scn, t, ego, metas_t, wild))
        return ids, cls, age

    def world_state(self, scn: Scenario) -> dict | None:
        """The scenario's world state (``load_world_state``), read once per dataset; None where
        it has none (real OPV2V / V2XSet)."""
        if scn.name not in self._world:
            self._world[scn.name] = load_world_state(scn)
        return self._world[scn.name]

    def world_vehicles(self, scn: Scenario, t: int, ego: int):
        """Every vehicle of the world state at frame ``t`` (the ego and CAVs included, no range
        cut) as ((M, 7) boxes in the ego LiDAR frame, (4, 4) ego LiDAR to world), or None where the
        scenario has no world state (real OPV2V / V2XSet)."""
        world = self.world_state(scn)
        if world is None:
            return None
        ego_pose = np.asarray(self._meta(scn, ego, t)["lidar_pose"], dtype=np.float64)
        entries = {int(v): e for v, e in world["frames"][scn.stems[t]].items()}
        try:
            boxes, _ = vehicles_to_boxes(entries, ego_pose)
        except (ValueError, TypeError, KeyError) as exc:
            raise DatasetError(f"{scn.path / WORLD_STATE_FILE} frame {scn.stems[t]}: bad vehicle entry: {exc}") from exc
        return boxes.reshape(-1, 7), pose_to_matrix(ego_pose)

    # -- iteration orders ------------------------------------------------------------------------
    def stream(self):
        """Evaluation order: every scenario in frame order with the fixed ego; yields (scn, t, ego)."""
        for scn in self.scenarios:
            ego = self.test_ego(scn)
            for t in range(len(scn)):
                yield scn, t, ego

    def clips(self, length: int, stride: int) -> list[tuple[Scenario, int]]:
        """Training clips: (scenario, first frame) of every window of ``length`` frames."""
        out = []
        for scn in self.scenarios:
            last = len(scn) - length
            starts = list(range(0, last + 1, max(1, stride))) if last >= 0 else []
            out.extend((scn, s) for s in starts)
        return out
