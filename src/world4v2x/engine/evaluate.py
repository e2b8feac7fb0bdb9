"""Streaming inference over a split and the project's results file."""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

import numpy as np
import torch

from ..config import Config, WildConfig
from ..data import CoopDataset, StreamDataset, collate, dont_care_arrays, ground_truth_arrays, loader_iter
from ..eval import evaluate, frame_bytes, summarize_comm, temporal_stability
from ..eval.ghosts import ghost_rate
from ..data.dataset import WORLD_STATE_FILE
from ..eval.evidence import EvidenceGate
from .inference import boxes_from_output

log = logging.getLogger(__name__)


def _identity(x):
    return x


@torch.no_grad()
def run_stream(model, cfg: Config, split: str = "test", wild: WildConfig | None = None, root=None,
               max_frames: int = 0, progress: bool = True, keep_outputs=None, num_workers: int | None = None,
               scenarios=None) -> dict:
    """Streams every scenario of ``split`` (or only those named in ``scenarios``) in frame order
    (fixed ego, memory carried and reset at scenario boundaries). Returns frames (for AP /
    stability), bytes and latencies per frame.

    ``keep_outputs``: optional callable(frame_input, model_output, boxes, scores) for figures.
    """
    from tqdm import tqdm

    net = model.module if hasattr(model, "module") else model
    net.eval()
    net.reset()
    wild = wild or cfg.wild
    num_workers = cfg.train.num_workers if num_workers is None else num_workers
    base = CoopDataset(cfg.data, wild, split, root=root)
    base.prime_for_workers(num_workers)
    ds = StreamDataset(base, cfg, wild, max_frames=max_frames, scenario=scenarios)
    dev = next(net.parameters()).device
    loader = torch.utils.data.DataLoader(ds, batch_size=None, shuffle=False, num_workers=num_workers,
                                         collate_fn=_identity, generator=torch.Generator().manual_seed(0))
    frames, nbytes, lat = [], [], []
    gate = EvidenceGate(cfg)
    with loader_iter(loader) as frame_iter:
        for fin in tqdm(frame_iter, total=len(ds), desc=f"eval {split}/{wild.setting}", disable=not progress,
                        leave=False):
            batch = collate([fin]).to(dev)
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            t0 = time.perf_counter()
            out = net.step(batch)
            (boxes, scores), = boxes_from_output(out, net, cfg, gate, batch)
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            lat.append(1000.0 * (time.perf_counter() - t0))
            nbytes.append(frame_bytes(out.messages[0]) + gate.message_bytes(0))
            frames.append({"pred_boxes": boxes, "pred_scores": scores, **_gt_record(fin.gt_boxes, fin.gt_ids, fin.gt_class, fin.dc_boxes, fin.gt_age),
                           "scenario": fin.scenario, "frame": fin.frame, "ego_id": int(fin.ego_id),
                           "agent_ids": [int(a) for a in fin.agent_ids]})
            if keep_outputs is not None:
                keep_outputs(fin, out, boxes, scores)
    attach_world(frames, base)
    return {"frames": frames, "bytes": nbytes, "latency_ms": lat, "dataset": str(base.root), "stats": dict(base.stats)}


def attach_world(frames: list, base: CoopDataset) -> bool:
    """Adds to each frame ``world_boxes`` (every vehicle of the world state, ego frame) and
    ``ego_pose`` (ego LiDAR to world), what the ghost rate needs, where every scenario of the
    frames has a world state (simulated data); False (nothing added) elsewhere."""
    scns = {s.name: s for s in base.scenarios}
    names = {f["scenario"] for f in frames}
    if not frames or any(n not in scns or not (scns[n].path / WORLD_STATE_FILE).is_file() for n in names):
        return False
    if any("stem" in f and (f["frame"] >= len(scns[f["scenario"]].stems) or scns[f["scenario"]].stems[f["frame"]] != f["stem"])
           for f in frames):
        return False  # saved predictions of other data under the same scenario names
    for f in frames:
        f["world_boxes"], f["ego_pose"] = base.world_vehicles(scns[f["scenario"]], int(f["frame"]), int(f["ego_id"]))
    return True


def _gt_record(boxes, ids, cls, dc=None, age=None) -> dict:
    rec = {"gt_boxes": boxes.astype(np.float64), "gt_ids": ids, "gt_class": cls}
    if dc is not None:  # data.gt: recent
        rec["dc_boxes"] = dc.astype(np.float64)
    if age is not None:  # data.gt: all / recent
        rec["gt_age"] = np.asarray(age, np.int64)
    return rec


def _root(cfg: Config, root) -> str:
    return str(Path(root if root is not None else cfg.data.root).resolve())


class StreamCache:
    """Streamed runs kept for reuse within one job (the main job streams the same setting for its
    table, its visibility figure, the sweeps' default points and the bandwidth curves' own levels).

    A run is a function of the weights, the configuration, the split, the wild setting, the data
    root and the device: the model is reset at the start, the loader is deterministic and every
    draw is seeded per frame (tested on a CPU: a run repeated in a fresh model, or cut to its first
    frames, gives the same boxes bit for bit). So a request whose key equals a kept run's is served by that
    run, or by its first ``max_frames`` frames, instead of being streamed again. ``source`` names
    the checkpoint the model was loaded from; the caller keeps one model per source.
    """

    def __init__(self):
        self._runs: list[tuple[tuple, Config, WildConfig, dict, bool]] = []
        self.hits = 0

    @staticmethod
    def _key(source, model, split: str, root: str) -> tuple:
        net = model.module if hasattr(model, "module") else model
        return str(Path(str(source)).resolve()), split, root, str(next(net.parameters()).device)

    def get(self, source, model, cfg: Config, split: str, wild: WildConfig, root=None, max_frames: int = 0) -> dict | None:
        key = self._key(source, model, split, _root(cfg, root))
        for k, c, w, run, complete in self._runs:
            if k != key or c != cfg or w != wild:
                continue
            n = len(run["frames"])
            if complete or (max_frames and n >= max_frames):  # the whole stream, or enough of it
                self.hits += 1
                return prefix_run(run, max_frames) if max_frames and n > max_frames else run
        return None

    def put(self, source, model, cfg: Config, split: str, wild: WildConfig, run: dict, root=None, max_frames: int = 0) -> None:
        complete = not max_frames or len(run["frames"]) < max_frames
        self._runs.append((self._key(source, model, split, _root(cfg, root)), cfg, wild, run, complete))


def prefix_run(run: dict, n: int) -> dict:
    """The first ``n`` frames of a run: what ``run_stream(..., max_frames=n)`` streams. The loader
    counters cover the whole run, so they are left out."""
    return {**run, "frames": run["frames"][:n], "bytes": run["bytes"][:n], "latency_ms": run["latency_ms"][:n],
            "stats": {"note": f"the first {n} frames of a kept run of {len(run['frames'])}: loader counters not split"}}


def cached_stream(cache: StreamCache | None, source, model, cfg: Config, split: str, wild: WildConfig, root=None,
                  max_frames: int = 0, progress: bool = True) -> dict:
    """A kept run of ``cache`` with this key, else ``run_stream`` (not kept: the caller puts what
    it will ask for again)."""
    if cache is not None and (run := cache.get(source, model, cfg, split, wild, root, max_frames)) is not None:
        return run
    return run_stream(model, cfg, split, wild, root=root, max_frames=max_frames, progress=progress)


def relabel(run: dict, cfg: Config, wild: WildConfig, split: str, root=None) -> dict:
    """The run's detections against the ground truth ``cfg.data`` defines (e.g. ``data.gt: all``):
    the model never sees the ground truth, so only the labels change. Each frame's ground truth
    is built by the loader's own ``sample`` (the clouds are read, not voxelised); the run's frames
    must be the stream's first frames, in its order (checked)."""
    base = CoopDataset(cfg.data, wild, split, root=root)
    items = list(base.stream())
    if len(run["frames"]) > len(items):
        raise ValueError(f"relabel: a run of {len(run['frames'])} frames, {base.root}/{split} streams {len(items)}")
    frames = []
    for rec, (scn, t, ego) in zip(run["frames"], items):
        if (rec["scenario"], rec["frame"]) != (scn.name, t):
            raise ValueError(f"relabel: the run's frame {rec['scenario']}/{rec['frame']} is not the stream's "
                             f"{scn.name}/{t} ({base.root}/{split})")
        sample = base.sample(scn, t, ego, wild)
        rec = {k: v for k, v in rec.items() if k not in ("dc_boxes", "gt_age")}
        frames.append({**rec, **_gt_record(*ground_truth_arrays(sample), dont_care_arrays(sample), sample.gt_age)})
    return {**run, "frames": frames}


def results_dict(run: dict, cfg: Config, wild: WildConfig, split: str, model_desc: dict) -> dict:
    """The content of results.json: AP (both orders), stability, communication, latency, context."""
    return {**run_figures(run, cfg.data.gt, cfg.post.score_threshold), **run_context(run, cfg, wild, split, model_desc)}


def run_figures(run: dict, gt: str, score_threshold: float | None = None) -> dict:
    """What results.json measures of a streamed run (or of saved predictions): AP in both orders
    with the per-scenario match records, recall by visibility where the GT has classes, the
    ghost rate where the frames carry the world state (``score_threshold``: the run's
    ``post.score_threshold``), temporal stability, communication, latency."""
    res = evaluate(run["frames"], per_scenario=True)
    if score_threshold is not None and (ghosts := ghost_rate(run["frames"], score_threshold)) is not None:
        res["ghosts"] = ghosts
    if gt == "recent":
        dets = sum(len(f["pred_scores"]) for f in run["frames"])
        res["dont_care"] = {"boxes": int(sum(len(f.get("dc_boxes", ())) for f in run["frames"])),
                            "detections_removed": int(dets - res["num_pred"])}
    if gt in ("all", "recent"):
        from ..eval import ap_by_distance, recall_by_visibility
        from ..eval.visibility import recall_by_age, recall_classes, recall_counts

        res["recall_by_visibility"] = recall_by_visibility(run["frames"])
        if (by_age := recall_by_age(run["frames"])) is not None:
            res["recall_by_age"] = by_age
        res["recall_counts"] = {"classes": recall_classes(run["frames"]), "thresholds": ["0.5", "0.7"],
                                "per_scenario": recall_counts(run["frames"])}
        res["ap_by_distance"] = ap_by_distance(run["frames"])
    lat = np.asarray(run["latency_ms"]) if run["latency_ms"] else np.zeros(1)
    return {
        **res,
        "stability": temporal_stability(run["frames"]),
        "communication": summarize_comm(run["bytes"]),
        "latency_ms_per_frame": {"median": float(np.median(lat)), "mean": float(lat.mean()), "frames": len(run["latency_ms"])},
        "frames": len(run["frames"]),
    }


def run_context(run: dict, cfg: Config, wild: WildConfig, split: str, model_desc: dict) -> dict:
    """What results.json says of a run besides its figures: data, setting, protocol, model."""
    return {
        "dataset": run["dataset"],
        "split": split,
        "setting": dataclasses.asdict(wild) | {"delay_frames": wild.delay_frames},
        "eval_range": list(cfg.data.eval_range),
        "ground_truth": cfg.data.gt,
        **({"recent_frames": cfg.data.recent_frames} if cfg.data.gt != "visible" else {}),
        "protocol": {"name": cfg.data.protocol, "max_agents": cfg.data.max_agents, "comm_range_m": cfg.data.comm_range,
                     "test_ego": ("first agent of OpenCOOD's string order of the folder names" if cfg.data.protocol == "opencood"
                                  else "smallest CAV id")},
        "ap_orders": {"local": "per-frame lists concatenated in frame order (OpenCOOD default, OPV2V paper)",
                      "global": "all detections of the split sorted by score (standard)"},
        "model": model_desc,
        # the post-processing that made the boxes (score threshold, NMS, evidence gate, confirmation)
        "post": dataclasses.asdict(cfg.post),
        "loader_stats": run["stats"],
    }


def results_from_predictions(path) -> dict:
    """A results.json entry recomputed from predictions saved by ``eval --save-predictions``
    (a ``predictions/<setting>`` folder or its index.json): the same figures, the same context."""
    from ..eval.predictions import load_predictions

    pred = load_predictions(path)
    ctx = pred["context"]["results"]
    if pred["frames"] and pred["frames"][0].get("world_boxes") is None:
        _attach_recorded_world(pred["frames"], pred["context"])
    run = {"frames": pred["frames"], "bytes": [f["bytes"] for f in pred["frames"]],
           "latency_ms": [f["latency_ms"] for f in pred["frames"]]}
    post = (pred["context"].get("config") or {}).get("post") or {}
    return {**run_figures(run, ctx["ground_truth"], post.get("score_threshold")), **ctx}


def _attach_recorded_world(frames: list, context: dict) -> None:
    """Predictions saved without the world state: read it from the dataset their context names,
    where that folder is still there and holds the same frames (else no ghost rate)."""
    from ..config import config_from_dict, upgrade_stored
    from ..data.dataset import DatasetError

    root, split = context["results"].get("dataset"), context["results"].get("split")
    if not root or not split or not (Path(root) / split).is_dir() or "config" not in context:
        return
    try:
        cfg = config_from_dict(upgrade_stored(context["config"]), "the predictions' stored config")
        if not attach_world(frames, CoopDataset(cfg.data, cfg.wild, split, root=root)):
            log.info("%s/%s: not the predictions' frames or no world state; no ghost rate", root, split)
    except DatasetError as exc:
        log.info("no ghost rate: %s", exc)


class ResultsReadError(ValueError):
    """Results (a results.json or saved predictions) cannot be read; the message names the path."""


def read_results(path) -> dict:
    """``{setting: results}`` from results.json (or its folder), or from saved predictions (``eval
    --save-predictions``): a predictions folder ``.../predictions`` (both settings) or
    ``.../predictions/<setting>``; an eval folder without results.json is read from its predictions.
    A gzipped copy (``results.json.gz``, or a folder holding one, as kept in ``results/``) reads the same."""
    import gzip
    import json

    from ..eval.predictions import PredictionsError

    p = Path(path)
    try:
        if p.is_dir() and (p / "index.json").is_file():
            r = results_from_predictions(p)
            return {r["setting"]["setting"]: r}
        if p.is_dir() and not (p / "results.json").exists() and (p / "results.json.gz").is_file():
            p = p / "results.json.gz"
        pred = p if p.name == "predictions" else (p / "predictions" if p.is_dir() and not (p / "results.json").exists() else None)
        if pred is not None and pred.is_dir():
            out = {}
            for sub in sorted(pred.iterdir()):
                if (sub / "index.json").is_file():
                    r = results_from_predictions(sub)
                    out[r["setting"]["setting"]] = r
            if out:
                return out
            raise ResultsReadError(f"{pred}: holds no predictions (predictions/<setting>/index.json)")
        p = p / "results.json" if p.is_dir() else p
        if p.name.endswith(".gz"):
            with gzip.open(p, "rt") as fh:
                return json.load(fh)
        return json.loads(p.read_text())
    except (OSError, EOFError, json.JSONDecodeError) as exc:
        raise ResultsReadError(f"{p}: cannot read results ({exc})") from None
    except PredictionsError as exc:
        raise ResultsReadError(str(exc)) from None


def wild_for(cfg: Config, setting: str) -> WildConfig:
    """The config's wild block with the setting switched (sync: no delay, exact poses)."""
    return dataclasses.replace(cfg.wild, setting=setting)


def describe_model(model, cfg: Config, source: str, backend: str = "torch") -> dict:
    """The results file's ``model`` section: the row, its stages, parameters, where it came
    from and what ran it (``torch``, ``onnxruntime`` or ``onnxruntime-int8``)."""
    net = model.module if hasattr(model, "module") else model
    return {"name": cfg.name, "method": cfg.model.method, "mode": cfg.model.mode, "fusion": cfg.model.fusion.type,
            "comm": cfg.model.comm.type,
            "som": cfg.model.som.enabled, "tce": cfg.model.tce.enabled, "cdr": cfg.model.cdr.enabled,
            "cdr_steps": cfg.model.cdr.steps, "bev_cell_m": [float(c) for c in cfg.bev_cell], "params": int(sum(p.numel() for p in net.parameters())), "source": str(source),
            "backend": backend}


class ResultsExistError(ValueError):
    """An output folder or file already holds results that a command would replace."""


def refuse_existing(out, names, force: bool, command: str) -> None:
    """Before any work: ``out`` (a folder) must not hold any of ``names`` unless ``force``.
    Results are written under temporary names and renamed, so a refused or failed run leaves
    what was there as it was."""
    out = Path(out)
    held = [n for n in names if (out / n).exists()]
    if held and not force:
        raise ResultsExistError(f"{out}: already holds results ({', '.join(held[:3])}{', ...' if len(held) > 3 else ''}) "
                                f"that {command} would replace; pass --force to replace them, or choose another --out")


def write_json(obj, path) -> None:
    import json
    import os

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(obj, indent=2, default=float))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # the previous file at ``path`` stays as it was
        raise


def evaluate_checkpoint(path, data, split="test", settings=("sync", "async"), overrides=None, out_dir=None,
                        save_vis=False, progress=True, max_frames=0, force: bool = False,
                        save_predictions: bool = False, backend: str = "torch", onnx_dir=None, int8: bool = False) -> dict:
    """``world4v2x eval``: streams ``split`` for each setting, writes ``results.json``,
    ``results.md`` and OpenCOOD's ``eval.yaml`` / ``eval_global_sort.yaml`` (the first setting;
    the second as ``eval_<setting>.yaml`` / ``eval_<setting>_global_sort.yaml``); with
    ``save_predictions`` every frame's boxes under ``predictions/<setting>/``. An ``out_dir``
    that already holds results is refused unless ``force``. ``backend`` "onnxruntime" streams the
    exported graphs (``onnx_dir``, else beside the checkpoint, else exported on the fly; ``int8``:
    the quantised agent graph) instead of the PyTorch model."""
    from ..eval import ap_table, method_table, opencood_eval, visibility_table
    from .inference import load_trained
    from .report import VisCollector, extras_line

    model, cfg, ck = load_trained(path, overrides, data)
    if backend != "torch" and save_vis:
        raise ValueError("--save-vis draws the PyTorch model's maps; it runs with --backend torch only")
    runner = model
    if backend != "torch" or int8 or onnx_dir is not None:
        from ..deploy.runtime import load_backend

        runner = load_backend(backend, ck["path"], model, cfg, overrides, onnx_dir, int8)
    out = Path(out_dir) if out_dir else Path("runs") / f"eval_{cfg.name}_{split}"
    yamls = [n for i, s in enumerate(settings) for n in _opencood_names(i, s)]
    refuse_existing(out, ["results.json", "results.md", *yamls, "predictions"], force, "this evaluation")
    out.mkdir(parents=True, exist_ok=True)
    all_res = {}
    for i, setting in enumerate(settings):
        wild = wild_for(cfg, setting)
        vis = VisCollector(cfg) if save_vis else None
        run = run_stream(runner, cfg, split, wild, max_frames=max_frames, progress=progress, keep_outputs=vis)
        desc = describe_model(model, cfg, ck["path"], backend + ("-int8" if int8 else ""))
        all_res[setting] = results_dict(run, cfg, wild, split, desc)
        oc = opencood_eval(run["frames"])
        for name, order in zip(_opencood_names(i, setting), ("local", "global")):
            _write_yaml(oc[order], out / name)
        if save_predictions:
            save_run_predictions(run, cfg, wild, split, desc, out, setting)
        if vis is not None:
            vis.save(out, f"{cfg.name}_{setting}")
    write_json(all_res, out / "results.json")
    md = [f"# {cfg.name} on {data} ({split})\n", f"Protocol: `data.protocol={cfg.data.protocol}` "
          f"(test ego: {all_res[settings[0]]['protocol']['test_ego']}; at most {cfg.data.max_agents} agents, "
          f"{cfg.data.comm_range:g} m).\n"]
    for setting, r in all_res.items():
        md.append(ap_table(r, f"{setting}"))
        md.append(extras_line(r))
        md.append(visibility_table(r))
    md.append(method_table({cfg.name: all_res}))
    (out / "results.md").write_text("\n".join(md))
    print("\n".join(md))  # the command's own output: the table
    log.info("wrote %s", out / "results.json")
    return all_res


def save_run_predictions(run: dict, cfg: Config, wild: WildConfig, split: str, desc: dict, out, setting: str) -> None:
    """A streamed run's boxes under ``out/predictions/<setting>/`` with what results.json would say
    of it (``eval --save-predictions``; ``compare`` and ``table`` read the folder)."""
    from ..config import config_to_dict
    from ..data.dataset import index_split
    from ..eval.predictions import save_predictions

    stems = {s.name: s.stems for s in index_split(cfg.data.root, split)}
    context = {"results": run_context(run, cfg, wild, split, desc), "config": config_to_dict(cfg)}
    save_predictions(run, Path(out) / "predictions", setting, context, stems)


def _opencood_names(i: int, setting: str) -> tuple[str, str]:
    """OpenCOOD's file names for the i-th evaluated setting: its inference writes ``eval.yaml``
    (local order) and ``eval_global_sort.yaml``; a second setting takes its name as a suffix."""
    stem = "eval" if i == 0 else f"eval_{setting}"
    return f"{stem}.yaml", f"{stem}_global_sort.yaml"


def _write_yaml(obj, path) -> None:
    import os

    import yaml

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(yaml.safe_dump(obj, sort_keys=False))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
