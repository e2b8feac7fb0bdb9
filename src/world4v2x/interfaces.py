"""The contracts between the layers: the batch the data layer produces and the models consume,
and the messages a model reports for evaluation to count. Both ``data`` and ``models`` import
from here; neither imports the other, and ``models`` never imports ``eval``.

Batch contract (named, typed): per-agent pillars stacked over the batch with ``record_len``;
pairwise transforms ``(B, L, L, 4, 4)`` from the transmitted (noisy, delayed) poses with
``T[b, i, j]`` mapping agent i's frame into agent j's; agent 0 of every sample is the ego.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch


@dataclass
class CoopBatch:
    """A batch of cooperative frames (one time step).

    pillars (sum P, T, 4) x, y, z, intensity in each agent's own frame; pillar_coords (sum P, 3)
    as (agent row in the stacked batch, iy, ix); pillar_counts (sum P,); record_len (B,) agents
    per sample; pairwise_t (B, L, L, 4, 4); ego_motion (B, 4, 4) T(ego t-1 -> ego t);
    agent_mask / delay (frames) / is_rsu / speed (km/h, from the frame yaml's ``ego_speed``)
    (B, L); gt_boxes (B, G, 7) ego frame at t with gt_mask, gt_ids (B, G); scenario_start (B,)
    bool; seeds (B,) per (scenario, frame); agent_ids per sample (ego first); points_sent (B,)
    raw LiDAR points the non-ego agents transmitted (early fusion only, else 0); dc_boxes (B, K,
    7) with dc_mask (B, K): the don't-care boxes of ``data.gt: recent`` (None otherwise); gt_age
    (B, G): frames since a member agent last hit each GT box (0: visible now; -1 padding; None
    where the ground truth carries no ages).
    """

    pillars: torch.Tensor
    pillar_coords: torch.Tensor
    pillar_counts: torch.Tensor
    record_len: torch.Tensor
    pairwise_t: torch.Tensor
    ego_motion: torch.Tensor
    agent_mask: torch.Tensor
    delay: torch.Tensor
    is_rsu: torch.Tensor
    gt_boxes: torch.Tensor
    gt_mask: torch.Tensor
    gt_ids: torch.Tensor
    scenario_start: torch.Tensor
    seeds: torch.Tensor
    scenario: list
    frame: list
    ego_id: list
    speed: torch.Tensor | None = None
    agent_ids: list = field(default_factory=list)
    points_sent: torch.Tensor | None = None
    dc_boxes: torch.Tensor | None = None
    dc_mask: torch.Tensor | None = None
    gt_age: torch.Tensor | None = None

    def to(self, device) -> "CoopBatch":
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v.to(device, non_blocking=True) if torch.is_tensor(v) else v
        return CoopBatch(**kw)

    @property
    def batch_size(self) -> int:
        return int(self.record_len.shape[0])

    def agent_rows(self, name: str) -> torch.Tensor:
        """A (B, L) per-agent field (``delay``, ``is_rsu``, ``speed``) as one row per stacked agent
        (sum N,), in the order of the stacked per-agent tensors."""
        v = getattr(self, name)
        if v is None:
            v = torch.zeros_like(self.delay, dtype=torch.float32)
        return torch.cat([v[b, :n] for b, n in enumerate(self.record_len.tolist())])


def split_by_agent(x: torch.Tensor, record_len: torch.Tensor | None) -> list[torch.Tensor]:
    """(sum N_b, ...) stacked per-agent tensor -> list of B tensors (N_b, ...). ``record_len``
    None: every row belongs to one sample (a graph with a dynamic number of agents)."""
    if record_len is None:
        return [x]
    return list(torch.split(x, [int(n) for n in record_len.tolist()], dim=0))


@dataclass(frozen=True)
class Message:
    """What one agent transmits to the ego in one frame, as the model reports it; evaluation
    turns it into bytes (``eval.comm.frame_bytes``).

    kind: "features" (BEV cells), "points" (raw LiDAR), "boxes" (late fusion), "mask"
    (a confidence/selection map shared before the features); values: scalars sent; itemsize:
    bytes per scalar; index_bits: bookkeeping of sparse positions (an occupancy bitmap, cluster
    indices).
    """

    kind: str
    values: int
    itemsize: int
    index_bits: int = 0


def feature_message(channels: int, cells: int, total_cells: int, dtype: torch.dtype, sparse: bool) -> Message:
    """A BEV feature message: dense (all ``total_cells``) or sparse (``cells`` of them plus a
    1-bit-per-cell occupancy map)."""
    item = torch.empty((), dtype=dtype).element_size()
    if not sparse:
        return Message("features", channels * total_cells, item)
    return Message("features", channels * cells, item, index_bits=total_cells)
