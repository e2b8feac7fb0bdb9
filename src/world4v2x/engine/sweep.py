"""Robustness sweeps of the field: AP against delay, message loss and pose noise.

Each sweep starts from the checkpoint's own async setting (DESIGN.md sec. 3: 200 + 10 ms delay,
pose noise 0.2 m / 0.2 deg, no loss) and changes one quantity, so the sweep's point at the
default level is exactly the async evaluation of ``world4v2x eval``:

- ``delay``: transmission delay 0, 100, 200, 300, 400 ms (+ the 10 ms backbone delay: 0..4 frames);
- ``loss``: probability that a non-ego message is lost, 0, 0.1, 0.3, 0.5 (the paper's
  "intermittent observation losses");
- ``noise``: pose-noise std 0, 0.2, 0.4, 0.6 (metres for x, y and degrees for yaw: Fig. 4).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

from .evaluate import StreamCache, cached_stream, describe_model, refuse_existing, results_dict, save_run_predictions, write_json

log = logging.getLogger(__name__)

SWEEPS = {
    "delay": ((0.0, 100.0, 200.0, 300.0, 400.0), "transmission delay (ms, + 10 ms backbone)"),
    "loss": ((0.0, 0.1, 0.3, 0.5), "message-loss probability"),
    "noise": ((0.0, 0.2, 0.4, 0.6), "pose-noise std (m and deg)"),
}


def wild_at(wild, kind: str, level: float):
    """The async setting with one quantity set to ``level``."""
    w = dataclasses.replace(wild, setting="async")
    if kind == "delay":
        return dataclasses.replace(w, transmission_delay_ms=float(level))
    if kind == "loss":
        return dataclasses.replace(w, message_loss=float(level))
    if kind == "noise":
        return dataclasses.replace(w, pose_noise_xy=float(level), pose_noise_yaw=float(level))
    raise ValueError(f"unknown sweep '{kind}' (choose from {', '.join(SWEEPS)})")


def point_folder(out, name: str, kind: str, level: float) -> Path:
    """Where ``sweep --save-predictions`` puts one point's predictions: ``OUT/<name>_<kind><level>/``,
    an evaluation folder that ``world4v2x compare`` reads (``predictions/async/``)."""
    return Path(out) / f"{name}_{kind}{level:g}"


def sweep(models: dict, data, kind: str, split: str = "test", levels=None, progress: bool = True,
          max_frames: int = 0, cache: StreamCache | None = None, save_to=None) -> dict:
    """``models``: name -> (model, cfg, source). Returns {name: [{"level", "ap", "num_gt", ...}]}.

    ``cache``: runs kept by the caller (``StreamCache``); a level whose setting is one already
    streamed (the default level is the async evaluation) is served from it. ``save_to``: a folder
    where every point's boxes are saved as ``eval --save-predictions`` saves them
    (``point_folder``), so two models' points can be compared with paired intervals."""
    levels = tuple(levels) if levels else SWEEPS[kind][0]
    out = {}
    for name, (model, cfg, src) in models.items():
        pts = []
        for lvl in levels:
            w = wild_at(cfg.wild, kind, lvl)
            run = cached_stream(cache, src, model, cfg, split, w, root=data, max_frames=max_frames, progress=progress)
            r = results_dict(run, cfg, w, split, describe_model(model, cfg, src))
            if save_to is not None:
                save_run_predictions(run, cfg, w, split, describe_model(model, cfg, src), point_folder(save_to, name, kind, lvl),
                                     "async")
            pts.append({"level": float(lvl), "ap": r["ap"], "num_gt": r["num_gt"], "delay_frames": w.delay_frames,
                        "flip_rate": r["stability"]["flip_rate"]})
            log.info("%s %s=%g: AP@0.7 %.2f", name, kind, lvl, 100 * r["ap"]["0.7"]["global"])
        out[name] = pts
    return out


def sweep_table(res: dict, kind: str) -> str:
    label = SWEEPS[kind][1]
    names = list(res)
    lines = [f"AP in % (global sort) against {label}; async otherwise", "",
             f"| {kind} | " + " | ".join(f"{n} AP@0.5 | {n} AP@0.7" for n in names) + " |",
             "|---|" + "---|---|" * len(names)]
    for i, p in enumerate(res[names[0]]):
        cells = []
        for n in names:
            q = res[n][i]
            cells += [f"{100 * q['ap']['0.5']['global']:.2f}", f"{100 * q['ap']['0.7']['global']:.2f}"]
        lines.append(f"| {p['level']:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_sweep(res: dict, kind: str, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, thr in zip(axes, ("0.7", "0.5")):
        for name, pts in res.items():
            ax.plot([p["level"] for p in pts], [100 * p["ap"][thr]["global"] for p in pts], marker="o", label=name)
        ax.set_xlabel(SWEEPS[kind][1])
        ax.set_ylabel(f"AP@{thr} (global sort, %)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_sweep_cli(checkpoints: list, data, kind: str, split: str = "test", out=None, overrides=None,
                  progress: bool = True, max_frames: int = 0, force: bool = False, save_predictions: bool = False) -> dict:
    from .inference import load_trained

    out = Path(out or f"runs/sweep_{kind}")
    models = {}
    for ck in checkpoints:
        model, cfg, c = load_trained(ck, overrides, data)
        name = Path(ck).stem if Path(ck).is_file() else Path(ck).name
        if name in models:
            raise ValueError(f"two checkpoints are named '{name}' ({models[name][2]} and {c['path']}): a sweep names "
                             "its curves by the file (or run folder) name; copy one under another name")
        models[name] = (model, cfg, c["path"])
    points = [point_folder(out, n, kind, lvl).name for n in models for lvl in SWEEPS[kind][0]] if save_predictions else []
    refuse_existing(out, [f"sweep_{kind}.{ext}" for ext in ("json", "md", "png")] + points, force, "this sweep")
    res = sweep(models, data, kind, split, progress=progress, max_frames=max_frames,
                save_to=out if save_predictions else None)
    out.mkdir(parents=True, exist_ok=True)
    write_json({"kind": kind, "levels": SWEEPS[kind][0], "split": split, "results": res}, out / f"sweep_{kind}.json")
    table = sweep_table(res, kind)
    (out / f"sweep_{kind}.md").write_text(table)
    plot_sweep(res, kind, out / f"sweep_{kind}.png")
    print(table)
    return res
