"""The GPU path in one short run: inference speed and memory, a training step, DDP over NCCL.

    python benchmarks/gpu_check.py --json bench_out/gpu_check.json            # on a CUDA machine
    python benchmarks/gpu_check.py --device cpu --quick                        # the same path on a CPU (self-check)

Prints one table and writes JSON:
1. ``model_speed`` on the full OPV2V grid (704 x 200, 5 agents x 16k pillars) for World4V2X,
   Model 3, single and every comparison method of Table 1 (``--quick``: World4V2X and single on
   the demo preset), fp32 and bf16:
   frames/s, whole-scene and ego-side ms, peak GPU memory, bytes sent;
2. ``train_speed`` of the demo recipe (World4V2X, Model 3) on freshly simulated demo training
   data, fp32 and bf16: steps/s;
3. DDP: ``torchrun --nproc_per_node 1`` trains the tiny config for 2 steps (NCCL on CUDA, gloo on
   a CPU) and must exit 0.
Every part runs in its own process; a failing part is reported in the table, the rest still runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import write_json  # noqa: E402


def run(cmd, env=None, timeout=900):
    t = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, **(env or {})), timeout=timeout)
    return r, time.time() - t


def model_rows(ms: dict, preset: str) -> list[tuple]:
    """Table rows from ``model_speed.py``'s JSON: one per variant and precision (its ``machine``
    entry describes the run, not a variant)."""
    rows = []
    for k, v in ms.items():
        if k == "machine":
            continue
        rows.append((f"infer {preset} {k}", f"{1000.0 / v['total_ms']:.1f} frames/s", f"{v['total_ms']:.1f} ms scene, "
                     f"{v['ego_side_ms']:.1f} ms ego-side", f"{v.get('peak_gpu_mb', v['peak_rss_mb']):.0f} MB "
                     f"{'GPU' if 'peak_gpu_mb' in v else 'RSS'}"))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--quick", action="store_true", help="demo preset and few steps (a self-check, not figures)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    py = sys.executable
    rows, out = [], {}
    import torch

    out["torch"] = torch.__version__
    out["cuda"] = torch.cuda.is_available()
    out["gpu"] = torch.cuda.get_device_name() if torch.cuda.is_available() else None
    if a.device == "cuda" and not torch.cuda.is_available():
        print("no CUDA device visible to PyTorch: run with --device cpu for the self-check", file=sys.stderr)
        return 2
    preset = "demo" if a.quick else "opv2v"
    r, sec = run([py, str(HERE / "model_speed.py"), "--preset", preset, "--device", a.device, "--reps", "1" if a.quick else "10",
                  "--variants", "world4v2x,single" + ("" if a.quick else
                                                                 ",framewise,maxfuse,late,early,attfuse,v2xvit,where2comm,"
                                                                 "select2col,ermvp,cost,confidence_v2x"),
                  "--precisions", "fp32,bf16", "--json",
                  str(Path(tempfile.gettempdir()) / "w4v_gpu_model.json")])
    if r.returncode == 0:
        ms = json.loads((Path(tempfile.gettempdir()) / "w4v_gpu_model.json").read_text())
        out["model_speed"] = ms
        rows += model_rows(ms, preset)
    else:
        rows.append(("model_speed", "FAILED", r.stderr.strip().splitlines()[-1] if r.stderr else "", ""))

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "demo"
        r, sec = run([py, "-m", "world4v2x.cli", "-q", "simulate", "--out", str(data), "--preset", "tiny" if a.quick else "demo",
                      "--splits", "train", "--workers", str(min(8, os.cpu_count() or 1))])
        if r.returncode == 0:
            run([py, "-m", "world4v2x.cli", "-q", "prepare", str(data)])
            for cfg in (("tiny",) if a.quick else ("demo", "demo_framewise")):
                js = Path(tmp) / f"train_{cfg}.json"
                r, sec = run([py, str(HERE / "train_speed.py"), "--config", cfg, "--data", str(data),
                              "--device", a.device, "--steps", "3" if a.quick else "20", "--warmup", "1" if a.quick else "3",
                              "--repeats", "1", "--precisions", "fp32", "bf16", "--json", str(js)])
                if r.returncode == 0:
                    for row in json.loads(js.read_text())["rows"]:
                        out.setdefault("train_speed", {})[f"{cfg} {row['precision']}"] = row
                        rows.append((f"train {cfg} ({row['precision']})", f"{row['steps_per_s']:.2f} steps/s",
                                     f"{row['frame_samples_per_s']:.1f} frame-samples/s", ""))
                else:
                    rows.append((f"train {cfg}", "FAILED", (r.stderr.strip().splitlines() or [""])[-1], ""))
            if not a.quick:  # the DDP check always trains the tiny config
                run([py, "-m", "world4v2x.cli", "-q", "simulate", "--out", str(Path(tmp) / "tiny"), "--preset", "tiny"])
            tiny = data if a.quick else Path(tmp) / "tiny"
            r, sec = run([py, "-m", "torch.distributed.run", "--nproc_per_node", "1", "-m", "world4v2x.cli", "-q", "train",
                          "tiny", f"data.root={tiny}", "train.max_steps=2", "train.eval_every=0", "--out", str(Path(tmp) / "ddp")])
            backend = "nccl" if a.device == "cuda" else "gloo"
            ok = r.returncode == 0 and (Path(tmp) / "ddp" / "latest.pt").is_file()
            out["ddp"] = {"backend": backend, "ok": ok, "seconds": sec, "stderr_tail": r.stderr[-1500:]}
            rows.append((f"DDP torchrun 1 process ({backend})", "ok" if ok else "FAILED", f"{sec:.0f} s", ""))
        else:
            rows.append(("simulate demo data", "FAILED", (r.stderr.strip().splitlines() or [""])[-1], ""))

    print(f"torch {out['torch']}, device {a.device}" + (f" ({out['gpu']})" if out["gpu"] else ""))
    print("| check | result | detail | memory |")
    print("|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    write_json(a.json, out)
    return 0 if all(r[1] != "FAILED" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
