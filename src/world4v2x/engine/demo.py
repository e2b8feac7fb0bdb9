"""The main job, ``world4v2x demo``: its rows, its training recipe, the data it makes, every row
evaluated and compared with World4V2X, the report (``report.demo_report``)."""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path


from ..config import load_config
from .evaluate import StreamCache, cached_stream, describe_model, refuse_existing, relabel, results_dict, run_stream, wild_for, write_json
from .inference import load_trained
from .report import VisCollector, bev_cell, demo_report
from .train import train

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[3]


# ----------------------------------------------------------------------------------------------
# the main job
# ----------------------------------------------------------------------------------------------

# The rows of the report, in the paper's order: name -> (config, what the row is). The shipped
# checkpoints are checkpoints/demo/<name>.pt, each on the grid checkpoints/demo/README.md gives:
# the preset's 0.8 m BEV cells, or the earlier 1.6 m for the `_coarse` pair (the grid experiment);
# each row is compared with the World4V2X row of its own grid (``WORLD4V2X_ROWS``).
DEMO_ROWS = {
    "world4v2x": ("demo", "Model 0: SOM + TCE + CDR (full)"),
    "no_som": ("demo_no_som", "Model 1: no SOM"),
    "no_tce": ("demo_no_tce", "Model 2: no TCE"),
    "framewise": ("demo_framewise", "Model 3: SOM + max fusion (frame-wise)"),
    "maxfuse": ("demo_maxfuse", "max fusion, no SOM (F-Cooper-style)"),
    "single": ("demo_single", "single agent (no communication)"),
    "world4v2x_coarse": ("demo_coarse", "Model 0 on the earlier 1.6 m grid (experiment)"),
    "framewise_coarse": ("demo_framewise_coarse", "Model 3 on the 1.6 m grid (control of the experiment)"),
    "world4v2x_attention": ("demo_w_attention", "Model 0 with attention aggregation of X^ (experiment; its control: framewise_attention)"),
    "framewise_attention": ("demo_framewise_attention", "Model 3 with attention aggregation (control)"),
    "w_cost": ("demo_w_cost", "SOM + TCE + CDR on CoST's communication and fusion (experiment; its control: cost)"),
    "w_v2xvit": ("demo_w_v2xvit", "SOM + TCE + CDR on V2X-ViT's fusion (experiment; its control: v2xvit)"),
    "world4v2x_current": ("demo_w_current", "Model 0 with its boxes seen now confirmed by a current-frame heatmap on X^ (experiment; its control: framewise)"),
}
# The comparison methods of the paper's Table 1 and the field's classic rows (models/baselines),
# trained with the same recipe (checkpoints/demo/README.md; its table gives each row's grid). CoST and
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
# What the main job evaluates unless ``--rows`` says otherwise: every row but the grid experiment's
# 1.6 m pair, which no README table holds (`demo --rows world4v2x_coarse framewise_coarse ...` runs it;
# framewise_coarse.pt stays shipped as the start of every fine-tuning).
GRID_EXPERIMENT_ROWS = ("world4v2x_coarse", "framewise_coarse")
MAIN_JOB_ROWS = {n: v for n, v in ALL_ROWS.items() if n not in GRID_EXPERIMENT_ROWS}
# The paper's Table 2 (Models 0-3 and the two references): what `demo --train` trains and reports.
TABLE2_ROWS = ("world4v2x", "no_som", "no_tce", "framewise", "maxfuse", "single")
# The World4V2X rows every other row is compared with: the first of these on the row's own BEV grid.
WORLD4V2X_ROWS = ("world4v2x", "world4v2x_coarse")
# Each experiment row against its own control (the same change made to Model 3): what TCE + CDR add
# under that change. The report prints these pairs besides every row against World4V2X.
EXPERIMENT_PAIRS = (("world4v2x", "framewise"), ("world4v2x_coarse", "framewise_coarse"),
                    ("world4v2x_attention", "framewise_attention"), ("w_cost", "cost"),
                    ("w_v2xvit", "v2xvit"), ("world4v2x_current", "framewise"))


def world4v2x_reference(name: str, results: dict) -> str | None:
    """The World4V2X row that ``name`` is compared with: the first of ``WORLD4V2X_ROWS`` evaluated
    on the same BEV cell size (a row at 1.6 m cells against World4V2X at 0.8 m would mostly
    measure the grid), or None when there is none. A World4V2X row has no reference."""
    if name in WORLD4V2X_ROWS:
        return None
    cell = bev_cell(results, name)
    for ref in WORLD4V2X_ROWS:
        if ref in results and bev_cell(results, ref) == cell:
            return ref
    return None


@dataclasses.dataclass
class TrainStep:
    """One training of the recipe: ``name`` (its run folder), its config, overrides, and the
    earlier step whose weights it starts from (``train.init_from``), or None."""

    name: str
    config: str
    overrides: tuple = ()
    init_from: str | None = None


def demo_recipe(pre_epochs: int = 12, ft_epochs: int = 8, ft_lr: float = 5e-4) -> list[TrainStep]:
    """The training recipe of the shipped demo rows (checkpoints/demo/README.md), stage for stage,
    at ``pre_epochs`` / ``ft_epochs`` (the shipped files: 12 / 8, the defaults): a frame-wise Model 3 is
    pre-trained at 1.6 m BEV cells and fine-tuned there (``framewise_coarse``); every Table 2 row,
    Model 3 and single-agent detection included, is then fine-tuned from it at the preset's 0.8 m
    cells for the same number of steps at the same learning rate (rows with a memory with the
    preset's burn-in), so that rows differ only by their method."""
    ft = (f"train.epochs={ft_epochs}", f"train.lr={ft_lr}")
    steps = [TrainStep("framewise_pre", "demo_framewise_coarse", (f"train.epochs={pre_epochs}",)),
             TrainStep("framewise_coarse", "demo_framewise_coarse", ft, "framewise_pre")]
    for name in TABLE2_ROWS:
        steps.append(TrainStep(name, DEMO_ROWS[name][0], ft, "framewise_coarse"))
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
BANDWIDTH_ROWS = ("world4v2x", "world4v2x_coarse", "w_cost", "where2comm", "ermvp", "cost", "confidence_v2x")


def run_demo(out="runs/demo", data="data/demo", train_models=False, progress=True, workers=2, rows=None,
             recipe=None, overrides=(), preset="demo", checkpoints_dir=None, seed: int = 0, sweep_frames: int = 160,
             sweep_levels: dict | None = None, bandwidth_levels: dict | None = None, force: bool = False,
             urban: str | None = "data/urban", epochs: tuple[int, int] | None = None) -> Path:
    """The main job: simulate the demo data, evaluate the shipped checkpoints (or, with
    ``train_models``, train the recipe from scratch), compare every row with World4V2X by a paired
    bootstrap over the test scenarios, write report.md with the figures; with ``urban`` (a folder,
    the urban test split simulated there when missing) the animation of the urban scenario where a
    vehicle stays hidden longest (``urban_occlusion.gif``).

    ``epochs`` (pre-training, fine-tuning) shortens the recipe of ``train_models``; None: the
    shipped 12 / 8. ``rows`` / ``recipe`` / ``overrides`` / ``preset`` / ``checkpoints_dir`` / ``sweep_levels`` ({kind:
    levels}, only those kinds) exist for tests.
    """
    t0 = time.time()
    out, data = Path(out), Path(data)
    refuse_existing(out, ["report.md", "results.json"], force, "the main job")
    out.mkdir(parents=True, exist_ok=True)
    rows = rows or ({n: DEMO_ROWS[n] for n in TABLE2_ROWS} if train_models else MAIN_JOB_ROWS)
    _ensure_data(data, preset, workers, progress, ("train", "validate", "test") if train_models else ("test",), seed)
    timings = {"simulate_and_cache_s": time.time() - t0}
    ckpts, missing = {}, []
    if train_models:
        runs = {}
        for st in recipe or demo_recipe(*(epochs or ())):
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
            collect = VisCollector(cfg) if setting == "async" else None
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
    occlusion = None
    if urban is not None and "world4v2x" in ckpts:
        from .animate import animate_disappearance

        t = time.time()
        _ensure_data(Path(urban), "urban", workers, progress, ("test",), seed)
        own = REPO / "checkpoints" / "urban" / "world4v2x.pt"  # a model trained on urban, where one is shipped
        occlusion = animate_disappearance(own if own.is_file() and not train_models else ckpts["world4v2x"], urban,
                                          out / "urban_occlusion.gif", progress=progress)
        timings["urban_animation_s"] = time.time() - t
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
                "urban_occlusion": occlusion, "timings": timings, "runs_reused": reused, "checkpoints": {k: str(v) for k, v in ckpts.items()}, "not_available": missing},
               out / "results.json")
    for name, rs in results.items():  # full results (with the per-scenario records) for `world4v2x compare`
        write_json(rs, out / f"results_{name}.json")
    from .bandwidth import bandwidth_table
    from .sweep import sweep_table

    report = demo_report(results, comparisons, curves, timings, ckpts, missing, data, train_models, rows, visibility, sweeps,
                         sweep_frames, bandwidth, pair_cmp, references, reused, WORLD4V2X_ROWS,
                         {k: sweep_table(v, k) for k, v in sweeps.items()}, bandwidth_table(bandwidth) if bandwidth else "",
                         occlusion)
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


