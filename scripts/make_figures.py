"""The README's pictures, regenerated into docs/images/:

- ``bev_frame.png``: one async test frame of the shipped World4V2X on the demo data (every agent's
  LiDAR points in the ego frame, GT, true / false positives, missed boxes, the agents);
- ``bandwidth.png`` and ``sweep_{delay,loss,noise}.png``: redrawn from the main job's
  ``results.json`` (``bash scripts/demo.sh`` writes it to runs/demo) where it exists.

    .venv/bin/python scripts/make_figures.py [--job runs/demo] [--data data/demo] [--frame 20]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def bev_frame(data: Path, out: Path, frame: int, ckpt: Path) -> None:
    from PIL import Image

    from world4v2x.data import CoopDataset
    from world4v2x.data.dataset import GT_CLASSES
    from world4v2x.engine.animate import stream_scenario
    from world4v2x.engine.evaluate import wild_for
    from world4v2x.engine.inference import load_trained
    from world4v2x.viz.animation import draw_frame

    model, cfg, _ = load_trained(ckpt, data_root=str(data), device="cpu")
    wild = wild_for(cfg, "async")
    base = CoopDataset(cfg.data, wild, "test")
    # the memory is carried up to the frame drawn: stream the scenario's first frame + 1 frames
    *_, (shown, _) = stream_scenario(model, cfg, base, base.scenarios[0], wild, max_frames=frame + 1)
    shown["title"] = f"World4V2X, {shown['title']}"
    img = draw_frame(shown, cfg.data.eval_range, GT_CLASSES if shown["gt_class"] is not None else None)
    Image.fromarray(img).save(out / "bev_frame.png")


def job_figures(job: Path, out: Path) -> list[str]:
    from world4v2x.engine.bandwidth import plot_bandwidth
    from world4v2x.engine.sweep import plot_sweep

    res = json.loads((job / "results.json").read_text())
    made = []
    if res.get("bandwidth"):
        plot_bandwidth(res["bandwidth"], out / "bandwidth.png")
        made.append("bandwidth.png")
    for kind, pts in (res.get("sweeps") or {}).items():
        plot_sweep(pts, kind, out / f"sweep_{kind}.png")
        made.append(f"sweep_{kind}.png")
    return made


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--job", default=str(REPO / "runs" / "demo"), help="the main job's output folder")
    ap.add_argument("--data", default=str(REPO / "data" / "demo"), help="the demo dataset (its test split)")
    ap.add_argument("--frame", type=int, default=20, help="frame of the first test scenario to draw")
    ap.add_argument("--checkpoint", default=str(REPO / "checkpoints" / "demo" / "world4v2x.pt"))
    ap.add_argument("--out", default=str(REPO / "docs" / "images"))
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    bev_frame(Path(a.data), out, a.frame, Path(a.checkpoint))
    print(f"wrote {out / 'bev_frame.png'}")
    job = Path(a.job)
    if (job / "results.json").is_file():
        for name in job_figures(job, out):
            print(f"wrote {out / name}")
    else:
        print(f"{job}/results.json not found: run `bash scripts/demo.sh` for the bandwidth and sweep figures", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
