"""A trained model as a streaming perception component.

    det = StreamingDetector("checkpoints/demo/world4v2x.pt")
    det.reset()                                  # at a scene start
    boxes, scores = det.detect_arrays([ego_points, cav_points], [ego_pose, cav_pose])

Boxes are (K, 7) ``(x, y, z, dx, dy, dz, yaw)`` in the ego LiDAR frame, scores (K,).
"""

from __future__ import annotations

import numpy as np
import torch

from .data import FrameInput, Sample, collate, prepare_frame
from .data.dataset import frame_seed
from .data.batch import voxelize_agents
from .engine.demo import load_trained
from .engine.evaluate import boxes_from_output
from .geometry import relative_transform


class StreamingDetector:
    """Loads a checkpoint; one call per frame; the world memory is carried between calls."""

    def __init__(self, checkpoint, device=None, overrides: list[str] | None = None):
        self.model, self.cfg, _ = load_trained(checkpoint, overrides, device=device)
        self.device = next(self.model.parameters()).device
        self._last_pose = None
        self._frame = 0

    def reset(self) -> None:
        """Forget the memory (scene start)."""
        self.model.reset()
        self._last_pose = None
        self._frame = 0

    @torch.no_grad()
    def detect(self, frame: FrameInput | Sample):
        """A frame from the data layer (``Sample`` or voxelised ``FrameInput``) -> (boxes, scores)."""
        fin = prepare_frame(frame, self.cfg) if isinstance(frame, Sample) else frame
        out = self.model.step(collate([fin]).to(self.device))
        self.last_output = out
        (boxes, scores), = boxes_from_output(out, self.model, self.cfg)
        return boxes, scores

    def detect_arrays(self, points: list, poses: list, is_rsu: list | None = None, scene: str = "live"):
        """The caller's own arrays: per agent (N, 4) x, y, z, intensity in its LiDAR frame and its
        6-vector pose ``[x, y, z, roll, yaw, pitch]`` (deg, CARLA convention); agent 0 is the ego."""
        pillars = voxelize_agents(points, self.cfg)
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
        start = self._last_pose is None
        motion = np.eye(4) if start else relative_transform(self._last_pose, poses[0])  # T(ego t-1 -> ego t)
        self._last_pose = poses[0].copy()
        n = len(points)
        fin = FrameInput(pillars, poses, motion, np.zeros(n, np.int64), np.asarray(is_rsu or [False] * n, bool),
                         np.zeros((0, 7), np.float32), np.zeros(0, np.int64), scene, self._frame, 0, start,
                         frame_seed(scene, self._frame), list(range(n)))
        self._frame += 1
        return self.detect(fin)
