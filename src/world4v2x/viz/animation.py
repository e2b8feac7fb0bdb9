"""A scenario as a moving picture: each frame the bird's-eye view of every agent's LiDAR points
in the ego frame, the ground truth, the detections (true / false positives) and the missed
boxes, the ego and the other agents; optionally the world model's maps beside it. Written as a
GIF (Pillow) or, where ffmpeg is on the PATH, an MP4."""

from __future__ import annotations

import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from . import _draw_agents, _draw_boxes, classify_detections, draw_outcome  # noqa: E402

# GT colours by visibility class (data.gt: all), in the order of data.dataset.GT_CLASSES
CLASS_COLORS = {"visible": "0.55", "occluded_recent": "tab:orange", "unseen": "tab:purple", "cav": "tab:cyan"}
_AGENT_POINT_COLORS = ["0.25", "tab:blue", "tab:olive", "tab:brown", "tab:pink", "tab:gray"]


class AnimationError(ValueError):
    """The animation cannot be written (unknown format, no encoder); the message says why."""


def check_output(path) -> str:
    """The format an output path asks for ('gif' or 'mp4'), checked before any work."""
    suffix = Path(path).suffix.lower()
    if suffix == ".gif":
        return "gif"
    if suffix == ".mp4":
        if shutil.which("ffmpeg") is None:
            raise AnimationError(f"{path}: an MP4 needs ffmpeg on the PATH (none found); write a .gif instead")
        return "mp4"
    raise AnimationError(f"{path}: the animation is written as .gif or .mp4, not '{suffix or 'no suffix'}'")


def draw_frame(frame: dict, extent, classes=None, iou: float = 0.5, maps: dict | None = None, map_extent=None):
    """One frame as an RGB array (H, W, 3) uint8.

    ``frame``: ``points`` [(N, 3+) per agent, ego frame], ``agents`` [(x, y, kind, id)], ``gt``
    (M, 7), ``gt_class`` (M,) or None, ``pred`` (N, 7), ``scores`` (N,), ``title``. ``classes``:
    the class names of ``gt_class``. ``maps``: name -> (H, W) heatmap drawn beside the BEV."""
    n = 1 + (len(maps) if maps else 0)
    fig, axes = plt.subplots(1, n, figsize=(9.0 + 4.6 * (n - 1), 5.0), squeeze=False,
                             gridspec_kw={"width_ratios": [1.6] + [1] * (n - 1)})
    ax = axes[0, 0]
    for k, pts in enumerate(frame.get("points", [])):
        p = np.asarray(pts)
        if len(p):
            above = p[:, 2] > -1.5 if p.shape[1] > 2 else np.ones(len(p), bool)  # ground returns drawn faint
            ax.scatter(p[~above, 0], p[~above, 1], s=0.3, c="0.85", linewidths=0, rasterized=True)
            ax.scatter(p[above, 0], p[above, 1], s=0.8, c=_AGENT_POINT_COLORS[k % len(_AGENT_POINT_COLORS)],
                       linewidths=0, rasterized=True)
    gt = np.asarray(frame["gt"]).reshape(-1, 7)
    pred = np.asarray(frame["pred"]).reshape(-1, 7)
    tp, missed = classify_detections(gt, pred, frame["scores"], iou)
    cls = frame.get("gt_class")
    if cls is not None and classes:
        for c, name in enumerate(classes):
            sel = (np.asarray(cls) == c) & ~missed
            _draw_boxes(ax, gt[sel], CLASS_COLORS.get(name, "0.55"), 0.8)
    else:
        _draw_boxes(ax, gt[~missed], "0.55", 0.8)
    draw_outcome(ax, gt, pred, tp, missed, frame.get("agents", []), extent, lw=1.0)
    ax.set_xlabel("x (m, ego frame)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title(f"{frame['title']}  TP {int(tp.sum())}  FP {int((~tp).sum())}  missed {int(missed.sum())}", fontsize=8)
    handles = [Line2D([], [], color="tab:green", label=f"detection, TP (IoU >= {iou:g})"),
               Line2D([], [], color="tab:red", label="detection, FP"),
               Line2D([], [], color="tab:blue", ls="--", label="missed GT")]
    if cls is not None and classes:
        handles += [Line2D([], [], color=CLASS_COLORS.get(n_, "0.55"), label=f"GT {n_}") for n_ in classes]
    else:
        handles.append(Line2D([], [], color="0.55", label="GT (matched)"))
    handles += [Line2D([], [], marker="^", color="black", ls="none", label="ego"),
                Line2D([], [], marker="^", color="magenta", ls="none", label="CAV"),
                Line2D([], [], marker="s", color="darkcyan", ls="none", label="RSU")]
    ax.legend(handles=handles, loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=6.5, frameon=False)
    for axm, (name, m) in zip(axes[0, 1:], (maps or {}).items()):
        e = map_extent or extent
        im = axm.imshow(m, origin="lower", extent=[e[0], e[3], e[1], e[4]], cmap="viridis")
        _draw_boxes(axm, gt, "white", 0.5)
        _draw_agents(axm, frame.get("agents", []))
        axm.set_xlim(extent[0], extent[3])
        axm.set_ylim(extent[1], extent[4])
        axm.set_title(name, fontsize=8)
        axm.tick_params(labelsize=7)
        fig.colorbar(im, ax=axm, fraction=0.03)
    fig.tight_layout()
    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return rgb


def write_animation(images: list, path, fps: float = 10.0) -> Path:
    """RGB frames -> ``path`` (.gif or .mp4), written under a temporary name and renamed."""
    kind = check_output(path)
    if not images:
        raise AnimationError(f"{path}: no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    try:
        if kind == "gif":
            from PIL import Image

            frames = [Image.fromarray(im) for im in images]
            frames[0].save(tmp, save_all=True, append_images=frames[1:], duration=int(round(1000 / fps)), loop=0,
                           optimize=False)
        else:
            from matplotlib.animation import FFMpegWriter

            h, w = images[0].shape[:2]
            fig = plt.figure(figsize=(w / 100, h / 100), dpi=100)
            axi = fig.add_axes([0, 0, 1, 1])
            axi.axis("off")
            shown = axi.imshow(images[0])
            writer = FFMpegWriter(fps=fps)
            with writer.saving(fig, str(tmp), dpi=100):
                for im in images:
                    shown.set_data(im)
                    writer.grab_frame()
            plt.close(fig)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
