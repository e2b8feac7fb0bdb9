"""Pictures: a cooperative frame, detections against GT, the world model's maps, noise curves."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..geometry import boxes_to_bev_corners, relative_transform, transform_points  # noqa: E402

_COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink"]


def _draw_boxes(ax, boxes, color, lw=1.0, label=None):
    for i, c in enumerate(boxes_to_bev_corners(np.asarray(boxes).reshape(-1, 7))):
        poly = np.vstack([c, c[:1]])
        ax.plot(poly[:, 0], poly[:, 1], color=color, lw=lw, label=label if i == 0 else None)
        ax.plot([c[0, 0], c[3, 0]], [c[0, 1], c[3, 1]], color=color, lw=lw * 2)  # front edge


def plot_frame(sample, path, extent=None) -> None:
    """All agents' points in the ego frame coloured by agent, GT boxes, agent positions."""
    fig, ax = plt.subplots(figsize=(12, 6))
    ego_pose = sample.agents[0].pose
    for k, a in enumerate(sample.agents):
        t = relative_transform(a.pose, ego_pose)
        p = transform_points(a.points, t)
        p = p[p[:, 2] > -1.6] if len(p) else p  # drop most ground returns for readability
        kind = "RSU" if a.is_rsu else ("ego" if k == 0 else "CAV")
        ax.scatter(p[:, 0], p[:, 1], s=0.3, c=_COLORS[k % len(_COLORS)], label=f"{kind} {a.agent_id} (delay {a.delay})")
        ax.plot(t[0, 3], t[1, 3], marker="^" if not a.is_rsu else "s", color=_COLORS[k % len(_COLORS)], ms=10, mec="k")
    _draw_boxes(ax, sample.gt_boxes, "red", label="GT")
    if extent is not None:
        ax.set_xlim(extent[0], extent[3])
        ax.set_ylim(extent[1], extent[4])
    ax.set_aspect("equal")
    ax.set_title(f"{sample.split}/{sample.scenario} frame {sample.stem}, ego {sample.ego_id}: {len(sample.gt_boxes)} GT")
    ax.legend(loc="upper right", fontsize=7, markerscale=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def classify_detections(gt, pred, scores, iou: float = 0.5):
    """Per-frame TP / FP flags of the detections and the missed GT (the AP matcher at ``iou``).

    Returns (tp (N,) bool for ``pred`` in its given order, missed (M,) bool for ``gt``)."""
    from ..eval import match_frame

    gt, pred = np.asarray(gt).reshape(-1, 7), np.asarray(pred).reshape(-1, 7)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    order, tp, gt_of = match_frame(pred, scores, gt, (iou,), return_gt=True)
    flags = np.zeros(len(pred), dtype=bool)
    flags[order] = tp[0]
    missed = np.ones(len(gt), dtype=bool)
    missed[gt_of[0][gt_of[0] >= 0]] = False
    return flags, missed


def _draw_agents(ax, agents):
    for x, y, kind, aid in agents:
        style = {"ego": ("^", "black"), "CAV": ("^", "magenta"), "RSU": ("s", "darkcyan")}[kind]
        ax.plot(x, y, marker=style[0], color=style[1], ms=7, mec="white", ls="none", label=kind)


def draw_outcome(ax, gt, pred, tp, missed, agents, extent, lw: float = 0.9) -> None:
    """Missed GT dashed blue, true positives green, false positives red, the agents marked; the
    view cropped to ``extent`` (metres, ego frame). The matched GT is the caller's to draw."""
    for c in boxes_to_bev_corners(gt[missed]):
        poly = np.vstack([c, c[:1]])
        ax.plot(poly[:, 0], poly[:, 1], color="tab:blue", lw=0.9, ls="--")
    _draw_boxes(ax, pred[tp], "tab:green", lw)
    _draw_boxes(ax, pred[~tp], "tab:red", lw)
    _draw_agents(ax, agents)
    ax.set_xlim(extent[0], extent[3])
    ax.set_ylim(extent[1], extent[4])
    ax.set_aspect("equal")


def plot_detection_sequence(rows, path, extent, iou: float = 0.5) -> None:
    """Figure 5 style: rows = methods, columns = consecutive frames, in the ego frame (metres).

    ``rows``: list of (method name, list of frames), a frame a dict with ``gt`` (M, 7), ``pred``
    (N, 7), ``scores`` (N,), ``title`` and optionally ``agents`` [(x, y, "ego"|"CAV"|"RSU", id)].
    Detections matched at ``iou`` (the AP matcher) are green, false positives red, missed GT
    dashed blue; the ego and the other agents are marked.
    """
    from matplotlib.lines import Line2D

    n_r, n_c = len(rows), max(len(r[1]) for r in rows)
    fig, axes = plt.subplots(n_r, n_c, figsize=(4.2 * n_c, 2.6 * n_r + 0.6), squeeze=False)
    for i, (name, cols) in enumerate(rows):
        for j, fr in enumerate(cols):
            ax = axes[i, j]
            tp, missed = classify_detections(fr["gt"], fr["pred"], fr["scores"], iou)
            pred = np.asarray(fr["pred"]).reshape(-1, 7)
            gt = np.asarray(fr["gt"]).reshape(-1, 7)
            _draw_boxes(ax, gt[~missed], "lightgray", 0.8)
            draw_outcome(ax, gt, pred, tp, missed, fr.get("agents", []), extent)
            ax.tick_params(labelsize=6)
            if i == n_r - 1:
                ax.set_xlabel("x (m, ego frame)", fontsize=7)
            if j == 0:
                ax.set_ylabel("y (m)", fontsize=7)
            ax.set_title(f"{name}: {fr['title']} (TP {int(tp.sum())}, FP {int((~tp).sum())}, missed {int(missed.sum())})",
                         fontsize=7)
        for j in range(len(cols), n_c):
            axes[i, j].axis("off")
    handles = [Line2D([], [], color="tab:green", label=f"true positive (IoU >= {iou:g})"),
               Line2D([], [], color="tab:red", label="false positive"),
               Line2D([], [], color="tab:blue", ls="--", label="missed GT"),
               Line2D([], [], color="lightgray", label="GT (matched)"),
               Line2D([], [], marker="^", color="black", ls="none", label="ego"),
               Line2D([], [], marker="^", color="magenta", ls="none", label="CAV"),
               Line2D([], [], marker="s", color="darkcyan", ls="none", label="RSU")]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_maps(maps, path, extent, agents=(), gt=None) -> None:
    """Figure 6 style heatmaps in the ego frame (metres), e.g. {"observability M^": (H, W),
    "temporal belief |h|": (H, W)}, with the agents marked and the GT outlined when given."""
    fig, axes = plt.subplots(1, len(maps), figsize=(6 * len(maps), 3.4), squeeze=False)
    for ax, (name, m) in zip(axes[0], maps.items()):
        im = ax.imshow(m, origin="lower", extent=[extent[0], extent[3], extent[1], extent[4]], cmap="viridis")
        if gt is not None:
            _draw_boxes(ax, gt, "white", 0.6, label="GT")
        _draw_agents(ax, agents)
        ax.set_xlabel("x (m, ego frame)")
        ax.set_ylabel("y (m)")
        ax.set_title(name)
        handles, labels = ax.get_legend_handles_labels()
        uniq = dict(zip(labels, handles))
        if uniq:
            ax.legend(uniq.values(), uniq.keys(), fontsize=6, loc="upper right")
        fig.colorbar(im, ax=ax, fraction=0.025)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_noise_curve(curves, path, ylabel="AP@0.7 (global sort)", xlabel="pose noise std (m and deg)") -> None:
    """Figure 4 style: ``curves`` = {method: [(level, AP), ...]}."""
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name, pts in curves.items():
        x, y = zip(*pts)
        ax.plot(x, [100 * v for v in y], marker="o", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
