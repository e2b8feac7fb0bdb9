"""int8 agent graph: ONNX Runtime's static quantisation of the encoder, calibrated on training frames.

The convolutions of the agent graph (the PointPillars backbone, its upsampling and the SOM
convolution) get int8 weights (per output channel) and int8 activations (QDQ format), with the
activation ranges measured on ``frames`` frames of the training split, every agent of each
frame. The pillar feature net, the scatter and the SOM normalisation stay fp32, and so does the
whole ego graph. Writes ``agent.int8.onnx`` beside ``agent.onnx``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .onnx_export import MANIFEST, read_manifest, require_onnx

log = logging.getLogger(__name__)


def calibration_inputs(cfg, data_root, frames: int, split: str = "train"):
    """Agent-graph inputs of the first ``frames`` frames of ``split`` (every agent of a frame),
    frames spread evenly over the split's scenarios."""
    from ..data import CoopDataset, StreamDataset
    from .runtime import agent_feed, send_threshold

    base = CoopDataset(cfg.data, cfg.wild, split, root=data_root)
    ds = StreamDataset(base, cfg, cfg.wild)
    if len(ds) == 0:
        raise ValueError(f"{data_root}: split '{split}' has no frames to calibrate on")
    idx = np.unique(np.linspace(0, len(ds) - 1, num=min(frames, len(ds))).round().astype(int))
    threshold = send_threshold(cfg)
    for i in idx:
        for j, (pts, coords, counts) in enumerate(ds[int(i)].pillars):
            yield agent_feed(pts, coords, counts, threshold, ego=j == 0)


def quantize_agent(onnx_dir, cfg, data_root, frames: int = 32) -> Path:
    """``agent.onnx`` -> ``agent.int8.onnx`` in ``onnx_dir`` (static, QDQ, per-channel int8),
    calibrated on ``frames`` frames of the training split of ``data_root``."""
    return quantize_with(onnx_dir, calibration_inputs(cfg, data_root, frames),
                         {"data": str(data_root), "split": "train", "frames": int(frames)})


def quantize_with(onnx_dir, inputs, calibration: dict) -> Path:
    """``quantize_agent`` with any iterable of agent-graph feeds (``calibration`` describes them
    in the manifest)."""
    require_onnx()
    import json

    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    onnx_dir = Path(onnx_dir)
    man = read_manifest(onnx_dir)
    src = onnx_dir / man["graphs"]["agent"]["file"]
    pre = onnx_dir / "agent.pre.onnx"
    dst = onnx_dir / "agent.int8.onnx"
    quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(inputs)
            self.n = 0

        def get_next(self):
            item = next(self.it, None)
            self.n += item is not None
            return item

    reader = Reader()
    try:
        quantize_static(str(pre), str(dst), reader, quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                        op_types_to_quantize=["Conv", "ConvTranspose"], calibrate_method=CalibrationMethod.MinMax,
                        extra_options={"ActivationSymmetric": True})
    finally:
        pre.unlink(missing_ok=True)
    man["graphs"]["agent_int8"] = {"file": dst.name, "calibration": {**calibration, "agent_inputs": reader.n},
                                   "quantised": ["Conv", "ConvTranspose"], "format": "QDQ, per-channel int8 weights, "
                                   "symmetric int8 activations (min-max)"}
    (onnx_dir / MANIFEST).write_text(json.dumps(man, indent=2))
    log.info("wrote %s (calibrated on %d agent inputs)", dst, reader.n)
    return dst
