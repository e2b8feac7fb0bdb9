"""``world4v2x animate``: one scenario streamed by a trained model (memory carried frame to frame,
exactly as in evaluation) and written as a GIF / MP4; or drawn from the predictions an
evaluation saved (``eval --save-predictions``), without the model."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from ..data import CoopDataset, StreamDataset, collate
from ..data.dataset import GT_CLASSES, DatasetError
from ..eval.evidence import EvidenceGate
from ..geometry import relative_transform, transform_points
from ..viz.animation import check_output, draw_frame, write_animation
from .checkpoint import load_checkpoint
from .evaluate import wild_for
from .inference import boxes_from_output, load_trained, trained_config

log = logging.getLogger(__name__)


def _points_and_agents(sample, max_points: int = 40000):
    """Every agent's cloud moved into the ego frame with its transmitted pose, and the agents."""
    ego_pose = sample.agents[0].pose
    pts, agents = [], []
    rng = np.random.default_rng(0)
    for k, a in enumerate(sample.agents):
        t = relative_transform(a.pose, ego_pose)
        p = a.points
        if len(p) > max_points:
            p = p[rng.choice(len(p), max_points, replace=False)]
        pts.append(transform_points(p, t)[:, :3] if len(p) else np.zeros((0, 3)))
        agents.append((float(t[0, 3]), float(t[1, 3]), "ego" if k == 0 else ("RSU" if a.is_rsu else "CAV"), a.agent_id))
    return pts, agents


def stream_scenario(model, cfg, base: CoopDataset, scn, wild, max_frames: int = 0, maps: bool = False,
                    first_frame: int = 0):
    """Streams one scenario as evaluation does (memory reset at its start, carried frame to frame)
    and yields per frame from ``first_frame`` on (the frame to draw: points, agents, GT,
    detections, title; the maps M^ and |h| with ``maps``, else None); the frames before it are
    streamed (the memory and the evidence gate see them) but not drawn."""
    stream = StreamDataset(base, cfg, wild, scenario=scn.name)
    n = len(stream) if not max_frames else min(max_frames, len(stream))
    dev = next(model.parameters()).device
    model.eval()
    model.reset()
    gate = EvidenceGate(cfg)
    with torch.no_grad():
        for i in range(n):
            fin = stream[i]
            batch = collate([fin]).to(dev)
            out = model.step(batch)
            (boxes, scores), = boxes_from_output(out, model, cfg, gate, batch)
            if i < first_frame:
                continue
            _, t, ego = stream.items[i]
            pts, agents = _points_and_agents(base.sample(scn, t, ego, wild))
            fmaps = None
            if maps:
                fmaps = {"observability M^": out.m_hat[0, 0].float().cpu().numpy()}
                if out.belief is not None:
                    fmaps["belief |h| (mean over channels)"] = out.belief[0].abs().mean(0).float().cpu().numpy()
            yield ({"points": pts, "agents": agents, "gt": fin.gt_boxes, "gt_class": fin.gt_class, "pred": boxes,
                    "scores": scores, "title": f"{scn.name} frame {scn.stems[t]}  t = {0.1 * t:.1f} s ({wild.setting})"},
                   fmaps)


def animate(source, data, out, split: str = "test", scenario: str | None = None, setting: str = "async",
            maps: bool = False, max_frames: int = 0, overrides=None, progress: bool = True, first_frame: int = 0) -> Path:
    """``source``: a checkpoint / run folder, or an evaluation folder with saved predictions
    (``predictions/<setting>/index.json``). Writes ``out`` (.gif, or .mp4 with ffmpeg): the frames
    ``first_frame`` to ``max_frames`` - 1 of the scenario (0: to its end)."""
    check_output(out)
    if first_frame < 0 or (max_frames and first_frame >= max_frames):
        raise ValueError(f"--from-frame {first_frame}: expected 0 <= it < --max-frames ({max_frames}) where that is set")
    pred_index = Path(source) / "predictions" / setting / "index.json"
    if Path(source).is_dir() and pred_index.is_file():
        if maps:
            raise ValueError(f"{source}: --maps needs the model (a checkpoint); saved predictions hold no maps")
        return _from_predictions(pred_index, data, out, split, scenario, max_frames, first_frame)
    model, cfg, _ = load_trained(source, overrides, data)
    wild = wild_for(cfg, setting)
    base = CoopDataset(cfg.data, wild, split)
    scn = base.find_scenario(scenario)
    classes = GT_CLASSES if cfg.data.gt != "visible" else None
    images = [draw_frame(frame, cfg.data.eval_range, classes, maps=fmaps, map_extent=cfg.data.lidar_range)
              for frame, fmaps in stream_scenario(model, cfg, base, scn, wild, max_frames, maps, first_frame)]
    if not images:
        raise DatasetError(f"{scn.path}: --from-frame {first_frame}: the scenario has {len(scn)} frames")
    path = write_animation(images, out)
    log.info("wrote %s (%d frames of %s)", path, len(images), scn.name)
    return path


def animate_disappearance(source, data, out, split: str = "test", setting: str = "async", max_frames: int = 0,
                          progress: bool = True, margin: int = 10) -> dict | None:
    """The paper's Fig. 6, moving: the scenario of ``data`` where a vehicle stays hidden behind an
    occluder for longest (``data.stats.longest_disappearance``), streamed by the model from the
    scenario's start and drawn from ``margin`` frames before the vehicle disappears to ``margin``
    after it is seen again (at most ``max_frames`` frames where that is set), with the maps (M^,
    |h|) beside the frame and the ground truth that remembers (``data.gt: recent``, GT coloured by
    visibility class). Returns where (scenario, vehicle, frames, the frames drawn) plus ``file``,
    or None where the data has no world state."""
    from ..data.stats import longest_disappearance

    cfg = trained_config(load_checkpoint(source), ["data.gt=recent"], str(data))
    where = longest_disappearance(cfg, split)
    if where is None:
        return None
    first = max(0, where["first_frame"] - margin)
    end = where["first_frame"] + where["frames"] + margin
    if max_frames:
        end = min(end, first + max_frames)
    path = animate(source, data, out, split, where["scenario"], setting, maps=True, max_frames=end,
                   overrides=["data.gt=recent"], progress=progress, first_frame=first)
    return {**where, "drawn": [first, end], "file": str(path), "checkpoint": str(source), "setting": setting}


def _from_predictions(index: Path, data, out, split, scenario, max_frames, first_frame: int = 0) -> Path:
    import dataclasses

    from ..config import config_from_dict, upgrade_stored
    from ..eval.predictions import load_predictions

    pred = load_predictions(index)
    cfg = config_from_dict(upgrade_stored(pred["context"]["config"]), where=str(index))
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=str(data)))
    wild = wild_for(cfg, pred["setting"])
    base = CoopDataset(cfg.data, wild, split)
    scn = base.find_scenario(scenario)
    frames = [f for f in pred["frames"] if f["scenario"] == scn.name]
    if not frames:
        raise DatasetError(f"{index}: no predictions of scenario {scn.name}")
    frames = [f for f in (frames[:max_frames] if max_frames else frames) if f["frame"] >= first_frame]
    if not frames:
        raise DatasetError(f"{index}: no predictions of scenario {scn.name} from frame {first_frame} on")
    images = []
    for f in frames:
        pts, agents = _points_and_agents(base.sample(scn, f["frame"], f["ego_id"], wild))
        images.append(draw_frame({"points": pts, "agents": agents, "gt": f["gt_boxes"], "gt_class": f["gt_class"],
                                  "pred": f["pred_boxes"], "scores": f["pred_scores"],
                                  "title": f"{scn.name} frame {f['stem']}  t = {0.1 * f['frame']:.1f} s ({pred['setting']})"},
                                 cfg.data.eval_range, GT_CLASSES if f["gt_class"] is not None else None))
    return write_animation(images, out)
