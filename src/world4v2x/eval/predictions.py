"""Detections to take away: one compressed ``.npz`` per scenario plus an ``index.json``, written by
``world4v2x eval --save-predictions`` and read back by ``load_predictions`` (and by ``compare`` /
``table``, which recompute every figure from them exactly).

Per scenario, frames in stream order; ragged per-frame lists are stored flat with offsets
(``<name>_offsets`` of length frames + 1: frame ``i`` owns rows ``off[i]:off[i+1]``):

==================  ============================================================================
``frame``           (F,) frame index in the scenario (position in the sorted stems)
``stem``            (F,) the frame's file stem (``000068``)
``ego_id``          (F,) the ego's agent id
``agent_ids``       flat agent ids of the frame's members, ego first (``agent_offsets``)
``boxes``           (N, 7) float32 detections ``x y z dx dy dz yaw`` in the ego LiDAR frame, m / rad
``scores``          (N,) float32 (``det_offsets``)
``gt_boxes``        (M, 7) float32 ground truth in the same frame (``gt_offsets``)
``gt_ids``          (M,) CARLA actor ids; ``gt_class`` (M,) visibility class index where the
                    ground truth has one (``data.gt: all`` / ``recent``), else -1
``gt_age``          (M,) frames since a member agent last hit the box (0 visible now or a CAV,
                    1.. occluded_recent, -1 unseen; ``gt_has_age`` in the index, written with
                    ``data.gt: all`` / ``recent``; files without it load with ``gt_age`` None)
``dc_boxes``        (K, 7) float32 don't-care boxes (``dc_offsets``; ``data.gt: recent`` only)
``world_boxes``     (W, 7) float32 every vehicle of the simulator's world state, ego frame
                    (``world_offsets``), and ``ego_pose`` (F, 4, 4) ego LiDAR to world: what the
                    ghost rate needs (simulated data only; ``has_world_state`` in the index)
``bytes``           (F,) what the non-ego agents sent in the frame
``latency_ms``      (F,) the model's time for the frame
==================  ============================================================================

Boxes are written as float32 (the detector's own precision), so AP recomputed from a saved
file equals the evaluation's to float32 rounding of the box corners.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

FORMAT = "world4v2x-predictions-1"
BOX_LAYOUT = "x y z dx dy dz yaw, ego LiDAR frame at the frame's time, metres and radians"


class PredictionsError(ValueError):
    """A predictions folder or file cannot be read; the message names it and the field."""


def _offsets(lengths) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(np.asarray(lengths, np.int64))]).astype(np.int64)


def _stack(arrays, width: int | None, dtype) -> np.ndarray:
    arrays = [np.asarray(a, dtype) for a in arrays]
    if not arrays or not sum(len(a) for a in arrays):
        return np.zeros((0, width) if width else (0,), dtype)
    return np.concatenate([a.reshape(-1, width) if width else a.reshape(-1) for a in arrays])


def save_predictions(run: dict, out_dir, setting: str, context: dict, stems: dict[str, list[str]]) -> Path:
    """Writes ``out_dir/<setting>/<scenario>.npz`` and ``out_dir/<setting>/index.json`` from a
    streamed run (``engine.evaluate.run_stream``). ``context``: what results.json says of the run
    besides its figures (dataset, split, setting, protocol, ground truth, model); ``stems``: per
    scenario its sorted frame stems. Files are written under temporary names and renamed."""
    out = Path(out_dir) / setting
    out.mkdir(parents=True, exist_ok=True)
    frames = run["frames"]
    by_scn: dict[str, list[int]] = {}
    for i, f in enumerate(frames):
        by_scn.setdefault(f["scenario"], []).append(i)
    has_class = any(f.get("gt_class") is not None for f in frames)
    has_dc = any(f.get("dc_boxes") is not None for f in frames)
    has_age = bool(frames) and all(f.get("gt_age") is not None for f in frames)
    has_world = bool(frames) and all(f.get("world_boxes") is not None for f in frames)
    index = {"format": FORMAT, "box_layout": BOX_LAYOUT, "setting": setting, "gt_has_class": has_class,
             "gt_has_dont_care": has_dc, "gt_has_age": has_age, "has_world_state": has_world, "context": context, "scenarios": {}}
    for scn, idx in by_scn.items():
        fr = [frames[i] for i in idx]
        cls = [f["gt_class"] if f.get("gt_class") is not None else np.full(len(f["gt_boxes"]), -1) for f in fr]
        arrays = {
            "frame": np.asarray([f["frame"] for f in fr], np.int64),
            "stem": np.asarray([stems[scn][f["frame"]] for f in fr]),
            "ego_id": np.asarray([f.get("ego_id", 0) for f in fr], np.int64),
            "agent_ids": _stack([f.get("agent_ids", []) for f in fr], None, np.int64),
            "agent_offsets": _offsets([len(f.get("agent_ids", [])) for f in fr]),
            "boxes": _stack([f["pred_boxes"] for f in fr], 7, np.float32),
            "scores": _stack([f["pred_scores"] for f in fr], None, np.float32),
            "det_offsets": _offsets([len(f["pred_scores"]) for f in fr]),
            "gt_boxes": _stack([f["gt_boxes"] for f in fr], 7, np.float32),
            "gt_ids": _stack([f["gt_ids"] for f in fr], None, np.int64),
            "gt_class": _stack(cls, None, np.int64),
            "gt_offsets": _offsets([len(f["gt_boxes"]) for f in fr]),
            "bytes": np.asarray([run["bytes"][i] for i in idx], np.float64),
            "latency_ms": np.asarray([run["latency_ms"][i] for i in idx], np.float64),
        }
        if has_age:
            arrays["gt_age"] = _stack([f["gt_age"] for f in fr], None, np.int64)
        if has_world:
            arrays["world_boxes"] = _stack([f["world_boxes"] for f in fr], 7, np.float32)
            arrays["world_offsets"] = _offsets([len(f["world_boxes"]) for f in fr])
            arrays["ego_pose"] = np.asarray([f["ego_pose"] for f in fr], np.float64).reshape(-1, 4, 4)
        if has_dc:
            dc = [f["dc_boxes"] if f.get("dc_boxes") is not None else np.zeros((0, 7)) for f in fr]
            arrays["dc_boxes"] = _stack(dc, 7, np.float32)
            arrays["dc_offsets"] = _offsets([len(d) for d in dc])
        name = f"{scn}.npz"
        tmp = out / (name + ".tmp.npz")
        try:
            np.savez_compressed(tmp, **arrays)
            os.replace(tmp, out / name)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        index["scenarios"][scn] = {"file": name, "frames": len(fr), "detections": int(len(arrays["scores"])),
                                   "gt": int(len(arrays["gt_ids"]))}
    tmp = out / "index.json.tmp"
    tmp.write_text(json.dumps(index, indent=2, default=float))
    os.replace(tmp, out / "index.json")
    return out / "index.json"


def _index(path) -> tuple[Path, dict]:
    p = Path(path)
    p = p / "index.json" if p.is_dir() else p
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise PredictionsError(f"{p}: cannot read the predictions index ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("scenarios"), dict):
        raise PredictionsError(f"{p}: not a world4v2x predictions index (key 'format' must be '{FORMAT}')")
    return p.parent, doc


def load_predictions(path) -> dict:
    """A predictions folder (or its index.json) -> ``{"setting", "context", "frames": [...]}``,
    the frames in stream order, each with ``scenario``, ``frame``, ``stem``, ``ego_id``,
    ``agent_ids``, ``pred_boxes``, ``pred_scores``, ``gt_boxes``, ``gt_ids``, ``gt_class``
    (None where the ground truth has no class), ``gt_age`` (None where the file has none),
    ``bytes`` and ``latency_ms``."""
    folder, doc = _index(path)
    has_class = bool(doc.get("gt_has_class"))
    has_dc = bool(doc.get("gt_has_dont_care"))
    has_world = bool(doc.get("has_world_state"))
    has_age = bool(doc.get("gt_has_age"))
    frames = []
    for scn, entry in doc["scenarios"].items():
        f = folder / str(entry.get("file", ""))
        try:
            with np.load(f, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
        except (OSError, ValueError, KeyError, EOFError) as exc:
            raise PredictionsError(f"{f}: cannot read the scenario's predictions ({exc})") from exc
        need = ("frame", "stem", "ego_id", "agent_ids", "agent_offsets", "boxes", "scores", "det_offsets", "gt_boxes",
                "gt_ids", "gt_class", "gt_offsets", "bytes", "latency_ms") + (("gt_age",) if has_age else ()) + (("dc_boxes", "dc_offsets") if has_dc else ()) + (("world_boxes", "world_offsets", "ego_pose") if has_world else ())
        missing = [k for k in need if k not in a]
        if missing:
            raise PredictionsError(f"{f}: lacks the array(s) {', '.join(missing)}")
        n = len(a["frame"])
        for k in ("agent_offsets", "det_offsets", "gt_offsets") + (("dc_offsets",) if has_dc else ()) + (("world_offsets",) if has_world else ()):
            if len(a[k]) != n + 1:
                raise PredictionsError(f"{f}: '{k}' has {len(a[k])} entries, expected frames + 1 = {n + 1}")
        if has_age and len(a["gt_age"]) != len(a["gt_ids"]):
            raise PredictionsError(f"{f}: 'gt_age' has {len(a['gt_age'])} entries, expected one per GT box ({len(a['gt_ids'])})")
        ao, do, go = a["agent_offsets"], a["det_offsets"], a["gt_offsets"]
        for i in range(n):
            frames.append({
                "scenario": scn, "frame": int(a["frame"][i]), "stem": str(a["stem"][i]), "ego_id": int(a["ego_id"][i]),
                "agent_ids": a["agent_ids"][ao[i]:ao[i + 1]].tolist(),
                "pred_boxes": a["boxes"][do[i]:do[i + 1]].astype(np.float64),
                "pred_scores": a["scores"][do[i]:do[i + 1]].astype(np.float64),
                "gt_boxes": a["gt_boxes"][go[i]:go[i + 1]].astype(np.float64),
                "gt_ids": a["gt_ids"][go[i]:go[i + 1]],
                "gt_class": a["gt_class"][go[i]:go[i + 1]] if has_class else None,
                "gt_age": a["gt_age"][go[i]:go[i + 1]] if has_age else None,
                "bytes": float(a["bytes"][i]), "latency_ms": float(a["latency_ms"][i]),
            })
            if has_dc:
                frames[-1]["dc_boxes"] = a["dc_boxes"][a["dc_offsets"][i]:a["dc_offsets"][i + 1]].astype(np.float64)
            if has_world:
                frames[-1]["world_boxes"] = a["world_boxes"][a["world_offsets"][i]:a["world_offsets"][i + 1]].astype(np.float64)
                frames[-1]["ego_pose"] = a["ego_pose"][i]
    return {"setting": doc.get("setting"), "context": doc.get("context", {}), "frames": frames}
