"""AP against communication volume for the methods with a bandwidth setting (beyond the paper).

Each model is evaluated in the async setting at several levels of its own knob, which changes
what is sent, not the weights (an evaluation override, like Where2comm's threshold at test time):

- World4V2X (``model.comm.type: dense`` with SOM): send only the cells whose observability M
  exceeds ``model.comm.threshold`` (0 = the dense map);
- Where2comm / Confidence-V2X: the confidence threshold ``model.comm.threshold``;
- ERMVP: the fraction of cells the score net keeps, ``model.comm.sample_ratio``.
- CoST: the change a cell needs to be sent again, ``model.comm.change_threshold``.
"""

from __future__ import annotations

import logging
from pathlib import Path

from .evaluate import StreamCache, cached_stream, describe_model, refuse_existing, results_dict, wild_for, write_json

log = logging.getLogger(__name__)

def knob(cfg) -> tuple | None:
    """A trained model's bandwidth setting, ``(override key, levels)``, as its communication module
    declares it (``BANDWIDTH``, models/comm), or None (no setting, or not a cooperative model)."""
    from ..models.comm import bandwidth_knob

    if cfg.model.mode != "cooperative":
        return None
    return bandwidth_knob(cfg.model.comm.type, cfg.model.som.enabled)


def _with_knob() -> list[str]:
    from ..models.comm import COMMS

    return [name for name, cls in COMMS.items() if getattr(cls, "BANDWIDTH", None)]


def bandwidth_curve(checkpoints: dict, data, split: str = "test", max_frames: int = 0, progress: bool = True,
                    levels: dict | None = None, cache: StreamCache | None = None) -> dict:
    """``checkpoints``: name -> checkpoint path. Returns {name: {"knob", "points": [{"level",
    "mb_per_frame", "ap"}]}} for the models that have a knob (the others are skipped).

    ``cache``: runs kept by the caller (``StreamCache``); the level a checkpoint was evaluated at
    (its own knob value: the same configuration) is served from it."""
    from .inference import load_trained

    out = {}
    for name, ck in checkpoints.items():
        _, cfg, _ = load_trained(ck, data_root=str(data))
        if knob(cfg) is None:
            continue
        key, lv = knob(cfg)
        lv = (levels or {}).get(cfg.model.comm.type, lv)
        pts = []
        for level in lv:
            model, c, _ = load_trained(ck, [f"{key}={level}"], str(data))
            w = wild_for(c, "async")
            run = cached_stream(cache, ck, model, c, split, w, max_frames=max_frames, progress=progress)
            r = results_dict(run, c, w, split, describe_model(model, c, ck))
            pts.append({"level": float(level), "mb_per_frame": r["communication"]["mean_mb_per_frame"],
                        "log2_bytes": r["communication"]["log2_bytes"], "ap": r["ap"]})
            log.info("%s %s=%g: %.4f MB/frame, AP@0.7 %.2f", name, key, level, pts[-1]["mb_per_frame"],
                     100 * r["ap"]["0.7"]["global"])
        out[name] = {"knob": key, "points": pts}
    return out


def bandwidth_table(res: dict) -> str:
    lines = ["AP in % (global sort, async) against the MB each frame's non-ego messages take", "",
             "| Method | knob | level | MB/frame | log2 bytes | AP@0.5 | AP@0.7 |", "|---|---|---|---|---|---|---|"]
    for name, r in res.items():
        for p in r["points"]:
            lines.append(f"| {name} | `{r['knob']}` | {p['level']:g} | {p['mb_per_frame']:.4f} | {p['log2_bytes']:.1f} | "
                         f"{100 * p['ap']['0.5']['global']:.2f} | {100 * p['ap']['0.7']['global']:.2f} |")
    return "\n".join(lines) + "\n"


def plot_bandwidth(res: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for name, r in res.items():
        pts = sorted(r["points"], key=lambda p: p["mb_per_frame"])
        ax.plot([max(p["mb_per_frame"], 1e-6) for p in pts], [100 * p["ap"]["0.7"]["global"] for p in pts],
                marker="o", label=name)
    ax.set_xscale("log")
    ax.set_xlabel("MB per frame sent to the ego (log scale)")
    ax.set_ylabel("async AP@0.7 (global sort, %)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_bandwidth_cli(checkpoints: list, data, split: str = "test", out=None, progress: bool = True,
                      max_frames: int = 0, force: bool = False) -> dict:
    out = Path(out or "runs/bandwidth")
    refuse_existing(out, ["bandwidth.json", "bandwidth.md", "bandwidth.png"], force, "this bandwidth curve")
    named = {(Path(c).stem if Path(c).is_file() else Path(c).name): c for c in checkpoints}
    res = bandwidth_curve(named, data, split, max_frames=max_frames, progress=progress)
    if not res:
        raise ValueError(f"bandwidth: none of {', '.join(named)} has a bandwidth setting "
                         f"(model.comm.type one of {', '.join(_with_knob())}; World4V2X's needs SOM)")
    out.mkdir(parents=True, exist_ok=True)
    write_json({"split": split, "setting": "async", "results": res}, out / "bandwidth.json")
    table = bandwidth_table(res)
    (out / "bandwidth.md").write_text(table)
    plot_bandwidth(res, out / "bandwidth.png")
    print(table)
    return res
