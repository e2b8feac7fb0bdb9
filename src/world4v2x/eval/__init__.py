"""Evaluation: AP (local and global sort), post-processing, temporal stability, communication."""

from .ap import DEFAULT_THRESHOLDS, EvalInputError, evaluate, match_frame, voc_ap
from .comm import message_bytes, summarize_comm
from .postprocess import postprocess, rotated_nms
from .report import ap_table, method_table
from .stability import temporal_stability

__all__ = [
    "DEFAULT_THRESHOLDS", "EvalInputError", "ap_table", "evaluate", "match_frame", "message_bytes",
    "method_table", "postprocess", "rotated_nms", "summarize_comm", "temporal_stability", "voc_ap",
]
