"""Compositions (``model.mode``): which agents go through the one fixed stage order and what they
send, as registered objects without parameters of their own (so a checkpoint's weights do not
depend on them).

- ``cooperative``: intermediate fusion, every agent's map through communication, warp, fusion;
- ``single``: the ego's own map only (nothing sent);
- ``late``: trained as ``single``; at inference every agent runs the single-agent detector on its
  own map and sends its boxes above the score threshold, merged with the ego's in the ego frame
  (evaluation runs the one NMS across agents);
- ``early``: the data layer merged every agent's points into the ego's cloud
  (``data.merge_clouds``); what was sent is those raw points.

Register another with ``@register_composition("name")`` (and name it in ``config.ModelConfig.mode``).
"""

from __future__ import annotations

import torch

from ..geometry.boxes import transform_boxes_torch
from ..interfaces import CoopBatch, Message
from ..precision import use_channels_last
from .registry import registrar

COMPOSITIONS: dict = {}
register_composition = registrar(COMPOSITIONS, "composition")


def ego_rows(batch: CoopBatch) -> torch.Tensor:
    """The stacked row of each sample's ego (agent 0)."""
    return (torch.cumsum(batch.record_len, 0) - batch.record_len).to(batch.pillars.device)


def ego_only(batch: CoopBatch) -> CoopBatch:
    """Keeps each sample's ego (agent 0) only: the single-agent (no communication) input."""
    starts = torch.cumsum(batch.record_len, 0) - batch.record_len
    row_of = torch.full((int(batch.record_len.sum()),), -1, dtype=torch.long, device=batch.record_len.device)
    row_of[starts] = torch.arange(len(starts), device=row_of.device)
    new_row = row_of[batch.pillar_coords[:, 0]]
    keep = new_row >= 0
    coords = batch.pillar_coords[keep].clone()
    coords[:, 0] = new_row[keep]
    kw = dict(batch.__dict__)
    kw.update(pillars=batch.pillars[keep], pillar_coords=coords, pillar_counts=batch.pillar_counts[keep],
              record_len=torch.ones_like(batch.record_len), pairwise_t=batch.pairwise_t[:, :1, :1],
              agent_mask=batch.agent_mask[:, :1], delay=batch.delay[:, :1], is_rsu=batch.is_rsu[:, :1],
              speed=batch.speed[:, :1] if batch.speed is not None else None,
              agent_ids=[ids[:1] for ids in batch.agent_ids])
    return CoopBatch(**kw)


@register_composition("cooperative")
class Cooperative:
    """Intermediate fusion: every agent's map through the stages; the base of the others."""

    # the model runs its own inference path instead of the stages (``infer``)
    own_inference = False
    # only the ego's map enters the stages
    ego_only = False

    def agents(self, batch: CoopBatch) -> CoopBatch:
        """The agents whose pillars the encoder sees."""
        return ego_only(batch) if self.ego_only else batch

    def messages(self, batch: CoopBatch, per_row: list) -> list:
        """Per stacked row messages (None for the egos) -> per sample what its non-ego agents sent."""
        out, row = [], 0
        for n in batch.record_len.tolist():
            out.append([msg for msg in per_row[row:row + n] if msg is not None])
            row += n
        return out

    def infer(self, model, batch: CoopBatch):  # pragma: no cover - only compositions with own_inference
        raise NotImplementedError


@register_composition("single")
class Single(Cooperative):
    """The ego's own map only; nothing is sent."""

    ego_only = True

    def messages(self, batch: CoopBatch, per_row: list) -> list:
        return [[] for _ in range(batch.batch_size)]


@register_composition("early")
class Early(Cooperative):
    """One merged cloud per sample from the data layer; what was sent is the raw points (4 fp32
    values each)."""

    def messages(self, batch: CoopBatch, per_row: list) -> list:
        return [[Message("points", 4 * int(p), 4)] if int(p) else [] for p in batch.points_sent.tolist()]


@register_composition("late")
class Late(Single):
    """Trained as ``single``; at inference each agent's own detections are moved into the ego frame."""

    own_inference = True

    def infer(self, model, batch: CoopBatch):
        """Every agent runs the single-agent detector on its own map; the boxes above the score
        threshold (what it sends: 7 box values + 1 score, fp32) are moved into the ego frame with
        the transmitted pose and merged with the ego's; evaluation then runs the one NMS."""
        from .world_model import ModelOutput

        rows = int(batch.record_len.sum())
        x = model.encoder(batch.pillars, batch.pillar_counts, batch.pillar_coords, rows,
                          channels_last=use_channels_last(model.channels_last, model.precision, batch.pillars.device)).float()
        x, m, _ = model.apply_som(x, batch.pillar_coords, rows)
        maps = {k: v.float() for k, v in model.head(x).items()}
        dets = model.head.decode(maps, model.grid)
        starts = ego_rows(batch).tolist()
        boxes, messages = [], []
        for b, (s, n) in enumerate(zip(starts, batch.record_len.tolist())):
            bs, ss, msgs = [], [], []
            for j in range(n):
                bx, sc = dets[s + j]
                if j > 0:
                    keep = sc >= model.late_score_threshold
                    bx, sc = transform_boxes_torch(bx[keep], batch.pairwise_t[b, j, 0].to(bx.dtype)), sc[keep]
                    msgs.append(Message("boxes", 8 * len(sc), 4))
                bs.append(bx)
                ss.append(sc)
            boxes.append((torch.cat(bs), torch.cat(ss)))
            messages.append(msgs)
        ego = {k: v[starts] for k, v in maps.items()}
        x0 = x[starts]
        return ModelOutput(ego, x0, m[starts], None, x0, messages, None, None, boxes)


def build_composition(mode: str):
    if mode not in COMPOSITIONS:
        raise KeyError(f"model.mode '{mode}' is not registered (known: {', '.join(sorted(COMPOSITIONS))})")
    return COMPOSITIONS[mode]()
