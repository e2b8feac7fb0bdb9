"""Ghosts: detections on empty ground, and how long a model keeps them alive.

A world model's other half is forgetting: a memory that keeps a car-sized response where no car
is produces the same false positive frame after frame. A **ghost** is a reported detection (score
at or above the run's ``post.score_threshold``, i.e. every box the figures draw) whose BEV centre
lies at least ``distance`` metres from the footprint of every vehicle of the simulator's world
state at that frame: parked, moving, occluded, out of range, CAVs and the ego itself. A false
positive next to a real car (a bad box, a duplicate) is therefore not a ghost; one on an empty
street is.

Persistence: per scenario, in frame order, the ghosts are placed in the world frame (the ego's
LiDAR pose) and a ghost of frame t continues the track of a ghost of frame t - 1 within ``link``
metres (greedy, nearest pair first); a track's length is the frames it persists. ``per_frame`` is
ghosts over frames, ``mean_frames`` the mean track length, ``per_frame_by_index`` ghosts per frame
by the frame's index in its scenario in bins of ``INDEX_BIN`` frames (a memory that accumulates
ghosts shows them growing with the time since the scenario began). Needs the world state (simulated data,
``world_state.json``); each frame then carries ``world_boxes`` (every vehicle, ego frame) and
``ego_pose`` (4, 4 ego LiDAR to world).
"""

from __future__ import annotations

import numpy as np

from ..geometry import footprint_distance

GHOST_DISTANCE_M = 2.0
LINK_M = 2.0
INDEX_BIN = 10  # frames (1 s at 10 Hz) per bin of ``per_frame_by_index``


def frame_ghosts(pred_boxes, pred_scores, world_boxes, score_threshold: float, distance: float = GHOST_DISTANCE_M) -> np.ndarray:
    """(N,) bool: which detections of one frame are ghosts."""
    pb = np.asarray(pred_boxes, dtype=np.float64).reshape(-1, 7)
    ps = np.asarray(pred_scores, dtype=np.float64).reshape(-1)
    keep = ps >= score_threshold
    wb = np.asarray(world_boxes, dtype=np.float64).reshape(-1, 7)
    if not len(wb) or not len(pb):
        return keep
    return keep & (footprint_distance(pb[:, :2], wb).min(axis=1) >= distance)


def _link(prev: np.ndarray, cur: np.ndarray, radius: float) -> dict:
    """Greedy nearest-first matching of current points to previous ones within ``radius``:
    {current index: previous index}."""
    if not len(prev) or not len(cur):
        return {}
    d = np.linalg.norm(cur[:, None, :] - prev[None, :, :], axis=-1)
    out, used = {}, set()
    for flat in np.argsort(d, axis=None, kind="stable"):
        i, j = divmod(int(flat), d.shape[1])
        if d[i, j] > radius:
            break
        if i in out or j in used:
            continue
        out[i] = j
        used.add(j)
    return out


def ghost_counts(frames, score_threshold: float, distance: float = GHOST_DISTANCE_M, link: float = LINK_M,
                 by_index: dict | None = None) -> dict | None:
    """Per scenario ``{"frames", "ghosts", "tracks", "longest"}`` (every ghost adds one frame to
    its track, so ``ghosts / tracks`` is the mean persistence; ``longest``: the longest track, in
    frames), or None where a frame has no world state. ``by_index``, when given, is filled with
    ``{bin: [frames, ghosts]}`` over the frames' indices in their scenarios (``INDEX_BIN`` wide)."""
    if not frames or any(f.get("world_boxes") is None or f.get("ego_pose") is None for f in frames):
        return None
    per: dict = {}
    state: dict = {}  # scenario -> (last frame, world xy of its ghosts, their track lengths)
    for f in frames:
        scn = str(f.get("scenario", ""))
        rec = per.setdefault(scn, {"frames": 0, "ghosts": 0, "tracks": 0, "longest": 0})
        rec["frames"] += 1
        pb = np.asarray(f["pred_boxes"], dtype=np.float64).reshape(-1, 7)
        g = frame_ghosts(pb, f["pred_scores"], f["world_boxes"], score_threshold, distance)
        if by_index is not None:
            b = by_index.setdefault(int(f["frame"]) // INDEX_BIN, [0, 0])
            b[0] += 1
            b[1] += int(g.sum())
        pose = np.asarray(f["ego_pose"], dtype=np.float64)
        xy = pb[g, :2] @ pose[:2, :2].T + pose[:2, 3]
        last = state.get(scn)
        prev_xy, prev_len = (last[1], last[2]) if last is not None and last[0] == f["frame"] - 1 else (np.zeros((0, 2)), [])
        links = _link(prev_xy, xy, link)
        lengths = []
        for i in range(len(xy)):
            if i in links:
                lengths.append(prev_len[links[i]] + 1)
            else:
                lengths.append(1)
                rec["tracks"] += 1
        rec["ghosts"] += len(xy)
        rec["longest"] = max([rec["longest"], *lengths])
        state[scn] = (f["frame"], xy, lengths)
    return per


def ghost_summary(per: dict, score_threshold: float, distance: float = GHOST_DISTANCE_M, link: float = LINK_M) -> dict:
    """results.json's ``ghosts``: ``per_frame``, ``mean_frames`` and the per-scenario counts."""
    n = sum(r["frames"] for r in per.values())
    g = sum(r["ghosts"] for r in per.values())
    tr = sum(r["tracks"] for r in per.values())
    return {"per_frame": g / n if n else 0.0, "mean_frames": g / tr if tr else 0.0, "ghosts": g, "tracks": tr,
            "longest": max((r["longest"] for r in per.values()), default=0), "frames": n, "score_threshold": float(score_threshold), "distance_m": float(distance), "link_m": float(link),
            "per_scenario": per}


def ghost_rate(frames, score_threshold: float, distance: float = GHOST_DISTANCE_M, link: float = LINK_M) -> dict | None:
    """``ghost_summary`` of ``ghost_counts`` with ``per_frame_by_index``; None without a world state."""
    bins: dict = {}
    per = ghost_counts(frames, score_threshold, distance, link, bins)
    if per is None:
        return None
    by_index = {f"{b * INDEX_BIN}-{b * INDEX_BIN + INDEX_BIN - 1}": g / n for b, (n, g) in sorted(bins.items())}
    return {**ghost_summary(per, score_threshold, distance, link), "per_frame_by_index": by_index}
