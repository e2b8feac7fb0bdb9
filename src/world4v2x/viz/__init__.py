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


def plot_detection_sequence(rows, path, extent) -> None:
    """Figure 5 style: rows = methods, columns = consecutive frames; GT red, detections green.

    ``rows``: list of (method name, list of (gt_boxes, pred_boxes, title)).
    """
    n_r, n_c = len(rows), max(len(r[1]) for r in rows)
    fig, axes = plt.subplots(n_r, n_c, figsize=(4.2 * n_c, 2.4 * n_r), squeeze=False)
    for i, (name, cols) in enumerate(rows):
        for j, (gt, pred, title) in enumerate(cols):
            ax = axes[i, j]
            _draw_boxes(ax, gt, "red", 0.8)
            _draw_boxes(ax, pred, "green", 0.8)
            ax.set_xlim(extent[0], extent[3])
            ax.set_ylim(extent[1], extent[4])
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{name}: {title}", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_maps(maps, path, extent) -> None:
    """Figure 6 style heatmaps, e.g. {"observability M^": (H, W), "temporal belief |h|": (H, W)}."""
    fig, axes = plt.subplots(1, len(maps), figsize=(6 * len(maps), 3.2), squeeze=False)
    for ax, (name, m) in zip(axes[0], maps.items()):
        im = ax.imshow(m, origin="lower", extent=[extent[0], extent[3], extent[1], extent[4]], cmap="viridis")
        ax.set_title(name)
        fig.colorbar(im, ax=ax, fraction=0.025)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_noise_curve(curves, path, ylabel="AP@0.7 (global sort)") -> None:
    """Figure 4 style: ``curves`` = {method: [(noise std, AP), ...]}."""
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name, pts in curves.items():
        x, y = zip(*pts)
        ax.plot(x, [100 * v for v in y], marker="o", label=name)
    ax.set_xlabel("pose noise std (m and deg)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
