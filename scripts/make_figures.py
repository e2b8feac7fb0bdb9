"""The README's pictures, regenerated into docs/images/:

- ``bev_frame.png``: one async test frame of the shipped World4V2X on the demo data (every agent's
  LiDAR points in the ego frame, GT, true / false positives, missed boxes, the agents);
- ``bandwidth.png`` and ``sweep_{delay,loss,noise}.png``: redrawn from the main job's
  ``results.json`` (``bash scripts/demo.sh`` writes it to runs/demo) where it exists; ``--bandwidth
  DIR`` adds the curves of a ``world4v2x bandwidth`` run (its ``bandwidth.json``) to the job's; a row
  both hold must have the same curve in both (the computation is deterministic), else it is refused;
- ``urban_occlusion.gif``: the main job's animation of the urban vehicle hidden longest, made small
  enough for the page (cropped to what is drawn, every second frame at its real pace, 1200 px wide,
  one 128-colour palette for all frames, no dithering).

    .venv/bin/python scripts/make_figures.py [--job runs/demo] [--bandwidth DIR ...] [--data data/demo] [--frame 20]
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


def job_figures(job: Path, out: Path, extra_bandwidth=()) -> list[str]:
    from world4v2x.engine.bandwidth import plot_bandwidth
    from world4v2x.engine.sweep import plot_sweep

    res = json.loads((job / "results.json").read_text())
    curves = dict(res.get("bandwidth") or {})
    for folder in extra_bandwidth:
        path = Path(folder) / "bandwidth.json"
        try:
            more = json.loads(path.read_text())["results"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SystemExit(f"error: {path}: not the bandwidth.json of a `world4v2x bandwidth` run ({exc})")
        differ = sorted(n for n in set(more) & set(curves) if more[n] != curves[n])
        if differ:
            raise SystemExit(f"error: {path}: curve(s) {', '.join(differ)} differ from the same row's in "
                             f"{job / 'results.json'} or an earlier --bandwidth folder (one curve per row)")
        curves.update(more)
    made = []
    if curves:
        plot_bandwidth(curves, out / "bandwidth.png")
        made.append("bandwidth.png")
    for kind, pts in (res.get("sweeps") or {}).items():
        plot_sweep(pts, kind, out / f"sweep_{kind}.png")
        made.append(f"sweep_{kind}.png")
    return made


def compact_gif(src: Path, dst: Path, width: int = 1200, every: int = 2, colors: int = 128) -> int:
    """``src`` (an animation ``world4v2x animate`` wrote) -> ``dst``: cropped to the union of what its
    frames draw, every ``every``-th frame (each shown ``every`` times as long), ``width`` pixels wide,
    one palette from the first frame for all, no dithering (the legend's colours stay as drawn).
    Returns the frames written."""
    from PIL import Image, ImageChops, ImageSequence

    with Image.open(src) as im:
        duration = im.info.get("duration", 100)
        frames = [f.convert("RGB") for f in ImageSequence.Iterator(im)][::every]
    box = None
    for f in frames:
        b = ImageChops.difference(f, Image.new("RGB", f.size, (255, 255, 255))).getbbox()
        if b:
            box = b if box is None else (min(box[0], b[0]), min(box[1], b[1]), max(box[2], b[2]), max(box[3], b[3]))
    if box is None:
        raise SystemExit(f"{src}: every frame is blank")
    box = (max(0, box[0] - 6), max(0, box[1] - 6), min(frames[0].width, box[2] + 6), min(frames[0].height, box[3] + 6))
    small = [f.crop(box) for f in frames]
    small = [f.resize((width, round(f.height * width / f.width)), Image.LANCZOS) for f in small]
    palette = small[0].quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    out = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in small]
    out[0].save(dst, save_all=True, append_images=out[1:], duration=duration * every, loop=0, optimize=True)
    return len(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--job", default=str(REPO / "runs" / "demo"), help="the main job's output folder")
    ap.add_argument("--data", default=str(REPO / "data" / "demo"), help="the demo dataset (its test split)")
    ap.add_argument("--frame", type=int, default=20, help="frame of the first test scenario to draw")
    ap.add_argument("--checkpoint", default=str(REPO / "checkpoints" / "demo" / "world4v2x.pt"))
    ap.add_argument("--bandwidth", nargs="*", default=[], metavar="DIR",
                    help="`world4v2x bandwidth` output folders whose curves join the job's in bandwidth.png")
    ap.add_argument("--out", default=str(REPO / "docs" / "images"))
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    bev_frame(Path(a.data), out, a.frame, Path(a.checkpoint))
    print(f"wrote {out / 'bev_frame.png'}")
    job = Path(a.job)
    if (job / "results.json").is_file():
        for name in job_figures(job, out, a.bandwidth):
            print(f"wrote {out / name}")
        if (job / "urban_occlusion.gif").is_file():
            n = compact_gif(job / "urban_occlusion.gif", out / "urban_occlusion.gif")
            print(f"wrote {out / 'urban_occlusion.gif'} ({n} frames)")
    else:
        print(f"{job}/results.json not found: run `bash scripts/demo.sh` for the bandwidth and sweep figures", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
