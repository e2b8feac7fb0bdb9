"""``world4v2x eval`` and the main job ``world4v2x demo``."""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

import torch

from ..config import Config, config_from_dict, config_to_dict, load_config, merge_dicts, parse_overrides
from ..eval import ap_table, method_table, visibility_table
from ..models import build_model
from .checkpoint import checkpoint_config, load_checkpoint, load_model_state
from .evaluate import StreamCache, cached_stream, describe_model, relabel, results_dict, run_stream, wild_for, write_json
from .train import default_device, to_memory_format, train

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[3]


# what may change on a trained checkpoint: the setting it is evaluated in, the protocol, the
# post-processing, how it runs. Anything else (voxel size, ranges of the grid, channels, the
# stages ...) changes what the weights mean and is refused.
EVAL_OVERRIDABLE = ("wild.", "data.root", "data.eval_range", "data.comm_range", "data.max_agents", "data.protocol",
                    "data.use_cache", "data.gt", "data.recent_frames", "post.", "compute.", "model.cdr.inference_noise", "model.head.top_k",
                    "train.num_workers",
                    # bandwidth settings: what is sent, not what the weights mean (engine/bandwidth.py)
                    "model.comm.threshold", "model.comm.sample_ratio", "model.comm.cluster_ratio",
                    "model.comm.change_threshold", "model.comm.min_weight")


def _flat_keys(d: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.extend(_flat_keys(v, key + ".") if isinstance(v, dict) else [key])
    return out


def check_eval_overrides(overrides: list[str], where: str) -> dict:
    """Parses ``key=value`` overrides for a trained model; refuses the keys that would change
    what its weights mean (naming them and listing what is allowed)."""
    parsed = parse_overrides(overrides)
    bad = [k for k in _flat_keys(parsed) if not any(k == a or (a.endswith(".") and k.startswith(a)) for a in EVAL_OVERRIDABLE)]
    if bad:
        from ..config import ConfigError

        raise ConfigError(f"{where}: override(s) {', '.join(bad)} would change what the trained weights mean; on a "
                          f"checkpoint only these may change: {', '.join(a + '*' if a.endswith('.') else a for a in EVAL_OVERRIDABLE)}")
    return parsed


def trained_config(ck: dict, overrides: list[str] | None = None, data_root: str | None = None, name: str | None = None):
    """A checkpoint's stored config with eval-safe overrides (``check_eval_overrides``), the data
    root and the row name applied, checked again as a whole."""
    raw = config_to_dict(checkpoint_config(ck))
    if overrides:
        raw = merge_dicts(raw, check_eval_overrides(overrides, f"{ck['path']} + command line"))
    if data_root is not None:
        raw["data"]["root"] = str(data_root)
    if name is not None:
        raw["name"] = name
    return config_from_dict(raw, where=f"{ck['path']} + command line")


def load_trained(path, overrides: list[str] | None = None, data_root: str | None = None, device=None):
    """Checkpoint (file or run folder) -> (model on ``device``, its config with overrides applied)."""
    ck = load_checkpoint(path, map_location="cpu")
    cfg = trained_config(ck, overrides, data_root)
    model = build_model(cfg)
    load_model_state(model, ck)
    dev = torch.device(device) if device is not None else default_device()
    to_memory_format(model.to(dev), cfg, dev).eval()
    return model, cfg, ck


def evaluate_checkpoint(path, data, split="test", settings=("sync", "async"), overrides=None, out_dir=None,
                        save_vis=False, progress=True, max_frames=0) -> dict:
    """Streams ``split`` for each setting, writes ``results.json`` and ``results.md``."""
    model, cfg, ck = load_trained(path, overrides, data)
    out = Path(out_dir) if out_dir else Path("runs") / f"eval_{cfg.name}_{split}"
    out.mkdir(parents=True, exist_ok=True)
    all_res = {}
    for setting in settings:
        wild = wild_for(cfg, setting)
        vis = _VisCollector(cfg) if save_vis else None
        run = run_stream(model, cfg, split, wild, max_frames=max_frames, progress=progress, keep_outputs=vis)
        all_res[setting] = results_dict(run, cfg, wild, split, describe_model(model, cfg, ck["path"]))
        if vis is not None:
            vis.save(out, f"{cfg.name}_{setting}")
    write_json(all_res, out / "results.json")
    md = [f"# {cfg.name} on {data} ({split})\n", f"Protocol: `data.protocol={cfg.data.protocol}` "
          f"(test ego: {all_res[settings[0]]['protocol']['test_ego']}; at most {cfg.data.max_agents} agents, "
          f"{cfg.data.comm_range:g} m).\n"]
    for setting, r in all_res.items():
        md.append(ap_table(r, f"{setting}"))
        md.append(_extras_line(r))
        md.append(visibility_table(r))
    md.append(method_table({cfg.name: all_res}))
    (out / "results.md").write_text("\n".join(md))
    print("\n".join(md))  # the command's own output: the table
    log.info("wrote %s", out / "results.json")
    return all_res


def _extras_line(r: dict) -> str:
    s, c, lat = r["stability"], r["communication"], r["latency_ms_per_frame"]
    return (f"stability: flip rate {s['flip_rate']:.3f} over {s['pairs']} consecutive GT pairs, centre jitter "
            f"{s['centre_jitter_m']:.3f} m; communication {c['mean_mb_per_frame']:.3f} MB/frame "
            f"(log2 bytes {c['log2_bytes']:.1f}); latency {lat['median']:.1f} ms/frame (median)\n")


def agents_in_ego_frame(fin) -> list:
    """[(x, y, "ego"|"CAV"|"RSU", id)] of a frame's agents at their transmitted poses, ego frame."""
    from ..geometry import relative_transform

    out = []
    for k, (pose, rsu, aid) in enumerate(zip(fin.poses, fin.is_rsu, fin.agent_ids)):
        t = relative_transform(pose, fin.poses[0])
        out.append((float(t[0, 3]), float(t[1, 3]), "ego" if k == 0 else ("RSU" if rsu else "CAV"), aid))
    return out


class _VisCollector:
    """Keeps a few consecutive frames of the first scenario for the figures."""

    def __init__(self, cfg: Config, start: int = 4, count: int = 4):
        self.cfg, self.start, self.count = cfg, start, count
        self.rows, self.maps, self.scenario = [], None, None
        self.map_agents, self.map_gt = [], None

    def __call__(self, fin, out, boxes, scores):
        if self.scenario is None:
            self.scenario = fin.scenario
        if fin.scenario != self.scenario or not self.start <= fin.frame < self.start + self.count:
            return
        agents = agents_in_ego_frame(fin)
        self.rows.append({"gt": fin.gt_boxes, "pred": boxes, "scores": scores, "title": f"frame {fin.frame}",
                          "agents": agents})
        if self.maps is None:
            self.maps = {"observability M^": out.m_hat[0, 0].cpu().numpy()}
            if out.belief is not None:
                self.maps["temporal belief |h| (mean over channels)"] = out.belief[0].abs().mean(0).cpu().numpy()
            self.map_agents, self.map_gt = agents, fin.gt_boxes

    def save(self, out: Path, tag: str):
        from ..viz import plot_detection_sequence, plot_maps

        if self.rows:
            plot_detection_sequence([(tag, self.rows)], out / f"{tag}_detections.png", self.cfg.data.eval_range)
        if self.maps:
            plot_maps(self.maps, out / f"{tag}_maps.png", self.cfg.data.lidar_range, self.map_agents, self.map_gt)


# ----------------------------------------------------------------------------------------------
# the main job
# ----------------------------------------------------------------------------------------------

# The rows of the report, in the paper's order: name -> (config, what the row is). The shipped
# checkpoints are checkpoints/demo/<name>.pt. The Table 2 rows are on the preset's 0.8 m BEV grid;
# the `_coarse` pair, the attention pair and the comparison methods on the earlier 1.6 m grid
# (shipped before the preset moved; not yet retrained): each row is compared with the World4V2X
# row of its own grid (``WORLD4V2X_ROWS``).
DEMO_ROWS = {
    "world4v2x": ("demo", "Model 0: SOM + TCE + CDR (full)"),
    "no_som": ("demo_no_som", "Model 1: no SOM"),
    "no_tce": ("demo_no_tce", "Model 2: no TCE"),
    "framewise": ("demo_framewise", "Model 3: SOM + max fusion (frame-wise)"),
    "maxfuse": ("demo_maxfuse", "max fusion, no SOM (F-Cooper-style)"),
    "single": ("demo_single", "single agent (no communication)"),
    "world4v2x_coarse": ("demo_coarse", "Model 0 on the earlier 1.6 m grid (experiment)"),
    "framewise_coarse": ("demo_framewise_coarse", "Model 3 on the 1.6 m grid (control of the experiment)"),
    "world4v2x_attention": ("demo_w_attention", "Model 0 with attention aggregation of X^, 1.6 m grid (experiment)"),
    "framewise_attention": ("demo_framewise_attention", "Model 3 with attention aggregation, 1.6 m grid (control)"),
}
# The comparison methods of the paper's Table 1 and the field's classic rows (models/baselines),
# trained with the same recipe (checkpoints/demo/README.md), shipped at 1.6 m cells. CoST and
# Confidence-V2X are rebuilt from their published descriptions, without their code.
COMPARISON_ROWS = {
    "late": ("demo_late", "late fusion (boxes, one NMS in the ego frame)"),
    "early": ("demo_early", "early fusion (raw points merged)"),
    "attfuse": ("demo_attfuse", "AttFuse (per-cell attention)"),
    "v2xvit": ("demo_v2xvit", "V2X-ViT"),
    "where2comm": ("demo_where2comm", "Where2comm (confidence-selected cells)"),
    "select2col": ("demo_select2col", "Select2Col"),
    "ermvp": ("demo_ermvp", "ERMVP (sampled + clustered cells)"),
    "cost": ("demo_cost", "CoST, rebuilt from the published description"),
    "confidence_v2x": ("demo_confidence_v2x", "Confidence-V2X, rebuilt from a one-line description"),
}
ALL_ROWS = {**DEMO_ROWS, **COMPARISON_ROWS}
# The World4V2X rows every other row is compared with: the first of these on the row's own BEV grid.
WORLD4V2X_ROWS = ("world4v2x", "world4v2x_coarse")
# Each experiment row against its own control (the same change made to Model 3): what TCE + CDR add
# under that change. The report prints these pairs besides every row against World4V2X.
EXPERIMENT_PAIRS = (("world4v2x", "framewise"), ("world4v2x_coarse", "framewise_coarse"),
                    ("world4v2x_attention", "framewise_attention"))


def world4v2x_reference(name: str, results: dict) -> str | None:
    """The World4V2X row that ``name`` is compared with: the first of ``WORLD4V2X_ROWS`` evaluated
    on the same BEV cell size (a row at 1.6 m cells against World4V2X at 0.8 m would mostly
    measure the grid), or None when there is none. A World4V2X row has no reference."""
    if name in WORLD4V2X_ROWS:
        return None
    cell = _bev_cell(results, name)
    for ref in WORLD4V2X_ROWS:
        if ref in results and _bev_cell(results, ref) == cell:
            return ref
    return None


def _bev_cell(results: dict, name: str) -> list | None:
    """The BEV cell size (m) a row was evaluated at, as its results record it (None if absent)."""
    return results[name]["sync"]["model"].get("bev_cell_m")


@dataclasses.dataclass
class TrainStep:
    """One training of the recipe: ``name`` (its run folder), its config, overrides, and the
    earlier step whose weights it starts from (``train.init_from``), or None."""

    name: str
    config: str
    overrides: tuple = ()
    init_from: str | None = None


def demo_recipe(pre_epochs: int = 3, ft_epochs: int = 2, ft_lr: float = 5e-4) -> list[TrainStep]:
    """The training recipe of the demo rows (checkpoints/demo/README.md): a frame-wise Model 3 is
    trained first; every cooperative row is then fine-tuned from it for the same number of steps
    at the same learning rate, Model 3 itself included, so that rows differ only by their method
    and no row sees more training than another. Single-agent detection trains on its own for the
    same total length. ``demo --train`` uses a short version; the shipped checkpoints a longer one."""
    ft = (f"train.epochs={ft_epochs}", f"train.lr={ft_lr}")
    steps = [TrainStep("framewise_pre", "demo_framewise", (f"train.epochs={pre_epochs}",))]
    for name in ("world4v2x", "no_som", "no_tce", "framewise", "maxfuse"):
        steps.append(TrainStep(name, DEMO_ROWS[name][0], ft, "framewise_pre"))
    steps.append(TrainStep("single", "demo_single", (f"train.epochs={pre_epochs + ft_epochs}",)))
    return steps


def _ensure_data(data: Path, preset: str, workers: int, progress: bool, splits=("train", "validate", "test"),
                 seed: int = 0) -> None:
    """Simulates (``seed``) and caches the splits not yet there; a marker file lists what is
    complete. A folder without the marker whose split folders all exist is used as it is."""
    from ..data import prepare_cache
    from ..sim import simulate_dataset

    marker = data / ".world4v2x-demo-complete"
    have = []
    if marker.is_file():
        try:
            have = json.loads(marker.read_text()).get("splits", ["train", "validate", "test"])
        except json.JSONDecodeError:
            have = []
    elif data.is_dir() and all((data / sp).is_dir() for sp in splits):
        log.info("using the dataset in %s as it is (no demo marker)", data)
        return
    todo = [s for s in splits if s not in have]
    if not todo:
        log.info("using the simulated dataset in %s", data)
        return
    t = time.time()
    simulate_dataset(data, preset, seed=seed, workers=workers, progress=progress, splits=todo)
    prepare_cache(data, splits=tuple(todo), progress=progress)
    marker.write_text(json.dumps({"preset": preset, "seed": seed, "splits": sorted(set(have) | set(todo)),
                                  "seconds": time.time() - t}))


SWEEP_ROWS = ("world4v2x", "framewise", "single")
BANDWIDTH_ROWS = ("world4v2x", "world4v2x_coarse", "where2comm", "ermvp", "confidence_v2x")


def run_demo(out="runs/demo", data="data/demo", train_models=False, progress=True, workers=2, rows=None,
             recipe=None, overrides=(), preset="demo", checkpoints_dir=None, seed: int = 0, sweep_frames: int = 160,
             sweep_levels: dict | None = None, bandwidth_levels: dict | None = None) -> Path:
    """The main job: simulate the demo data, evaluate the shipped checkpoints (or, with
    ``train_models``, train the recipe from scratch), compare every row with World4V2X by a paired
    bootstrap over the test scenarios, write report.md with the figures.

    ``rows`` / ``recipe`` / ``overrides`` / ``preset`` / ``checkpoints_dir`` / ``sweep_levels`` ({kind:
    levels}, only those kinds) exist for tests.
    """
    t0 = time.time()
    out, data = Path(out), Path(data)
    out.mkdir(parents=True, exist_ok=True)
    rows = rows or (DEMO_ROWS if train_models else ALL_ROWS)
    _ensure_data(data, preset, workers, progress, ("train", "validate", "test") if train_models else ("test",), seed)
    timings = {"simulate_and_cache_s": time.time() - t0}
    ckpts, missing = {}, []
    if train_models:
        runs = {}
        for st in recipe or demo_recipe():
            extra = [f"data.root={data}", *st.overrides, *overrides]
            if st.init_from:
                extra.append(f"train.init_from={runs[st.init_from]}")
            cfg = load_config(st.config, extra)
            t = time.time()
            info = train(cfg, out / st.name, progress=progress)
            timings[f"train_{st.name}_s"] = time.time() - t
            runs[st.name] = out / st.name / "latest.pt"
            log.info("%s: %d steps in %.1f min", st.name, info["steps"], info["minutes"])
        ckpts = {name: runs[name] for name in rows if name in runs}
        missing = [name for name in rows if name not in runs]
    else:
        shipped = Path(checkpoints_dir) if checkpoints_dir else REPO / "checkpoints" / "demo"
        for name in rows:
            ck = shipped / f"{name}.pt"
            if ck.is_file():
                ckpts[name] = ck
            else:
                missing.append(name)
        if not ckpts:
            raise FileNotFoundError(f"{shipped}: no shipped checkpoint of {', '.join(rows)}; run `world4v2x demo --train`")

    results, models_sw, vis_rows, maps, fig_cfg = {}, {}, [], None, None
    cache = StreamCache()  # the async runs serve the visibility figure, the sweeps' and the bandwidth curves' own points
    t = time.time()
    for name, ck in ckpts.items():
        model, cfg, _ = load_trained(ck, data_root=str(data))
        fig_cfg = fig_cfg or cfg
        results[name] = {}
        for setting in ("sync", "async"):
            collect = _VisCollector(cfg) if setting == "async" else None
            run = run_stream(model, cfg, "test", wild_for(cfg, setting), progress=progress, keep_outputs=collect)
            if setting == "async" and name in SWEEP_ROWS + BANDWIDTH_ROWS:
                cache.put(ck, model, cfg, "test", wild_for(cfg, setting), run)
            results[name][setting] = results_dict(run, cfg, wild_for(cfg, setting), "test", describe_model(model, cfg, ck))
            if collect is not None and name in ("world4v2x", "framewise", "single"):
                vis_rows.append((name, collect.rows))
                if name == "world4v2x":
                    maps = collect
        if name in SWEEP_ROWS:
            models_sw[name] = (model, cfg, ck)
    timings["evaluate_s"] = time.time() - t
    # what a world model is for: recall by visibility (every vehicle as GT) and the robustness sweeps
    t = time.time()
    visibility, sweeps = {}, {}
    has_world = any((p / "world_state.json").is_file() for p in (data / "test").iterdir() if p.is_dir())
    for name, (model, cfg, ck) in models_sw.items():
        if has_world:
            # the async run against every vehicle as ground truth: the same detections, relabelled
            c_all = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, gt="all"))
            w = wild_for(cfg, "async")
            run = cached_stream(cache, ck, model, cfg, "test", w, progress=progress)
            visibility[name] = results_dict(relabel(run, c_all, w, "test"), c_all, w, "test", {})
    from .sweep import SWEEPS, plot_sweep, sweep

    for kind in (SWEEPS if sweep_levels is None else sweep_levels):
        levels = None if sweep_levels is None else sweep_levels[kind]
        sweeps[kind] = sweep(models_sw, data, kind, "test", levels=levels, progress=progress, max_frames=sweep_frames,
                             cache=cache)
        plot_sweep(sweeps[kind], kind, out / f"sweep_{kind}.png")
    curves = {n: [(p["level"], p["ap"]["0.7"]["global"]) for p in pts] for n, pts in sweeps.get("noise", {}).items()}
    from .bandwidth import bandwidth_curve, plot_bandwidth

    bandwidth = bandwidth_curve({n: ck for n, ck in ckpts.items() if n in BANDWIDTH_ROWS}, data, "test",
                                max_frames=sweep_frames, progress=progress, levels=bandwidth_levels, cache=cache)
    if bandwidth:
        plot_bandwidth(bandwidth, out / "bandwidth.png")
    timings["visibility_and_sweeps_s"] = time.time() - t
    reused = cache.hits
    # every row against World4V2X, and each World4V2X variant against its own Model 3 control
    done: dict = {}
    references = {n: r for n in results if (r := world4v2x_reference(n, results))}
    comparisons = {b: c for (_, b), c in _compare_pairs(results, [(r, n) for n, r in references.items()], done).items()}
    pair_cmp = _compare_pairs(results, EXPERIMENT_PAIRS, done)
    timings["total_s"] = time.time() - t0

    from ..viz import plot_detection_sequence, plot_maps, plot_noise_curve

    if vis_rows:
        plot_detection_sequence(vis_rows, out / "fig5_detections.png", fig_cfg.data.eval_range)
    if maps is not None and maps.maps:
        plot_maps(maps.maps, out / "fig6_maps.png", fig_cfg.data.lidar_range, maps.map_agents, maps.map_gt)
    if curves:
        plot_noise_curve(curves, out / "fig4_pose_noise.png")
    slim = {n: {s: {k: v for k, v in r.items() if k != "per_scenario"} for s, r in rs.items()} for n, rs in results.items()}
    vis_slim = {n: {k: r[k] for k in ("recall_by_visibility", "ap_by_distance", "num_gt", "ap")} for n, r in visibility.items()}
    write_json({"results": slim, "comparisons_vs_world4v2x": comparisons, "comparison_reference": references,
                "comparisons_pairs": {f"{a} - {b}": c for (a, b), c in pair_cmp.items()}, "pose_noise_ap07_global": curves,
                "visibility_async": vis_slim, "sweeps": sweeps, "sweep_frames": sweep_frames, "bandwidth": bandwidth,
                "timings": timings, "runs_reused": reused, "checkpoints": {k: str(v) for k, v in ckpts.items()}, "not_available": missing},
               out / "results.json")
    for name, rs in results.items():  # full results (with the per-scenario records) for `world4v2x compare`
        write_json(rs, out / f"results_{name}.json")
    report = _report(results, comparisons, curves, timings, ckpts, missing, data, train_models, rows, visibility, sweeps,
                     sweep_frames, bandwidth, pair_cmp, references, reused)
    (out / "report.md").write_text(report)
    print(report)  # the command's own output: the report
    log.info("wrote %s", out / "report.md")
    return out / "report.md"


def _compare_pairs(results: dict, pairs, done: dict) -> dict:
    """Row A against row B for each (A, B) of ``pairs`` whose rows were both evaluated: paired
    bootstrap over the test scenarios, per setting. ``done`` holds the pairs already compared
    (each pair is bootstrapped once however many tables show it)."""
    from ..eval.bootstrap import paired_bootstrap

    for a, b in pairs:
        if a in results and b in results and (a, b) not in done:
            done[(a, b)] = {s: paired_bootstrap(results[a][s], results[b][s]) for s in ("sync", "async")}
    return {(a, b): done[(a, b)] for a, b in pairs if (a, b) in done}


def _cells(cmp: dict) -> str:
    cells = []
    for s in ("sync", "async"):
        for thr in ("0.5", "0.7"):
            v = cmp[s]["ap"][thr]["global"]
            cells.append(f"{v['diff']:+.2f} [{v['low']:+.2f}, {v['high']:+.2f}]{' *' if v['excludes_zero'] else ''}")
    return " | ".join(cells)


def _report(results, comparisons, curves, timings, ckpts, missing, data, trained, rows, visibility=None, sweeps=None,
            sweep_frames=0, bandwidth=None, pairs=None, references=None, reused=0) -> str:
    """``references``: row -> the World4V2X row it was compared with (every row of ``comparisons``)."""
    from .bandwidth import bandwidth_table
    from .sweep import sweep_table

    any_res = next(iter(next(iter(results.values())).values()))
    lines = ["# World4V2X demo report", "",
             f"Dataset: simulated `demo` preset in `{data}` (test split: {len(any_res.get('per_scenario', {}))} scenarios, "
             f"{any_res['frames']} frames, {any_res['num_gt']} GT boxes; fixed ego = "
             f"{any_res['protocol']['test_ego']}, protocol `{any_res['protocol']['name']}`). "
             f"Models: {'trained in this run' if trained else 'shipped checkpoints'} "
             f"({', '.join(f'{k}: `{v}`' for k, v in ckpts.items())}).",
             "Async = 200 ms transmission + 10 ms backbone delay (2 frames) and pose noise 0.2 m / 0.2 deg on non-ego agents.",
             "Numbers come from simulated data and CPU-sized training: they are not comparable in kind with the "
             "paper's V2XSet figures.", ""]
    if missing:
        lines += [f"Not available (no {'training step' if trained else 'shipped checkpoint'}): {', '.join(missing)}.", ""]
    labels = {n: rows.get(n, ("", n))[1] for n in results}
    lines += ["## AP (paper Table 1 shape)", "",
              "Every row: the same PointPillars encoder and CenterPoint head, the same recipe, the same protocol; "
              "MB/frame and flip rate in the async setting.", "",
              method_table(results, "global", labels), method_table(results, "local", labels)]
    if comparisons:
        lines += ["## Every row against World4V2X (Table 2 ablations first): World4V2X minus the row, AP % (global sort)", "",
                  "Each row against the World4V2X row of its own BEV grid (column `against`); 95 % paired bootstrap "
                  "interval over the test scenarios (2,000 replicates); a positive difference means World4V2X is ahead.", "",
                  "| Row | what | against | cell (m) | sync AP@0.5 | sync AP@0.7 | async AP@0.5 | async AP@0.7 |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, cmp in comparisons.items():
            cell = _bev_cell(results, name)
            lines.append(f"| {name} | {rows.get(name, ('', name))[1]} | {references[name]} | "
                         f"{f'{cell[0]:g}' if cell else '?'} | " + _cells(cmp) + " |")
        no_ref = [n for n in results if n not in WORLD4V2X_ROWS and n not in comparisons]
        if no_ref:
            lines += ["", f"Not compared (no World4V2X row on their grid): {', '.join(no_ref)}."]
        lines += ["", "`*`: the interval excludes zero.", ""]
    if pairs:
        lines += ["## What TCE + CDR add: each World4V2X row minus its Model 3 control, AP % (global sort)", "",
                  "The same change (grid, aggregation) made to both rows, the same recipe; 95 % paired bootstrap "
                  "interval over the test scenarios.", "",
                  "| World4V2X row | its control | sync AP@0.5 | sync AP@0.7 | async AP@0.5 | async AP@0.7 |",
                  "|---|---|---|---|---|---|"]
        for (a, b), cmp in pairs.items():
            lines.append(f"| {a} | {b} | " + _cells(cmp) + " |")
        lines += ["", "`*`: the interval excludes zero.", ""]
    lines += ["## Stability, communication, latency (async)", "",
              "| Method | flip rate | centre jitter (m) | MB/frame | log2 bytes | ms/frame |", "|---|---|---|---|---|---|"]
    for name, r in results.items():
        a = r["async"]
        lines.append(f"| {name} | {a['stability']['flip_rate']:.3f} | {a['stability']['centre_jitter_m']:.3f} | "
                     f"{a['communication']['mean_mb_per_frame']:.3f} | {a['communication']['log2_bytes']:.1f} | "
                     f"{a['latency_ms_per_frame']['median']:.1f} |")
    if visibility:
        lines += ["", "## What a world model is for: every vehicle as ground truth (async)", "",
                  "Ground truth: every vehicle within the evaluation range, CAVs included (`--gt all`; the field's "
                  "protocol above counts only vehicles a member agent hits now). Recall at IoU 0.5 / 0.7 of the "
                  "detections behind the AP figure, by class: `visible` (hit now by a member agent), "
                  "`occluded_recent` (not hit now, hit within the last 1 s), `unseen`, `cav` (another CAV).", "",
                  "| Method | " + " | ".join(f"{c} (n) | {c} R@0.5 | {c} R@0.7" for c in next(iter(visibility.values()))["recall_by_visibility"]) + " |",
                  "|---|" + "---|---|---|" * len(next(iter(visibility.values()))["recall_by_visibility"])]
        for name, r in visibility.items():
            cells = []
            for c, v in r["recall_by_visibility"].items():
                f = lambda x: "-" if x is None else f"{100 * x:.1f}"  # noqa: E731
                cells += [str(v["objects"]), f(v["recall@0.5"]), f(v["recall@0.7"])]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += ["", "AP by distance from the ego (`--gt all`, async, AP@0.7 global):", "",
                  "| Method | " + " | ".join(next(iter(visibility.values()))["ap_by_distance"]) + " |",
                  "|---|" + "---|" * len(next(iter(visibility.values()))["ap_by_distance"])]
        for name, r in visibility.items():
            lines.append(f"| {name} | " + " | ".join(f"{100 * v['ap']['0.7']['global']:.2f} (GT {v['num_gt']})"
                                                     for v in r["ap_by_distance"].values()) + " |")
    elif visibility is not None:
        lines += ["", "Recall by visibility: the test data has no `world_state.json` (simulated before it existed, "
                  "or real data): not measured."]
    if sweeps:
        lines += ["", f"## Robustness sweeps (async setting, one quantity changed; first {sweep_frames} test frames)", ""]
        for kind, res in sweeps.items():
            lines += [sweep_table(res, kind), f"![sweep {kind}](sweep_{kind}.png)", ""]
    if bandwidth:
        lines += ["", f"## AP against communication volume (async; first {sweep_frames} test frames)", "",
                  "Each method at several levels of its own bandwidth setting (an evaluation override: the weights "
                  "are the same). World4V2X sends only the cells whose observability M exceeds the threshold.", "",
                  bandwidth_table(bandwidth), "![bandwidth](bandwidth.png)", ""]
    lines += ["", "## Figures", "",
              "- `fig5_detections.png`: consecutive async frames of the first test scenario, ego frame in metres; "
              "true positives (IoU >= 0.5) green, false positives red, missed GT dashed blue; ego, CAVs and RSUs marked",
              "- `fig6_maps.png`: observability M^ and temporal belief h of World4V2X, agents and GT marked",
              "- `fig4_pose_noise.png`: AP@0.7 against pose-noise level (the noise sweep)",
              "- `sweep_{delay,loss,noise}.png`: AP@0.7 and AP@0.5 against each sweep's level", "",
              "![fig5](fig5_detections.png)", "", "![fig6](fig6_maps.png)", "", "![fig4](fig4_pose_noise.png)", "",
              "## Timings (s)", "", *(f"- {k}: {v:.0f}" for k, v in timings.items()), "",
              f"{reused} of the visibility, sweep and bandwidth runs were the async evaluation's own setting and were "
              "served from it (the same detections: the stream is deterministic), not streamed again.", ""]
    return "\n".join(lines)
