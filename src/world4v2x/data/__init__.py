"""OPV2V/V2XSet data layer: index, samples under the wild settings, voxeliser, batches."""

from .batch import (ClipDataset, CoopBatch, FrameInput, LaneClipDataset, StreamDataset, collate, collate_clips,
                    dont_care_arrays, ground_truth_arrays, loader_iter, prepare_frame, split_by_agent)
from .dataset import AgentFrame, CoopDataset, DatasetError, Sample, Scenario, draw_rng, index_split, load_meta, load_points, prepare_cache
from .voxelize import voxelize

__all__ = [
    "AgentFrame", "ClipDataset", "CoopBatch", "CoopDataset", "DatasetError", "FrameInput", "LaneClipDataset", "Sample",
    "Scenario", "StreamDataset", "collate", "collate_clips", "dont_care_arrays", "draw_rng", "ground_truth_arrays", "index_split", "load_meta",
    "load_points", "loader_iter", "prepare_cache", "prepare_frame", "split_by_agent", "voxelize",
]
