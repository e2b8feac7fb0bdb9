"""Evaluation: AP (local and global sort), post-processing, temporal stability, communication."""

from .ap import DEFAULT_THRESHOLDS, EvalInputError, evaluate, match_frame, opencood_eval, voc_ap, voc_curve
from .comm import frame_bytes, message_bytes, message_nbytes, summarize_comm
from .postprocess import postprocess, rotated_nms
from .report import ap_table, method_table, rank_summary, table_one, visibility_table
from .stability import temporal_stability
from .visibility import DISTANCE_BINS, ap_by_distance, recall_by_visibility

__all__ = [
    "DEFAULT_THRESHOLDS", "DISTANCE_BINS", "EvalInputError", "ap_by_distance", "frame_bytes", "message_nbytes", "recall_by_visibility", "ap_table", "evaluate", "match_frame", "message_bytes",
    "method_table", "opencood_eval", "postprocess", "rank_summary", "rotated_nms", "summarize_comm", "table_one", "temporal_stability", "visibility_table",
    "voc_ap", "voc_curve",
]
