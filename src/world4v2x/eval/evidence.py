"""The evidence gate: a detection is kept only where some agent saw something.

A memory keeps beliefs alive where no agent observes, and some of them never had anything behind
them: the ghosts of ``eval/ghosts.py``. The gate (``post.evidence_frames`` > 0) keeps a detection
only if a member agent (the ego, or an agent whose message arrived) got a LiDAR return at car
height (ego-frame z within ``post.evidence_z``) within ``post.evidence_dilation`` metres of the
detection's footprint (the inner 80 % of its length and width) during the last
``post.evidence_frames`` frames. A vehicle that went behind a bus keeps its evidence for that
window, the way ``data.gt: recent`` keeps it ground truth for ``data.recent_frames``.

What an agent contributes is what a 1-bit occupancy grid on its pillar grid would carry with its
message (``bytes_per_message``): the pillar cells holding a return in the band. Here those
returns are read from the batch's pillars (each agent's own frame) and taken into the ego frame
with the transform the ego has for the agent (``pairwise_t``: the transmitted, possibly noisy and
delayed pose). The window's earlier cells are kept as points in the ego frame and moved with the
ego motion every frame (no resampling), and forgotten at a scenario start or an ego change.
"""

from __future__ import annotations

import numpy as np

# footprint samples: 9 x 5 points over the inner 80 % of a box's length and width
_U, _V = (g.ravel() for g in np.meshgrid(np.linspace(-0.4, 0.4, 9), np.linspace(-0.4, 0.4, 5)))


def footprint_points(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 7) boxes -> x, y (N, 45): the footprint samples of each box in the boxes' frame."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    c, s = np.cos(b[:, 6:7]), np.sin(b[:, 6:7])
    lx, ly = _U[None] * b[:, 3:4], _V[None] * b[:, 4:5]
    return b[:, 0:1] + c * lx - s * ly, b[:, 1:2] + s * lx + c * ly


def grid_index(x: np.ndarray, y: np.ndarray, origin, cell, shape):
    """Points -> (ix, iy, ok): their cells on a grid of ``shape`` (H, W) with its corner at
    ``origin`` and cells of ``cell`` metres, and whether each lies on it."""
    ix = np.floor((x - origin[0]) / cell[0]).astype(np.int64)
    iy = np.floor((y - origin[1]) / cell[1]).astype(np.int64)
    return ix, iy, (ix >= 0) & (ix < shape[1]) & (iy >= 0) & (iy < shape[0])


def _dilate(mask: np.ndarray, steps: int) -> np.ndarray:
    """``steps`` rounds of 4-neighbour dilation (a diamond of radius ``steps`` cells)."""
    for _ in range(steps):
        out = mask.copy()
        out[1:] |= mask[:-1]
        out[:-1] |= mask[1:]
        out[:, 1:] |= mask[:, :-1]
        out[:, :-1] |= mask[:, 1:]
        mask = out
    return mask


class EvidenceGate:
    """Per stream: ``observe(batch)`` every frame (the agents that communicate: the ego alone
    for a single-agent model), then ``keep(sample, boxes)``."""

    def __init__(self, cfg):
        p, d = cfg.post, cfg.data
        self.frames = int(p.evidence_frames)
        self.z = (float(p.evidence_z[0]), float(p.evidence_z[1]))
        self.cell = (float(d.voxel_size[0]), float(d.voxel_size[1]))
        self.steps = int(round(float(p.evidence_dilation) / self.cell[0]))
        r = d.lidar_range
        self.origin = (float(r[0]), float(r[1]))
        self.shape = (int(round((r[4] - r[1]) / self.cell[1])), int(round((r[3] - r[0]) / self.cell[0])))  # (H, W)
        self._past: dict = {}  # sample index -> ((scenario, ego), [(N, 2) ego-frame cell centres, oldest first])
        self._maps: list = []
        self._now: list = []  # per sample: the evidence of the current frame alone
        self._senders: list = []  # per sample: the agents besides the ego whose grids were used

    @property
    def enabled(self) -> bool:
        return self.frames > 0

    def bytes_per_message(self) -> int:
        """What the occupancy grid adds to one agent's message: one bit per pillar cell."""
        return (self.shape[0] * self.shape[1] + 7) // 8 if self.enabled else 0

    def reset(self) -> None:
        self._past, self._maps, self._now, self._senders = {}, [], [], []

    def message_bytes(self, sample: int = 0) -> int:
        """What the occupancy grids added to this frame's messages of ``sample`` (none from an ego
        that had every point already: early fusion's merged cloud, a single agent)."""
        return self.bytes_per_message() * self._senders[sample] if self.enabled else 0

    def _cells(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) ego-frame points -> (M, 2) unique cell centres of the cells holding one."""
        ix, iy, ok = grid_index(xy[:, 0], xy[:, 1], self.origin, self.cell, self.shape)
        idx = np.unique(iy[ok] * self.shape[1] + ix[ok])
        return np.stack([self.origin[0] + (idx % self.shape[1] + 0.5) * self.cell[0],
                         self.origin[1] + (idx // self.shape[1] + 0.5) * self.cell[1]], axis=1)

    def observe(self, batch) -> None:
        """Adds this frame's evidence of every sample of ``batch`` (a ``CoopBatch``) to its window
        and builds the maps ``keep`` reads."""
        if not self.enabled:
            return
        pillars = batch.pillars.detach().float().cpu().numpy()
        counts = batch.pillar_counts.detach().cpu().numpy()
        rows = batch.pillar_coords[:, 0].detach().cpu().numpy()
        pair = batch.pairwise_t.detach().double().cpu().numpy()
        motion = batch.ego_motion.detach().double().cpu().numpy()
        starts = batch.scenario_start.detach().cpu().numpy()
        valid = np.arange(pillars.shape[1])[None, :] < counts[:, None]
        first = 0
        self._maps, self._now, self._senders = [], [], []
        for b, n in enumerate(batch.record_len.tolist()):
            key = (batch.scenario[b], batch.ego_id[b])
            prev_key, window = self._past.get(b, (None, []))
            if bool(starts[b]) or prev_key != key:
                window = []
            else:  # the earlier cells into this frame's ego frame
                m = motion[b]
                window = [c @ m[:2, :2].T + m[:2, 3] for c in window]
            pts = []
            for j in range(n):
                sel = rows == first + j
                p = pillars[sel][valid[sel]][:, :3].astype(np.float64)
                t = pair[b, j, 0]
                p = p @ t[:3, :3].T + t[:3, 3]
                pts.append(p[(p[:, 2] >= self.z[0]) & (p[:, 2] <= self.z[1]), :2])
            first += n
            self._senders.append(n - 1)
            window = (window + [self._cells(np.concatenate(pts) if pts else np.zeros((0, 2)))])[-self.frames:]
            self._past[b] = (key, window)
            self._maps.append(self._grid(window))
            self._now.append(self._grid(window[-1:]))

    def _grid(self, window: list) -> np.ndarray:
        """The dilated (H, W) evidence map of a list of cell-centre arrays."""
        grid = np.zeros(self.shape, bool)
        if window:
            c = np.concatenate(window)
            ix, iy, ok = grid_index(c[:, 0], c[:, 1], self.origin, self.cell, self.shape)
            grid[iy[ok], ix[ok]] = True
        return _dilate(grid, self.steps)

    def evidence_map(self, sample: int = 0) -> np.ndarray:
        """(H, W) bool on the pillar grid, ego frame: where a detection finds evidence."""
        return self._maps[sample]

    def keep(self, sample: int, boxes: np.ndarray, now: bool = False) -> np.ndarray:
        """(N,) bool: the boxes (N, 7; ego frame) with evidence on their footprint in the window
        (``now``: in the current frame alone)."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        if not self.enabled or not len(b):
            return np.ones(len(b), bool)
        ix, iy, ok = grid_index(*footprint_points(b), self.origin, self.cell, self.shape)
        hit = np.zeros(ix.shape, bool)
        hit[ok] = (self._now if now else self._maps)[sample][iy[ok], ix[ok]]
        return hit.any(axis=1)


def peak_within(prob: np.ndarray, grid, xy: np.ndarray, radius: float) -> np.ndarray:
    """The highest value of a BEV map ``prob`` (H, W) on ``grid`` (a ``BEVGrid``) over the cells
    whose centre lies within ``radius`` metres of each point ``xy`` (N, 2), and the point's own
    cell; 0 for a point off the map."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    rx, ry = int(np.ceil(radius / grid.cell_x)), int(np.ceil(radius / grid.cell_y))
    dx, dy = np.meshgrid(np.arange(-rx, rx + 1), np.arange(-ry, ry + 1))
    dx, dy = dx.ravel(), dy.ravel()
    ix, iy, _ = grid_index(xy[:, 0], xy[:, 1], (grid.xmin, grid.ymin), (grid.cell_x, grid.cell_y),
                           (grid.height, grid.width))
    cx, cy = ix[:, None] + dx[None], iy[:, None] + dy[None]  # (N, cells)
    d2 = ((grid.xmin + (cx + 0.5) * grid.cell_x - xy[:, :1]) ** 2 + (grid.ymin + (cy + 0.5) * grid.cell_y - xy[:, 1:]) ** 2)
    ok = (cx >= 0) & (cx < grid.width) & (cy >= 0) & (cy < grid.height)
    ok &= (d2 <= radius**2) | ((dx == 0) & (dy == 0))[None]
    val = np.zeros(cx.shape)
    val[ok] = prob[cy[ok], cx[ok]]
    return val.max(axis=1) if len(xy) else np.zeros(0)
