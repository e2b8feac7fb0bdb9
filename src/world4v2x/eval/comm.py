"""Communication volume: bytes each agent sends per frame."""

from __future__ import annotations

import math

import torch

from ..interfaces import Message


def message_bytes(shape, dtype: torch.dtype, mask: torch.Tensor | None = None) -> int:
    """Bytes of one transmitted BEV message ``(C, H, W)`` of ``dtype``.

    Dense when ``mask`` is None. With a sparsity mask (H, W) only the selected cells' C values
    are sent, plus a 1-bit-per-cell occupancy map (Where2comm-style selection).
    """
    c, h, w = (int(v) for v in shape)
    item = torch.empty((), dtype=dtype).element_size()
    if mask is None:
        return c * h * w * item
    cells = int((mask != 0).sum())
    return cells * c * item + math.ceil(h * w / 8)


def message_nbytes(msg: Message) -> int:
    """Bytes of one reported message: its values plus its sparse-position bookkeeping."""
    return int(msg.values) * int(msg.itemsize) + math.ceil(int(msg.index_bits) / 8)


def frame_bytes(messages: list) -> int:
    """Bytes all non-ego agents of one sample sent this frame (``ModelOutput.messages[b]``)."""
    return sum(message_nbytes(m) for m in messages if m is not None)


def summarize_comm(bytes_per_frame: list[float]) -> dict:
    """Mean MB per frame and Where2comm's log2(bytes) of the mean."""
    if not bytes_per_frame:
        return {"mean_mb_per_frame": 0.0, "log2_bytes": 0.0, "frames": 0}
    mean = sum(bytes_per_frame) / len(bytes_per_frame)
    return {"mean_mb_per_frame": mean / 2**20, "log2_bytes": math.log2(mean) if mean > 0 else 0.0,
            "frames": len(bytes_per_frame)}
