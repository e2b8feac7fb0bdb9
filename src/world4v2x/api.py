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
from .data.batch import merge_in_ego_frame, voxelize_agents
from .engine.inference import boxes_from_output, load_trained
from .eval.evidence import EvidenceGate
from .geometry import relative_transform


class InputError(ValueError):
    """Arrays given to ``detect_arrays`` do not fit; the message names the argument and agent."""


def check_arrays(points, poses, is_rsu=None):
    """Validates the caller's arrays -> (list of (N, 4) float32, (L, 6) float64, list of bool).

    One agent per entry of ``points``, the same number of poses (and RSU flags); every value
    finite. Nothing is broadcast: a missing pose is an error, not a copy of another's.
    """
    if isinstance(points, np.ndarray) and points.ndim == 2:
        raise InputError("points: a list with one (N, 4) array per agent is expected, got a single array")
    try:
        points = list(points)
    except TypeError:
        raise InputError(f"points: a list of (N, 4) arrays is expected, got {type(points).__name__}") from None
    if not points:
        raise InputError("points: at least the ego's cloud is needed (agent 0)")
    clouds = []
    for i, p in enumerate(points):
        try:
            a = np.asarray(p, dtype=np.float32)
        except (TypeError, ValueError):
            raise InputError(f"points[{i}]: not a numeric array ({type(p).__name__})") from None
        if a.ndim != 2 or a.shape[1] != 4:
            raise InputError(f"points[{i}]: shape {a.shape}, expected (N, 4) x, y, z, intensity")
        if not np.isfinite(a).all():
            raise InputError(f"points[{i}]: holds NaN or infinite values")
        clouds.append(a)
    try:
        pz = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("poses: not a numeric array of 6-vectors") from None
    if pz.ndim != 2 or pz.shape != (len(clouds), 6):
        raise InputError(f"poses: shape {pz.shape}, expected ({len(clouds)}, 6): one [x, y, z, roll, yaw, pitch] per "
                         "point cloud")
    if not np.isfinite(pz).all():
        bad = int(np.nonzero(~np.isfinite(pz).all(axis=1))[0][0])
        raise InputError(f"poses[{bad}]: holds NaN or infinite values")
    if is_rsu is None:
        flags = [False] * len(clouds)
    else:
        flags = list(is_rsu)
        if len(flags) != len(clouds) or not all(isinstance(f, (bool, np.bool_)) for f in flags):
            raise InputError(f"is_rsu: {len(clouds)} booleans expected (one per agent), got {is_rsu!r}")
        if flags[0]:
            raise InputError("is_rsu[0]: agent 0 is the ego and must be a vehicle")
    return clouds, pz, [bool(f) for f in flags]


class StreamingDetector:
    """Loads a checkpoint; one call per frame; the world memory is carried between calls.

    ``backend="onnxruntime"`` runs the exported agent and ego graphs instead of PyTorch
    (``onnx_dir``, else ``<checkpoint stem>.onnx/`` beside the file, else exported now; ``int8``:
    the quantised agent graph): the same calls, the same boxes within rounding."""

    def __init__(self, checkpoint, device=None, overrides: list[str] | None = None, backend: str = "torch",
                 onnx_dir=None, int8: bool = False):
        self.model, self.cfg, ck = load_trained(checkpoint, overrides, device=device if backend == "torch" else "cpu")
        self.backend = backend
        if backend != "torch" or int8 or onnx_dir is not None:
            from .deploy.runtime import load_backend

            self.model = load_backend(backend, ck["path"], self.model, self.cfg, overrides, onnx_dir, int8)
        self.device = next(self.model.parameters()).device
        self._last_pose = None
        self._frame = 0
        self.gate = EvidenceGate(self.cfg)  # post.evidence_frames > 0: the evidence gate's window

    def reset(self) -> None:
        """Forget the memory (scene start)."""
        self.model.reset()
        self.gate.reset()
        self._last_pose = None
        self._frame = 0

    @torch.no_grad()
    def detect(self, frame: FrameInput | Sample):
        """A frame from the data layer (``Sample`` or voxelised ``FrameInput``) -> (boxes, scores)."""
        fin = prepare_frame(frame, self.cfg) if isinstance(frame, Sample) else frame
        batch = collate([fin]).to(self.device)
        out = self.model.step(batch)
        self.last_output = out
        (boxes, scores), = boxes_from_output(out, self.model, self.cfg, self.gate, batch)
        return boxes, scores

    def detect_arrays(self, points: list, poses: list, is_rsu: list | None = None, scene: str = "live"):
        """The caller's own arrays: per agent (N, 4) x, y, z, intensity in its LiDAR frame and its
        6-vector pose ``[x, y, z, roll, yaw, pitch]`` (deg, CARLA convention); agent 0 is the ego."""
        points, poses, is_rsu = check_arrays(points, poses, is_rsu)
        sent = 0
        if self.cfg.data.merge_clouds:  # early fusion: one merged cloud in the ego frame
            union, sent = merge_in_ego_frame(points, poses)
            points, poses, is_rsu = [union], poses[:1], is_rsu[:1]
        pillars = voxelize_agents(points, self.cfg)
        start = self._last_pose is None
        motion = np.eye(4) if start else relative_transform(self._last_pose, poses[0])  # T(ego t-1 -> ego t)
        self._last_pose = poses[0].copy()
        n = len(points)
        fin = FrameInput(pillars, poses, motion, np.zeros(n, np.int64), np.asarray(is_rsu, bool),
                         np.zeros((0, 7), np.float32), np.zeros(0, np.int64), scene, self._frame, 0, start,
                         frame_seed(scene, self._frame), list(range(n)), points_sent=sent)
        self._frame += 1
        return self.detect(fin)
