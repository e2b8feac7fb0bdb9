"""CenterPoint head: the module returns raw maps; targets and decoding are pure functions."""

from .centerpoint import CenterPointHead, heatmap_branch
from .decode import decode_boxes
from .targets import BEVGrid, batch_targets, build_targets, draw_gaussian, gaussian_radius

__all__ = ["BEVGrid", "batch_targets", "CenterPointHead", "build_targets", "decode_boxes", "draw_gaussian", "gaussian_radius"]
