"""Geometry, in one place: poses, transforms, boxes, rotated BEV IoU and the BEV warp."""

from .boxes import (
    boxes_in_range,
    boxes_to_bev_corners,
    boxes_to_corners,
    corners_in_range,
    corners_to_boxes,
    footprint_distance,
    in_box_frame,
    points_in_boxes,
    transform_boxes,
    transform_boxes_torch,
    vehicle_corners_world,
    vehicles_to_boxes,
)
from .iou import bev_iou
from .transforms import (
    invert_rigid,
    pairwise_transforms,
    pose_to_matrix,
    relative_transform,
    transform_points,
)

__all__ = [
    "bev_iou",
    "boxes_in_range",
    "boxes_to_bev_corners",
    "boxes_to_corners",
    "corners_in_range",
    "corners_to_boxes",
    "footprint_distance",
    "in_box_frame",
    "points_in_boxes",
    "invert_rigid",
    "pairwise_transforms",
    "pose_to_matrix",
    "relative_transform",
    "transform_boxes",
    "transform_boxes_torch",
    "transform_points",
    "vehicle_corners_world",
    "vehicles_to_boxes",
]
