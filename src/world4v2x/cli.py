"""The ``world4v2x`` command."""

from __future__ import annotations

import argparse
import logging
import re
import sys
from pathlib import Path

log = logging.getLogger("world4v2x")


def _cmd_simulate(a) -> int:
    from .sim import simulate_dataset

    out = Path(a.out)
    if out.exists() and not out.is_dir():
        print(f"error: --out {out} is a file, not a dataset folder", file=sys.stderr)
        return 2
    if out.is_dir() and any(out.iterdir()) and not a.force:
        print(f"error: {out} is not empty: simulating into it would mix two datasets; choose an empty folder "
              "or pass --force", file=sys.stderr)
        return 2

    res = simulate_dataset(a.out, a.preset, a.scenarios, a.frames, a.seed, workers=a.workers, progress=not a.quiet,
                           splits=a.splits.split(",") if a.splits else None)
    n = sum(r["frames"] * r["agents"] for r in res)
    print(f"wrote {len(res)} scenarios, {n} agent-frames to {a.out}")
    return 0


def _cmd_prepare(a) -> int:
    from .data import prepare_cache

    n = prepare_cache(a.dataset, progress=not a.quiet)
    print(f"cached {n} agent-frames under {a.dataset} (.npz points, .json metadata, each with its source's size and content hash)")
    return 0


def _cmd_stats(a) -> int:
    from .config import load_config
    from .data.stats import dataset_stats, preset_config, stats_table
    from .engine.evaluate import write_json

    if a.json and Path(a.json).exists() and not a.force:
        print(f"error: {a.json} already exists; pass --force to replace it, or choose another --json", file=sys.stderr)
        return 2
    name = a.config or preset_config(a.dataset)
    cfg = load_config(name, [f"data.root={a.dataset}"])
    stats = dataset_stats(cfg, a.splits.split(",") if a.splits else None)
    print(f"config {name}: evaluation range {list(cfg.data.eval_range)}, occluded_recent = seen by a member "
          f"within the last {cfg.data.recent_frames} frames")
    print(stats_table(stats))
    if a.json:
        write_json(stats, a.json)
    return 0


def _cmd_show_frame(a) -> int:
    from .config import load_config
    from .data import CoopDataset
    from .engine.evaluate import wild_for
    from .viz import plot_frame

    cfg = load_config(a.config, [f"data.root={a.dir}"])
    wild = wild_for(cfg, a.setting)
    ds = CoopDataset(cfg.data, wild, a.split)
    scn = ds.find_scenario(a.scenario)
    if not 0 <= a.frame < len(scn):
        print(f"error: frame {a.frame} outside 0..{len(scn) - 1} of {scn.name}", file=sys.stderr)
        return 2
    ego = a.ego if a.ego is not None else ds.test_ego(scn)
    if ego not in scn.cavs:
        print(f"error: ego {ego} is not a CAV of {scn.name} (CAVs {scn.cavs})", file=sys.stderr)
        return 2
    s = ds.sample(scn, a.frame, ego, wild)
    out = a.out or f"frame_{scn.name}_{scn.stems[a.frame]}.png"
    plot_frame(s, out, extent=cfg.data.eval_range if not a.full else None)
    print(f"wrote {out}")
    return 0


def _cmd_train(a) -> int:
    from .config import load_config
    from .engine.checkpoint import checkpoint_config, load_checkpoint
    from .engine.train import train

    if a.resume:
        cfg = checkpoint_config(load_checkpoint(a.resume, prefer="latest"))
        if a.config_or_overrides:
            log.warning("--resume uses the run's stored config; ignoring %s", a.config_or_overrides)
        out = a.out or (a.resume if Path(a.resume).is_dir() else str(Path(a.resume).parent))
    else:
        if not a.config_or_overrides:
            print("error: train needs a CONFIG (path or shipped name, e.g. demo)", file=sys.stderr)
            return 2
        cfg = load_config(a.config_or_overrides[0], a.config_or_overrides[1:])
        out = a.out or f"runs/{cfg.name}"
        held = [n for n in ("latest.pt", "best.pt") if (Path(out) / n).exists()]
        if held and not a.force:
            print(f"error: {out} already holds a training run ({', '.join(held)}); continue it with "
                  f"`world4v2x train --resume {out}`, or pass --force to start over there, or choose another --out",
                  file=sys.stderr)
            return 2
    info = train(cfg, out, resume=a.resume, progress=not a.quiet, max_minutes=a.max_minutes)
    print(f"trained {info['steps']}/{info['total_steps']} steps in {info['minutes']:.1f} min -> {out}")
    return 0


def _cmd_eval(a) -> int:
    from .engine.evaluate import evaluate_checkpoint

    settings = ["sync", "async"] if a.setting == "both" else [a.setting]
    overrides = list(a.overrides) + ([f"data.gt={a.gt}"] if a.gt else [])
    evaluate_checkpoint(a.checkpoint, a.data, a.split, settings, overrides, out_dir=a.out, save_vis=a.save_vis,
                        progress=not a.quiet, max_frames=a.max_frames, force=a.force, save_predictions=a.save_predictions,
                        backend=a.backend, onnx_dir=a.onnx, int8=a.int8)
    return 0


def _cmd_export_onnx(a) -> int:
    from .deploy.onnx_export import default_dir, export_onnx
    from .engine.checkpoint import load_checkpoint

    path = load_checkpoint(a.checkpoint)["path"]
    out = Path(a.out) if a.out else default_dir(path)
    held = [n for n in ("manifest.json", "agent.onnx", "ego.onnx", "agent.int8.onnx") if (out / n).exists()]
    if held and not a.force:
        print(f"error: {out}: already holds exported graphs ({', '.join(held)}); pass --force to replace them, "
              f"or choose another --out", file=sys.stderr)
        return 2
    if a.int8 and not a.data:
        print("error: --int8 calibrates on training frames: give the dataset with --data", file=sys.stderr)
        return 2
    man = export_onnx(path, out, a.overrides)
    files = ["agent.onnx", "ego.onnx"]
    if a.int8:
        from .deploy.quantize import quantize_agent
        from .engine.inference import trained_config

        cfg = trained_config(load_checkpoint(path), a.overrides, a.data)
        quantize_agent(out, cfg, a.data, a.calib_frames)
        files.append("agent.int8.onnx")
    print(f"exported {path} -> {out} ({', '.join(files)}; opset {man['opset']}, memory: "
          f"{', '.join(man['memory']) or 'none'})")
    return 0


def _read_results(path: str):
    """(results, None) or (None, the error line): ``engine.evaluate.read_results``."""
    from .engine.evaluate import ResultsReadError, read_results

    try:
        return read_results(path), None
    except ResultsReadError as exc:
        return None, f"error: {exc}"


def _cmd_compare(a) -> int:
    from .eval.bootstrap import compare_table, flip_bootstrap, ghost_bootstrap, pooled_bootstrap, recall_bootstrap, seed_pairs

    # A and B may each be a comma-separated list: the same methods' results of several training
    # seeds (the statistic is then A's seed mean minus B's; ``seed_pairs``)
    if a.json and Path(a.json).exists() and not a.force:
        print(f"error: {a.json} already exists; pass --force to replace it, or choose another --json", file=sys.stderr)
        return 2
    lists = [a.results_a.split(","), a.results_b.split(",")]
    res = [[], []]
    for k in (0, 1):
        for path in lists[k]:
            r, err = _read_results(path)
            if err:
                print(err, file=sys.stderr)
                return 2
            res[k].append(r)
    settings = [s for s in res[0][0] if all(isinstance(r.get(s), dict) and "ap" in r[s] for r in res[0] + res[1])]
    if not settings:
        print(f"error: {a.results_a} and {a.results_b} share no evaluated setting", file=sys.stderr)
        return 2
    out = {}
    for setting in settings:
        pairs = [(ra[setting], rb[setting]) for ra, rb in seed_pairs(*res)]
        cmp = pooled_bootstrap(pairs, n_boot=a.n_boot, seed=a.seed)
        cmp["seeds"] = [len(res[0]), len(res[1])]
        cmp["flip_rate"] = flip_bootstrap(pairs, n_boot=a.n_boot, seed=a.seed)
        cmp["recall"] = recall_bootstrap(pairs, n_boot=a.n_boot, seed=a.seed)
        cmp["ghosts"] = ghost_bootstrap(pairs, n_boot=a.n_boot, seed=a.seed)
        out[setting] = cmp
        label = (lambda x, n: x if n == 1 else f"mean of {n} seeds: {x}")  # noqa: E731
        print(compare_table(cmp, setting, label(a.results_a, len(res[0])), label(a.results_b, len(res[1]))) + "\n")
    if a.json:
        from .engine.evaluate import write_json

        write_json(out, a.json)
    return 0


def _cmd_sweep(a) -> int:
    from .engine.sweep import run_sweep_cli

    run_sweep_cli(a.checkpoints, a.data, a.kind, a.split, a.out, a.overrides, progress=not a.quiet, max_frames=a.max_frames,
                  force=a.force, save_predictions=a.save_predictions)
    return 0


def _cmd_table(a) -> int:
    """Table 1 from separately evaluated results.json files: ``name=RESULTS[,RESULTS...]`` (one
    per training seed; a row's figures are the seed means)."""
    import json as _json

    from .engine.report import bootstrap_cells
    from .eval import method_table, rank_summary, table_one
    from .eval.bootstrap import CompareError, pooled_bootstrap, seed_pairs

    rows = {}
    for item in a.results:
        name, sep, paths = item.partition("=")
        if not sep or not name or not paths:
            print(f"error: table: '{item}' must look like NAME=RESULTS.json", file=sys.stderr)
            return 2
        rows[name] = []
        for path in paths.split(","):
            r, err = _read_results(path)
            if err:
                print(err, file=sys.stderr)
                return 2
            if not all(isinstance(r.get(s), dict) and "ap" in r[s] for s in ("sync", "async")):
                print(f"error: {path}: results need both settings (eval --setting both)", file=sys.stderr)
                return 2
            rows[name].append(r)
    latency = None
    if a.latency:
        try:
            bench = _json.loads(Path(a.latency).read_text())
            latency = {}
            for name in rows:
                keys = [k for k in bench if k == name or k.startswith(f"{name} (")]
                if len(keys) > 1:
                    raise ValueError(f"several entries for '{name}' ({', '.join(keys)}): benchmark one precision")
                if keys:
                    latency[name] = float(bench[keys[0]]["ego_side_ms"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            print(f"error: table --latency {a.latency}: not a benchmarks/model_speed.py JSON with ego_side_ms per "
                  f"variant ({exc})", file=sys.stderr)
            return 2
    if a.ref and a.ref not in rows:
        print(f"error: table --ref {a.ref}: not one of {', '.join(rows)}", file=sys.stderr)
        return 2
    out = []
    if all(len(r) == 1 for r in rows.values()):  # one seed each: the two sort orders as separate tables
        one = {name: r[0] for name, r in rows.items()}
        out += [method_table(one, "global"), method_table(one, "local")]
    diffs = {}
    if a.ref:
        memo = {}  # the reference row's replicates, drawn once for every row
        try:
            for name, res in rows.items():
                if name != a.ref:
                    pairs = seed_pairs(rows[a.ref], res)
                    diffs[name] = {s: pooled_bootstrap([(x[s], y[s]) for x, y in pairs], n_boot=a.n_boot, memo=memo)
                                   for s in ("sync", "async")}
        except (ValueError, CompareError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        out += [f"{a.ref} minus each row, AP % (global sort), 95 % paired bootstrap over scenarios (seed means where "
                "a row has several seeds)", "",
                "| Row | sync AP@0.5 | sync AP@0.7 | async AP@0.5 | async AP@0.7 |", "|---|---|---|---|---|"]
        out += [f"| {name} | {bootstrap_cells(cmp)} |" for name, cmp in diffs.items()]
        out.append("\n`*`: the interval excludes zero.\n")
        out += [rank_summary(rows, a.ref, diffs, s) for s in ("async", "sync")] + [""]
    out += ["One table (AP in %, global sort, local sort in brackets; seed means):", "",
            table_one(rows, a.ref, diffs, latency)]
    print("\n".join(out))
    return 0


def _cmd_bandwidth(a) -> int:
    from .engine.bandwidth import run_bandwidth_cli

    run_bandwidth_cli(a.checkpoints, a.data, a.split, a.out, progress=not a.quiet, max_frames=a.max_frames, force=a.force)
    return 0


def _cmd_animate(a) -> int:
    from .engine.animate import animate

    path = animate(a.source, a.data, a.out, a.split, a.scenario, a.setting, maps=a.maps, max_frames=a.max_frames,
                   overrides=a.overrides, progress=not a.quiet, first_frame=a.from_frame)
    print(f"wrote {path}")
    return 0


def _cmd_demo(a) -> int:
    from .engine.demo import run_demo

    from .engine.demo import ALL_ROWS

    if a.epochs and not a.train:
        raise ValueError("demo --epochs: only with --train (the shipped checkpoints are evaluated as they are)")
    rows = None
    if a.rows:
        bad = [r for r in a.rows if r not in ALL_ROWS]
        if bad:
            raise ValueError(f"demo --rows: unknown row(s) {', '.join(bad)} (known: {', '.join(ALL_ROWS)})")
        rows = {r: ALL_ROWS[r] for r in a.rows}
    run_demo(out=a.out, data=a.data, train_models=a.train, progress=not a.quiet, workers=a.workers, seed=a.seed,
             sweep_frames=a.sweep_frames, rows=rows, force=a.force, urban=None if a.no_urban else a.urban,
             epochs=tuple(a.epochs) if a.epochs else None)
    return 0


class _Parser(argparse.ArgumentParser):
    """Argument errors as one line (the command, the argument, what was expected), exit code 2."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def _int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {v}")
        return v
    return parse


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not 0 < v < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text}")
    return v


COUNT, NONNEG = _int_at_least(1), _int_at_least(0)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="world4v2x",
        description="V2X cooperative 3D detection with the World4V2X world model (OPV2V / V2XSet format).",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("simulate", help="write a simulated dataset in the OPV2V/V2XSet on-disk format",
                       description="CARLA-free traffic + LiDAR simulator. Writes DIR/{train,validate,test}/<scenario>/"
                                   "<agent>/<stem>.pcd|yaml exactly as OPV2V/V2XSet do. Presets: tiny (tests, seconds), "
                                   "demo (the main job), urban (built for occlusion), opv2v-like (64-ch LiDAR, 2-5 CAVs), v2xset-like (32-ch, RSUs).")
    s.add_argument("--out", required=True, help="dataset root to write")
    s.add_argument("--preset", default="demo", help="tiny | demo | urban (built for occlusion) | opv2v-like | v2xset-like")
    s.add_argument("--scenarios", type=COUNT, default=None, help="train scenarios (validate/test get a quarter, at least 1)")
    s.add_argument("--frames", type=COUNT, default=None, help="frames per scenario (10 Hz)")
    s.add_argument("--seed", type=NONNEG, default=0, help="world seed: the same seed writes the same dataset")
    s.add_argument("--workers", type=COUNT, default=1, help="processes (one scenario each)")
    s.add_argument("--splits", default=None, help="comma-separated subset of train,validate,test (default: all)")
    s.add_argument("--force", action="store_true", help="write into a folder that is not empty")
    s.set_defaults(fn=_cmd_simulate)

    s = sub.add_parser("prepare", help="one-time binary cache (.npz points, .json yaml) used while it matches its source's content")
    s.add_argument("dataset", help="dataset root")
    s.set_defaults(fn=_cmd_prepare)

    s = sub.add_parser("stats", help="per split: GT per frame, in-range vehicles by visibility class, points per box, agents")
    s.add_argument("dataset", help="dataset root")
    s.add_argument("--config", default=None, help="config for the ranges, the agent rule and data.recent_frames (default: "
                   "the one named like the simulator preset that wrote the data, e.g. urban; else demo)")
    s.add_argument("--splits", default=None, help="comma-separated subset of train,validate,test (default: those present)")
    s.add_argument("--json", default=None, help="also write the figures here")
    s.add_argument("--force", action="store_true", help="replace an existing --json file")
    s.set_defaults(fn=_cmd_stats)

    s = sub.add_parser("show-frame", help="PNG of one cooperative frame: all agents' points in the ego frame, GT, agents")
    s.add_argument("dir", help="dataset root")
    s.add_argument("--split", default="test")
    s.add_argument("--scenario", default="0", help="scenario name or index")
    s.add_argument("--frame", type=NONNEG, default=0, help="frame index (position in the sorted stems)")
    s.add_argument("--ego", type=int, default=None, help="ego CAV id (default: the smallest CAV id)")
    s.add_argument("--setting", default="sync", choices=["sync", "async"])
    s.add_argument("--config", default="demo", help="config for ranges (default: demo)")
    s.add_argument("--full", action="store_true", help="do not crop the view to the evaluation range")
    s.add_argument("--out", default=None, help="PNG path")
    s.set_defaults(fn=_cmd_show_frame)

    s = sub.add_parser("train", help="train a config: world4v2x train CONFIG [--out RUN] [--resume RUN] [key=value ...]")
    s.add_argument("config_or_overrides", nargs="*", help="CONFIG (path or shipped name) then key=value overrides")
    s.add_argument("--out", default=None, help="run folder (default runs/<name>)")
    s.add_argument("--resume", default=None, help="run folder or checkpoint to continue exactly")
    s.add_argument("--max-minutes", type=_positive_float, default=None, help="stop (and checkpoint) after this much time")
    s.add_argument("--force", action="store_true", help="start over in an --out folder that already holds a run")
    s.set_defaults(fn=_cmd_train)

    s = sub.add_parser("eval", help="stream a split with the memory and write results.json + a table")
    s.add_argument("checkpoint", help="run folder (best.pt, else latest.pt) or checkpoint file")
    s.add_argument("--data", required=True, help="dataset root")
    s.add_argument("--split", default="test")
    s.add_argument("--setting", default="both", choices=["sync", "async", "both"])
    s.add_argument("--out", default=None, help="output folder (default: runs/eval_<config name>_<split>)")
    s.add_argument("--save-vis", action="store_true", help="write detection and map pictures")
    s.add_argument("--max-frames", type=NONNEG, default=0, help="evaluate only the first N frames (0: all)")
    s.add_argument("--save-predictions", action="store_true",
                   help="also write every frame's boxes, scores and GT: predictions/<setting>/<scenario>.npz + index.json")
    s.add_argument("--gt", choices=["visible", "all", "recent"], default=None,
                   help="visible: the field's protocol (default); all: every vehicle in range incl. CAVs, with "
                        "recall by visibility; recent: visible + seen by a member within data.recent_frames, the "
                        "unseen ones don't-care (simulated data only)")
    s.add_argument("--force", action="store_true", help="replace the results an --out folder already holds")
    s.add_argument("--backend", choices=["torch", "onnxruntime"], default="torch",
                   help="onnxruntime: the exported graphs (--onnx, else <checkpoint>.onnx/ beside it, else exported now)")
    s.add_argument("--onnx", default=None, help="folder of graphs from export-onnx (with --backend onnxruntime)")
    s.add_argument("--int8", action="store_true", help="the int8 agent graph (export-onnx --int8; --backend onnxruntime)")
    s.add_argument("overrides", nargs="*", help="key=value overrides of the stored config (e.g. wild.pose_noise_xy=0.4)")
    s.set_defaults(fn=_cmd_eval)

    s = sub.add_parser("export-onnx", help="the agent graph (points -> message) and the ego graph (messages, poses, "
                                          "memory -> boxes, memory) as ONNX, with a manifest")
    s.add_argument("checkpoint", help="run folder (best.pt, else latest.pt) or checkpoint file")
    s.add_argument("--out", default=None, help="output folder (default: <checkpoint stem>.onnx/ beside the file)")
    s.add_argument("--int8", action="store_true", help="also agent.int8.onnx: static int8 of the encoder's convolutions")
    s.add_argument("--data", default=None, help="dataset root whose train split calibrates --int8")
    s.add_argument("--calib-frames", type=COUNT, default=32, help="training frames (all their agents) that calibrate --int8")
    s.add_argument("--force", action="store_true", help="replace the graphs an --out folder already holds")
    s.add_argument("overrides", nargs="*", help="eval-safe key=value overrides baked in (e.g. model.head.top_k=50)")
    s.set_defaults(fn=_cmd_export_onnx)

    s = sub.add_parser("sweep", help="AP against delay, message loss or pose noise for one or more checkpoints")
    s.add_argument("checkpoints", nargs="+", help="checkpoint files or run folders")
    s.add_argument("--data", required=True, help="dataset root")
    s.add_argument("--kind", required=True, choices=["delay", "loss", "noise"])
    s.add_argument("--split", default="test")
    s.add_argument("--out", default=None, help="output folder (default runs/sweep_<kind>)")
    s.add_argument("--max-frames", type=NONNEG, default=0, help="only the first N frames of the split (0: all)")
    s.add_argument("--override", dest="overrides", action="append", default=[],
                   help="key=value for every checkpoint (e.g. data.gt=all); repeatable")
    s.add_argument("--force", action="store_true", help="replace the results an --out folder already holds")
    s.add_argument("--save-predictions", action="store_true", help="every point's boxes in OUT/<name>_<kind><level>/, "
                   "an evaluation folder for compare (paired intervals between two models' points)")
    s.set_defaults(fn=_cmd_sweep)

    s = sub.add_parser("compare", help="AP difference of two results.json with a 95 %% paired bootstrap interval over scenarios")
    s.add_argument("results_a", help="results.json (or its folder) of method A; A1,A2,... for several training seeds")
    s.add_argument("results_b", help="results.json (or its folder) of method B, same split; B1,B2,... "
                   "for its seeds (A's seed mean minus B's; paired in seed order when the counts match)")
    s.add_argument("--n-boot", type=COUNT, default=2000, help="bootstrap replicates")
    s.add_argument("--seed", type=NONNEG, default=0, help="bootstrap seed")
    s.add_argument("--json", default=None, help="also write the comparison here")
    s.add_argument("--force", action="store_true", help="replace an existing --json file")
    s.set_defaults(fn=_cmd_compare)

    s = sub.add_parser("table", help="Table 1 (both sort orders, MB/frame, flip rate) from results.json files")
    s.add_argument("results", nargs="+", help="NAME=RESULTS.json (or NAME=EVAL_FOLDER), in row order; "
                   "NAME=R0,R1,R2 for several training seeds (the row shows their means)")
    s.add_argument("--ref", default=None, help="also print REF minus every row with a paired bootstrap interval "
                   "(seed-pooled: the seed means' difference, paired in seed order when the counts match, every seed "
                   "with every seed otherwise)")
    s.add_argument("--latency", default=None, help="a benchmarks/model_speed.py --json file: its ego_side_ms per "
                   "row name, as a column")
    s.add_argument("--n-boot", type=COUNT, default=2000, help="bootstrap replicates")
    s.set_defaults(fn=_cmd_table)

    s = sub.add_parser("bandwidth", help="AP@0.7 against MB per frame at each level of the models' bandwidth setting (async)")
    s.add_argument("checkpoints", nargs="+", help="checkpoints or run folders of models with a bandwidth setting "
                   "(its communication module's BANDWIDTH): others are skipped, and when none has one the error names "
                   "the methods that do")
    s.add_argument("--data", default="data/demo")
    s.add_argument("--split", default="test")
    s.add_argument("--out", default=None, help="folder for bandwidth.{json,md,png} (default runs/bandwidth)")
    s.add_argument("--max-frames", type=NONNEG, default=0, help="first N frames of the split (0: all)")
    s.add_argument("--force", action="store_true", help="replace the results an --out folder already holds")
    s.set_defaults(fn=_cmd_bandwidth)

    s = sub.add_parser("animate", help="a scenario as a GIF / MP4: every agent's points, GT, detections (TP / FP), missed boxes")
    s.add_argument("source", help="checkpoint or run folder (streams the scenario), or an eval folder with saved predictions")
    s.add_argument("--data", required=True, help="dataset root")
    s.add_argument("--split", default="test")
    s.add_argument("--scenario", default=None, help="scenario name or index (default: the first)")
    s.add_argument("--setting", default="async", choices=["sync", "async"])
    s.add_argument("--out", required=True, help="FILE.gif, or FILE.mp4 where ffmpeg is on the PATH")
    s.add_argument("--maps", action="store_true", help="also draw the observability M^ and the belief |h| beside the BEV")
    s.add_argument("--max-frames", type=NONNEG, default=0, help="only the first N frames of the scenario (0: all)")
    s.add_argument("--from-frame", type=NONNEG, default=0,
                   help="draw from this frame on (the model still streams the scenario from its start)")
    s.add_argument("overrides", nargs="*", help="key=value overrides of the stored config (as for eval)")
    s.set_defaults(fn=_cmd_animate)

    s = sub.add_parser("demo", help="the main job: simulate test data, evaluate the shipped models (or --train), write report.md")
    s.add_argument("--out", default="runs/demo")
    s.add_argument("--data", default="data/demo")
    s.add_argument("--train", action="store_true", help="train the shipped Table 2 recipe stage for stage (Model 3 at 1.6 m for "
                                                        "12 epochs, fine-tuned there for 8, every Table 2 row at 0.8 m from it for "
                                                        "8; about 2.5 h on 2 CPU cores) instead of evaluating checkpoints/demo/*.pt; "
                                                        "the comparison rows are trained by scripts/train_rows.sh")
    s.add_argument("--epochs", type=COUNT, nargs=2, metavar=("PRE", "FT"), default=None,
                   help="with --train: epochs of the 1.6 m pre-training and of each fine-tuning (default 12 8, the "
                        "shipped recipe); fewer train a shorter recipe, not the shipped files")
    s.add_argument("--pretrained", action="store_true", help=argparse.SUPPRESS)  # the default now; kept for old scripts
    s.add_argument("--workers", type=COUNT, default=2, help="simulator processes")
    s.add_argument("--seed", type=NONNEG, default=0, help="simulator seed when the data folder has to be written")
    s.add_argument("--sweep-frames", type=NONNEG, default=160, help="test frames of the delay / loss / noise sweeps (0: all)")
    s.add_argument("--urban", default="data/urban", help="urban test data for the occlusion animation (simulated there if missing)")
    s.add_argument("--no-urban", action="store_true", help="skip the urban occlusion animation")
    s.add_argument("--rows", nargs="+", default=None,
                   help="report only these rows (default: every shipped row but the 1.6 m grid experiment's pair, world4v2x_coarse and framewise_coarse; with --train: the Table 2 rows)")
    s.add_argument("--force", action="store_true", help="replace the results an --out folder already holds")
    s.set_defaults(fn=_cmd_demo)
    return p


# how PyTorch re-raises an exception of a DataLoader worker in the main process: the original type,
# its message replaced by this header and the worker's formatted traceback
_WORKER_WRAP = re.compile(r"Caught (?P<name>\w+) in DataLoader worker process \d+\.\nOriginal (?P<tb>Traceback .*)", re.S)


def unwrap_worker_error(exc: BaseException) -> tuple[str, str | None]:
    """(the error's own message, the loader worker's traceback or None).

    An error raised while a DataLoader worker reads a frame reaches the main process with the
    worker's traceback as its message; the message the reader wrote is the last exception line
    of that traceback (``module.Name: message``)."""
    text = exc.args[0] if exc.args and isinstance(exc.args[0], str) else str(exc)
    m = _WORKER_WRAP.match(text)
    if not m:
        return str(exc), None
    tb = m.group("tb")
    last = None
    for last in re.finditer(rf"^(?:[\w.]+\.)?{m.group('name')}: ", tb, re.M):
        pass
    msg = tb[last.end():].rstrip("\n") if last is not None else text.splitlines()[0]
    return msg, tb


def main(argv=None) -> int:
    from .config import ConfigError
    from .data import DatasetError
    from .engine.checkpoint import CheckpointError
    from .eval import EvalInputError
    from .io import PCDError
    from .viz.animation import AnimationError

    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # key=value overrides may stand anywhere, also after --options
    if extra:
        if args.cmd in ("train", "eval", "animate", "export-onnx") and all("=" in x and not x.startswith("-") for x in extra):
            target = "config_or_overrides" if args.cmd == "train" else "overrides"
            setattr(args, target, list(getattr(args, target)) + extra)
        else:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.fn(args) or 0)
    except (ConfigError, DatasetError, CheckpointError, EvalInputError, PCDError, AnimationError, KeyError, ValueError,
            OSError, RuntimeError) as exc:
        msg, worker_tb = unwrap_worker_error(exc)
        if isinstance(exc, RuntimeError) and not isinstance(exc, CheckpointError) and worker_tb is None:
            raise  # not an input error: a bug keeps its traceback
        if args.verbose:
            if worker_tb:
                print(f"in the loader worker:\n{worker_tb}", file=sys.stderr, end="")
            raise
        if isinstance(exc, (FileExistsError, NotADirectoryError)) and exc.filename:
            # mkdir of an output folder over a file (e.g. --out pointing at a file)
            print(f"error: {exc.filename}: is a file, a folder was expected (--out names a folder)", file=sys.stderr)
        else:
            print(f"error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
