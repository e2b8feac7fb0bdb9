"""``world4v2x export-onnx``: a trained checkpoint -> ``agent.onnx``, ``ego.onnx`` and a manifest.

The manifest (``manifest.json``) binds the graphs to the checkpoint they came from (its SHA-256)
and to the settings baked into them (the head's ``top_k``, the grid), so a runtime never runs
graphs of another checkpoint: ``find_or_export`` re-exports when they do not match.
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from pathlib import Path

import numpy as np
import torch

from .graphs import AgentGraph, EgoGraph, ExportError, check_exportable, memory_names, zero_memory

log = logging.getLogger(__name__)

OPSET = 20  # GridSample and AffineGrid as ONNX operators
MANIFEST = "manifest.json"
FORMAT = "world4v2x-onnx-1"


def require_onnx():
    """The optional ``onnx`` extra, or a clear error saying how to install it."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError as exc:
        raise ExportError(f"the ONNX export and runtime need the 'onnx' extra ({exc.name} is missing): "
                          "pip install 'world4v2x[onnx]'") from None


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def example_pillars(cfg, n: int = 64, seed: int = 0):
    """Synthetic pillars of one agent for tracing: ``n`` distinct cells, 1..T points each."""
    d = cfg.data
    rng = np.random.default_rng(seed)
    nx, ny = cfg.grid_size[0], cfg.grid_size[1]
    cells = rng.choice(nx * ny, size=n, replace=False)
    coords = np.stack([cells // nx, cells % nx], 1).astype(np.int64)
    t = d.max_points_per_pillar
    counts = rng.integers(1, t + 1, size=n).astype(np.int64)
    pts = np.zeros((n, t, 4), np.float32)
    for i, (iy, ix) in enumerate(coords):
        k = counts[i]
        pts[i, :k, 0] = d.lidar_range[0] + (ix + rng.random(k)) * d.voxel_size[0]
        pts[i, :k, 1] = d.lidar_range[1] + (iy + rng.random(k)) * d.voxel_size[1]
        pts[i, :k, 2] = d.lidar_range[2] + rng.random(k) * (d.lidar_range[5] - d.lidar_range[2])
        pts[i, :k, 3] = rng.random(k)
    return torch.from_numpy(pts), torch.from_numpy(coords), torch.from_numpy(counts)


def _export(module, args, path, input_names, output_names, dynamic_axes) -> None:
    with warnings.catch_warnings():  # the TorchScript exporter's notes on traced constants
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), dynamo=False, opset_version=OPSET, input_names=input_names,
                          output_names=output_names, dynamic_axes=dynamic_axes, do_constant_folding=True)


def export_onnx(checkpoint, out_dir, overrides: list[str] | None = None) -> dict:
    """Exports the agent and ego graphs of ``checkpoint`` into ``out_dir``; returns the manifest."""
    require_onnx()
    import onnx

    from ..config import config_to_dict
    from ..engine.inference import load_trained

    model, cfg, ck = load_trained(checkpoint, overrides, device="cpu")
    check_exportable(model, cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    agent, ego = AgentGraph(model).eval(), EgoGraph(model).eval()
    pillars, coords, counts = example_pillars(cfg)
    thr = torch.tensor([-1.0])
    with torch.no_grad():
        x0, m0 = agent(pillars, coords, counts, thr)
    _export(agent, (pillars, coords, counts, thr), out / "agent.onnx", ["pillars", "coords", "counts", "send_threshold"],
            ["x", "m"], {"pillars": {0: "pillars"}, "coords": {0: "pillars"}, "counts": {0: "pillars"}})
    # two agents for tracing: the ego and one other 3 m ahead, turned by 10 degrees
    t = torch.eye(4).repeat(2, 1, 1)
    c, s = np.cos(np.radians(10.0)), np.sin(np.radians(10.0))
    t[1, :2, :2] = torch.tensor([[c, -s], [s, c]])
    t[1, 0, 3] = 3.0
    mem_names = memory_names(model)
    memory = zero_memory(model, x0.shape[-2:])
    ego_in = ["x", "m", "t", "motion", *mem_names]
    ego_out = ["boxes", "scores", *[f"{n}_out" for n in mem_names]]
    _export(ego, (torch.cat([x0, x0]), torch.cat([m0, m0]), t, torch.eye(4)[None], *memory), out / "ego.onnx", ego_in,
            ego_out, {"x": {0: "agents"}, "m": {0: "agents"}, "t": {0: "agents"}})
    for name in ("agent.onnx", "ego.onnx"):
        onnx.checker.check_model(str(out / name), full_check=True)
    # the inputs the graph kept (without a memory the ego motion is unused and dropped)
    ego_in = [i.name for i in onnx.load(str(out / "ego.onnx"), load_external_data=False).graph.input]
    manifest = {
        "format": FORMAT, "checkpoint": str(ck["path"]), "checkpoint_sha256": file_sha256(ck["path"]),
        "overrides": list(overrides or []), "opset": OPSET, "torch": torch.__version__, "top_k": int(model.top_k),
        "map_shape": [int(model.channels), *[int(v) for v in x0.shape[-2:]]], "memory": mem_names,
        "graphs": {"agent": {"file": "agent.onnx", "inputs": ["pillars", "coords", "counts", "send_threshold"],
                             "outputs": ["x", "m"]},
                   "ego": {"file": "ego.onnx", "inputs": ego_in, "outputs": ego_out}},
        "config": config_to_dict(cfg),
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2))
    log.info("wrote %s (agent.onnx, ego.onnx)", out)
    return manifest


def default_dir(checkpoint) -> Path:
    """Where the graphs of a checkpoint file live by default: ``<file stem>.onnx/`` beside it."""
    p = Path(checkpoint)
    return p.with_name(p.stem + ".onnx") if p.is_file() else p / "onnx"


def read_manifest(onnx_dir) -> dict:
    path = Path(onnx_dir) / MANIFEST
    try:
        man = json.loads(path.read_text())
    except FileNotFoundError:
        raise ExportError(f"{path}: no exported graphs here (world4v2x export-onnx CHECKPOINT --out {onnx_dir})") from None
    except json.JSONDecodeError as exc:
        raise ExportError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(man, dict) or man.get("format") != FORMAT:
        raise ExportError(f"{path}: format: expected '{FORMAT}', got {man.get('format') if isinstance(man, dict) else man!r}")
    for g in ("agent", "ego"):
        f = Path(onnx_dir) / man.get("graphs", {}).get(g, {}).get("file", f"{g}.onnx")
        if not f.is_file():
            raise ExportError(f"{path}: graphs.{g}: {f} is missing")
    return man


def matches(man: dict, checkpoint_file, top_k: int) -> str | None:
    """None when the exported graphs fit the checkpoint and ``top_k``, else why not."""
    if man.get("checkpoint_sha256") != file_sha256(checkpoint_file):
        return f"exported from another checkpoint ({man.get('checkpoint')})"
    if int(man.get("top_k", -1)) != int(top_k):
        return f"exported with model.head.top_k={man.get('top_k')}, here {top_k}"
    return None
