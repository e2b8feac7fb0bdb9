"""Per-stage latency, peak memory and parameters of World4V2X, its ablations and the baselines.

    python benchmarks/model_speed.py --preset opv2v --json bench_out/model_opv2v.json
    python benchmarks/model_speed.py --preset demo --json bench_out/model_demo.json
    python benchmarks/model_speed.py --preset opv2v --device cuda --json bench_out/model_opv2v_gpu.json

The comparison methods (models/baselines) run from their shipped configs (``demo_<name>`` for
the demo preset, ``<name>`` at OPV2V scale); early fusion gets one merged cloud (every agent's
pillars, capped by its ``max_pillars``). ``bytes_sent`` is the median per frame of what the
non-ego agents transmit (the models' reported messages, counted by ``eval.comm``).

Each variant and precision runs in its own process (so peak RSS is its own), streaming consecutive synthetic
frames (memory carried) under ``torch.no_grad``: (a) ``opv2v``: the full OPV2V grid 704 x 200 with
OpenCOOD's reference backbone, 5 agents with about 16k pillars each; (b) ``demo``: the demo preset,
3 agents. Prints a table and writes JSON: one object per variant with total_ms (median per
frame, the whole scene with every agent's encoder), ego_side_ms (the ego's own encoder plus
communication, fusion, TCE, CDR and head: what the ego waits for when every agent encodes its own
cloud), peak_rss_mb, params and stages_ms (medians).

``world4v2x_nchw`` and ``opencood_attfuse_ref_nchw`` (by name only) run the conv stages in the
contiguous NCHW layout instead of channels-last (``compute.channels_last``), for the layout's own
share of a comparison: ``--preset opv2v --precisions fp32 --variants
world4v2x,world4v2x_nchw,opencood_attfuse_ref,opencood_attfuse_ref_nchw``.

``--backends torch,onnxruntime,onnxruntime-int8`` also runs each exportable variant from its
ONNX graphs (``world4v2x export-onnx``; int8: the agent graph's convolutions, calibrated on 8
synthetic frames of the same kind, for timing): whole scene = every agent's graph one after
another + the ego graph, ego-side = the ego's own agent graph + the ego graph; stages ``agent``
(median per agent) and ``ego graph``. Weights are the untrained initialisation (timing only).
With an ONNX backend every variant of the run, PyTorch's too, starts CDR noise-free
(``model.cdr.inference_noise=false``, the shipped models' setting; the graphs do not draw noise).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402

VARIANTS = {
    "world4v2x": [],
    "world4v2x_unet": ["model.cdr.denoiser=unet", "model.cdr.hidden_channels=32"],
    "no_som": ["model.som.enabled=false"],
    "no_tce": ["model.tce.enabled=false"],
    "no_cdr": ["model.cdr.enabled=false"],
    "framewise": ["model.tce.enabled=false", "model.cdr.enabled=false"],  # the paper's Model 3
    "maxfuse": ["model.som.enabled=false", "model.tce.enabled=false", "model.cdr.enabled=false"],
    "single": ["model.som.enabled=false", "model.tce.enabled=false", "model.cdr.enabled=false", "model.mode=single"],
}
# the comparison methods: a shipped config per preset instead of overrides
METHODS = ("late", "early", "attfuse", "v2xvit", "where2comm", "select2col", "ermvp", "cost", "confidence_v2x")
VARIANTS.update({m: {"demo": f"demo_{m}", "opv2v": m} for m in METHODS})
# World4V2X on another row's aggregation and its controls (demo only), named as the main job's rows
# (``engine.demo.ALL_ROWS``), so that ``world4v2x table --latency`` finds each row under its name
VARIANTS.update({m: {"demo": f"demo_{c}"} for m, c in (("world4v2x_attention", "w_attention"), ("framewise_attention", "framewise_attention"),
                                                       ("w_cost", "w_cost"), ("w_v2xvit", "w_v2xvit"),
                                                       ("world4v2x_current", "w_current"))})
# OpenCOOD's AttFuse inference graph rebuilt for timing in the same run (benchmarks/opencood_ref.py),
# in the layout our models run by (``precision.use_channels_last``)
VARIANTS["opencood_attfuse_ref"] = {"opv2v": "opv2v_maxfuse"}
# the layout question, asked only by name (not in the default list): ``<variant>_nchw`` is the
# variant with contiguous NCHW conv stages (``compute.channels_last=false``), the layout OpenCOOD
# as released runs in
NCHW = "_nchw"
VARIANTS.update({v + NCHW: VARIANTS[v] for v in ("world4v2x", "opencood_attfuse_ref")})
# the variants the ONNX graphs cover (deploy.check_exportable)
EXPORTABLE = ("world4v2x", "no_som", "no_tce", "no_cdr", "framewise", "maxfuse", "single", "early")
PRESETS = {"opv2v": ("opv2v", 5, 16000), "demo": ("demo", 3, 3000)}
# the table's stage columns in the order data flows through the model
STAGES = ("encoder", "som", "communication", "fusion", "tce", "cdr", "head", "current head", "agent", "ego graph")


def ordered_stages(names) -> list:
    """The distinct stage names in ``STAGES`` order; a stage it does not name yet goes last, by
    name, rather than failing the table."""
    return sorted(set(names), key=lambda s: (STAGES.index(s) if s in STAGES else len(STAGES), s))


def synthetic_batch(cfg, agents: int, pillars: int, frame: int, device, early: bool = False):
    """A cooperative frame with ``pillars`` occupied pillars per agent (random cells and points);
    ``early``: one agent holding the merged cloud (every agent's pillars, capped by max_pillars)."""
    import numpy as np

    from world4v2x.data.batch import FrameInput, collate

    rng = np.random.default_rng(frame)
    nx, ny, _ = cfg.grid_size
    r, v = cfg.data.lidar_range, cfg.data.voxel_size
    t = cfg.data.max_points_per_pillar
    per = []
    sent = 0
    if early:
        sent = (agents - 1) * pillars * t // 2  # the other agents' raw points (half-full pillars on average)
        pillars, agents = min(agents * pillars, cfg.data.max_pillars), 1
    for _ in range(agents):
        cells = rng.choice(nx * ny, size=min(pillars, nx * ny), replace=False)
        coords = np.stack([cells // nx, cells % nx], axis=1)
        counts = rng.integers(1, t + 1, len(cells))
        feats = np.zeros((len(cells), t, 4), np.float32)
        for k in range(t):
            m = counts > k
            feats[m, k, 0] = r[0] + (coords[m, 1] + rng.random(m.sum())) * v[0]
            feats[m, k, 1] = r[1] + (coords[m, 0] + rng.random(m.sum())) * v[1]
            feats[m, k, 2] = rng.uniform(-2, 0.5, m.sum())
            feats[m, k, 3] = rng.random(m.sum())
        per.append((feats, coords.astype(np.int64), counts.astype(np.int64)))
    poses = np.array([[frame * 1.0 + 15 * i, 4.0 * i, 1.9, 0, 5.0 * i, 0] for i in range(agents)])
    motion = np.eye(4)
    motion[0, 3] = -1.0
    fi = FrameInput(per, poses, motion, np.zeros(agents, np.int64), np.zeros(agents, bool), np.zeros((0, 7), np.float32),
                    np.zeros(0, np.int64), "bench", frame, 1, frame == 0, frame, list(range(agents)), points_sent=sent)
    return collate([fi]).to(device)


def child(preset: str, variant: str, device: str, reps: int, threads: int, precision: str = "fp32",
          backend: str = "torch", noise_free: bool = False) -> dict:
    import torch

    torch.set_num_threads(threads)
    from world4v2x.config import load_config
    from world4v2x.models import build_model

    cfg_name, agents, pillars = PRESETS[preset]
    from world4v2x.engine.train import to_memory_format
    from world4v2x.precision import autocast, describe, use_bf16, use_channels_last

    from world4v2x.eval import frame_bytes

    var = VARIANTS[variant]
    over = (["compute.channels_last=false"] if variant.endswith(NCHW) else []) + [f"compute.precision={precision}"]
    over += ["model.cdr.inference_noise=false"] if noise_free else []
    if isinstance(var, dict):
        cfg = load_config(var[preset], over)
    else:
        cfg = load_config(cfg_name, [*var, *over])
    dev = torch.device(device)
    if variant.removesuffix(NCHW) == "opencood_attfuse_ref":
        return _reference_child(cfg, agents, pillars, dev, reps, threads, precision)
    model = to_memory_format(build_model(cfg).to(dev), cfg, dev).eval()
    frames = [synthetic_batch(cfg, agents, pillars, f, dev, early=cfg.data.merge_clouds) for f in range(reps + 1)]
    if backend != "torch":
        return _onnx_child(cfg, model, frames, agents, pillars, threads, backend)
    model.reset()
    model.timer.enabled = True
    totals, sent = [], []
    with torch.no_grad():
        for i, b in enumerate(frames):
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            out = model.step(b)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            if i > 0:  # the first frame warms up
                totals.append(1000.0 * (time.perf_counter() - t0))
                sent.append(frame_bytes(out.messages[0]))
    stages = {k: statistics.median(v[1:]) for k, v in model.timer.times.items() if len(v) > 1}
    # ego-side latency: in a deployment every agent runs its own encoder in parallel, so the ego
    # waits for its own encoder plus the rest (communication, fusion, TCE, CDR, head)
    b = frames[-1]
    ego = b.pillar_coords[:, 0] == 0
    ego_enc = []
    bf16 = use_bf16(cfg.compute.precision, dev)
    cl = use_channels_last(cfg.compute.channels_last, cfg.compute.precision, dev)
    with torch.no_grad(), autocast(bf16, dev):
        for _ in range(max(3, reps)):
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            model.encoder(b.pillars[ego], b.pillar_counts[ego], b.pillar_coords[ego], 1, channels_last=cl)
            if dev.type == "cuda":
                torch.cuda.synchronize()
            ego_enc.append(1000.0 * (time.perf_counter() - t0))
    ego_ms = statistics.median(ego_enc) + sum(v for k, v in stages.items() if k != "encoder")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out = {"total_ms": statistics.median(totals), "ego_side_ms": ego_ms, "precision": describe(precision, dev),
           "peak_rss_mb": rss, "params": sum(p.numel() for p in model.parameters()),
           "bytes_sent": statistics.median(sent) if sent else 0,
           "stages_ms": stages, "frames": len(totals), "agents": agents, "pillars_per_agent": pillars,
           "grid": list(cfg.grid_size[:2]), "bev": list(cfg.bev_shape), "cdr_steps": cfg.model.cdr.steps,
           "device": device, "threads": threads}
    if dev.type == "cuda":
        out["peak_gpu_mb"] = torch.cuda.max_memory_allocated() / 2**20
        out["fps"] = 1000.0 / out["total_ms"]
        out["gpu"] = torch.cuda.get_device_name()
    return out


def _onnx_child(cfg, model, frames, agents, pillars, threads, backend) -> dict:
    """The variant's exported graphs in ONNX Runtime on the same synthetic frames."""
    import tempfile

    import torch

    from world4v2x.deploy import check_exportable
    from world4v2x.deploy.onnx_export import export_onnx
    from world4v2x.deploy.quantize import quantize_with
    from world4v2x.deploy.runtime import OnnxRuntimeModel, batch_agent_feeds, send_threshold
    from world4v2x.engine.checkpoint import save_checkpoint
    from world4v2x.eval import frame_bytes

    check_exportable(model, cfg)
    int8 = backend == "onnxruntime-int8"
    with tempfile.TemporaryDirectory() as tmp:
        ck = save_checkpoint(Path(tmp) / "m.pt", model=model.float().to(memory_format=torch.contiguous_format), cfg=cfg)
        export_onnx(ck, Path(tmp) / "onnx")
        if int8:
            calib = [synthetic_batch(cfg, agents, pillars, 100 + f, "cpu") for f in range(8)]
            feeds = [f for b in calib for f in batch_agent_feeds(b, send_threshold(cfg))]
            quantize_with(Path(tmp) / "onnx", feeds, {"data": "synthetic benchmark frames", "frames": 8})
        runner = OnnxRuntimeModel(model, cfg, Path(tmp) / "onnx", int8=int8, threads=threads)
        runner.reset()
        totals, egos, per_agent, ego_graph, sent = [], [], [], [], []
        for i, b in enumerate(frames):
            out = runner.step(b)
            sent.append(frame_bytes(out.messages[0]))
            agent_ms, ego_ms = runner.timings["agent_ms"], runner.timings["ego_ms"]
            if i > 0:
                totals.append(sum(agent_ms) + ego_ms)
                egos.append(agent_ms[0] + ego_ms)
                per_agent += agent_ms
                ego_graph.append(ego_ms)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"total_ms": statistics.median(totals), "ego_side_ms": statistics.median(egos), "precision": backend,
            "peak_rss_mb": rss, "params": sum(p.numel() for p in model.parameters()), "bytes_sent": statistics.median(sent),
            "stages_ms": {"agent": statistics.median(per_agent), "ego graph": statistics.median(ego_graph)},
            "frames": len(totals), "agents": agents, "pillars_per_agent": pillars, "grid": list(cfg.grid_size[:2]),
            "bev": list(cfg.bev_shape), "device": "cpu", "threads": threads, "backend": backend}


def _reference_child(cfg, agents, pillars, dev, reps, threads, precision) -> dict:
    """Times OpenCOOD's AttFuse graph (opencood_ref.py) on the same synthetic frames, fp32 or bf16."""
    import torch

    from opencood_ref import OpenCOODAttFuseRef
    from world4v2x.precision import autocast, describe, use_bf16, use_channels_last

    nx, ny, _ = cfg.grid_size
    model = OpenCOODAttFuseRef(nx=nx, ny=ny, voxel=tuple(cfg.data.voxel_size), origin=tuple(cfg.data.lidar_range[:3]))
    model = model.to(dev).eval()
    bf16 = use_bf16(precision, dev)
    if use_channels_last(cfg.compute.channels_last, precision, dev):  # the layout rule our models run by
        model = model.to(memory_format=torch.channels_last)
    frames = [synthetic_batch(cfg, agents, pillars, f, dev) for f in range(reps + 1)]
    totals = []
    with torch.no_grad(), autocast(bf16, dev):
        for i, b in enumerate(frames):
            if dev.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            model(b.pillars, b.pillar_counts, b.pillar_coords, b.record_len.tolist())
            if dev.type == "cuda":
                torch.cuda.synchronize()
            if i > 0:
                totals.append(1000.0 * (time.perf_counter() - t0))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"total_ms": statistics.median(totals), "ego_side_ms": float("nan"), "precision": describe(precision, dev),
            "peak_rss_mb": rss, "params": sum(p.numel() for p in model.parameters()), "bytes_sent": 0,
            "stages_ms": {}, "frames": len(totals), "agents": agents, "pillars_per_agent": pillars,
            "grid": [nx, ny], "device": str(dev), "threads": threads,
            "note": "OpenCOOD AttFuse graph rebuilt for timing (benchmarks/opencood_ref.py), not OpenCOOD's code"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=list(PRESETS), default="demo")
    ap.add_argument("--json", default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--reps", type=int, default=None, help="timed frames (default 3 for opv2v, 10 for demo)")
    ap.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "2")))
    ap.add_argument("--variants", default=None, help="comma-separated (default: every variant the preset has)")
    ap.add_argument("--precisions", default="fp32,bf16", help="comma-separated: fp32, bf16, auto")
    ap.add_argument("--backends", default="torch", help="comma-separated: torch, onnxruntime, onnxruntime-int8 "
                                                         "(ONNX Runtime runs fp32 / int8 itself: --precisions applies to torch)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--noise-free", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    reps = a.reps or (3 if a.preset == "opv2v" else 10)
    if a.child:
        print(json.dumps(child(a.preset, a.child, a.device, reps, a.threads, a.precisions, a.backends, a.noise_free)))
        return 0
    res = {}
    names = a.variants.split(",") if a.variants else [v for v, d in VARIANTS.items()
                                                      if (not isinstance(d, dict) or a.preset in d) and not v.endswith(NCHW)]
    unknown = [v for v in names if v not in VARIANTS or (isinstance(VARIANTS[v], dict) and a.preset not in VARIANTS[v])]
    if unknown:
        print(f"unknown variant(s) for preset {a.preset}: {', '.join(unknown)}; known: "
              f"{', '.join(v for v, d in VARIANTS.items() if not isinstance(d, dict) or a.preset in d)}", file=sys.stderr)
        return 2
    runs = [(v, "torch", p) for v in names for p in a.precisions.split(",") if "torch" in a.backends.split(",")]
    runs += [(v, b, b.replace("onnxruntime", "ort").replace("-", " ")) for v in names for b in a.backends.split(",")
             if b != "torch" and v in EXPORTABLE]
    for v, backend, label in runs:
        prec = label if backend == "torch" else "fp32"
        r = subprocess.run([sys.executable, __file__, "--preset", a.preset, "--device", a.device, "--reps", str(reps),
                            "--threads", str(a.threads), "--precisions", prec, "--backends", backend, "--child", v]
                           + (["--noise-free"] if any(b != "torch" for b in a.backends.split(",")) else []),
                           capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS=str(a.threads)))
        if r.returncode != 0:
            print(r.stderr, file=sys.stderr)
            return 1
        res[f"{v} ({label})"] = json.loads(r.stdout.strip().splitlines()[-1])
    stages = ordered_stages(s for r in res.values() for s in r["stages_ms"])
    print(f"preset {a.preset} on {a.device}, {a.threads} threads, median of {reps} streamed frames")
    print("| variant | whole scene ms | ego-side ms | peak RSS MB | params | MB sent | " + " | ".join(stages) + " |")
    print("|---" * (6 + len(stages)) + "|")
    for v, r in res.items():
        print(f"| {v} | {r['total_ms']:.0f} | {r['ego_side_ms']:.0f} | {r['peak_rss_mb']:.0f} | {r['params'] / 1e6:.2f} M | "
              f"{r['bytes_sent'] / 2**20:.3f} | "
              + " | ".join(f"{r['stages_ms'].get(s, 0):.0f}" for s in stages) + " |")
    write_json(a.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
