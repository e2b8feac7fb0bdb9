"""Training throughput of a recipe, per precision: steps/s and frame-samples/s, JSON.

    python benchmarks/train_speed.py --config demo --data data/demo --json bench_out/train_speed.json
    python benchmarks/train_speed.py --config demo --precisions fp32 bf16 --steps 20 --device cuda
    python benchmarks/train_speed.py --baseline-src /tmp/old/src   # also time another checkout, fp32
    python benchmarks/train_speed.py --precisions bf16 --also 'no burn-in:train.burn_in_frames=0'
    python benchmarks/train_speed.py --config demo_coarse --baseline-src /tmp/old/src --baseline-config demo \
        --baseline-data /tmp/old_data --precisions bf16 --steps 12 --warmup 3 --repeats 3

``--profile FILE`` runs one variant (the first precision) under ``torch.profiler`` instead and
writes the operators' table (self CPU time, top 40) to FILE: where a step's time goes, with the
share of every convolution op (forward and backward), which no change outside the network's
FLOPs removes. With ``--baseline-src`` the baseline's checkout is profiled too (FILE's name +
``.baseline``), so the two steps' convolution and other time can be put side by side.

``--repeats`` runs every variant that many times, interleaved, and keeps each one's fastest run
(a shared CPU's speed drifts between runs; interleaving keeps the comparison fair).

Each precision runs in its own process on the real training clips of ``--data`` (the loader and
the trainer's own step, ``engine.train.train_step``: the clip forward, backward, gradient clipping
and the optimiser step, all counted; validation off). The first
``--warmup`` steps are not timed. A frame-sample is one agent-set at one time step: a step of
batch B clips of L frames trains on B x L of them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402


def child(config: str, data: str, precision: str, steps: int, warmup: int, threads: int, device: str,
          overrides: list[str], profile: str | None = None) -> dict:
    import torch

    torch.set_num_threads(threads)
    from world4v2x.config import load_config
    from world4v2x.data import ClipDataset, CoopDataset, collate_clips
    from world4v2x.engine.train import ClipObjective
    from world4v2x.models import build_model
    if True:
        try:
            from world4v2x.engine.train import to_memory_format
        except ImportError:
            to_memory_format = None

    dev = torch.device(device)
    try:
        from world4v2x.precision import describe
    except ImportError:  # a checkout from before the precision setting: fp32 only
        describe = None
    prec = [f"compute.precision={precision}"] if describe is not None else []
    cfg = load_config(config, [f"data.root={data}", *prec, *overrides])
    torch.manual_seed(0)
    model = build_model(cfg).to(dev)
    if describe is not None:
        model = to_memory_format(model, cfg, dev)
    obj = ClipObjective(model, cfg)
    try:  # the trainer's own optimiser and step
        from world4v2x.engine.train import make_optimizer, train_step
    except ImportError:  # a checkout from before them: its trainer's step, written out
        make_optimizer = None

        def train_step(runner, opt, steps, model, cfg):
            terms = runner(steps)
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            if cfg.train.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
            opt.step()
            return terms
    opt = (make_optimizer(model, cfg) if make_optimizer is not None
           else torch.optim.Adam(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay))
    base = CoopDataset(cfg.data, cfg.wild, "train")
    try:
        from world4v2x.engine.train import burn_in_frames
    except ImportError:  # a checkout from before the burn-in
        clips = ClipDataset(base, cfg, cfg.wild)
    else:
        clips = ClipDataset(base, cfg, cfg.wild, burn_in=burn_in_frames(cfg, model))
    b = cfg.train.batch_size
    order = [list(range(i, i + b)) for i in range(0, len(clips) - b + 1, b)][: steps + warmup]
    loader = torch.utils.data.DataLoader(clips, batch_sampler=order, collate_fn=collate_clips,
                                         num_workers=cfg.train.num_workers)
    times, t_load, t_prev = [], [], time.perf_counter()
    model.train()
    prof = None
    if profile:
        from torch.profiler import ProfilerActivity, profile as torch_profile

        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
        prof = torch_profile(activities=acts, record_shapes=False)
    for i, clip in enumerate(loader):
        if prof is not None and i == warmup:  # the timed steps only
            prof.start()
        t_got = time.perf_counter()
        clip = [x.to(dev) for x in clip]
        terms = train_step(obj, opt, clip, model, cfg)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        t_end = time.perf_counter()
        if i >= warmup:
            times.append(t_end - t_prev)
            t_load.append(t_got - t_prev)
        t_prev = t_end
    n = len(times)
    sec = sum(times) / max(n, 1)
    conv = None
    if prof is not None:
        prof.stop()
        ka = prof.key_averages()
        # every convolution op's own time, forward and backward (oneDNN, reference and transposed
        # paths alike): what no change outside the network's FLOPs can remove
        self_s = sum(e.self_cpu_time_total for e in ka) / 1e6 / max(n, 1)
        conv_s = sum(e.self_cpu_time_total for e in ka if _is_conv(e.key)) / 1e6 / max(n, 1)
        conv = {"conv_self_s_per_step": conv_s, "self_cpu_s_per_step": self_s}
        table = ka.table(sort_by="self_cpu_time_total", row_limit=40)
        Path(profile).parent.mkdir(parents=True, exist_ok=True)
        Path(profile).write_text(f"{config} {precision} {steps} steps (+{warmup} warm-up), {threads} threads; "
                                 f"{sec:.3f} s/step under the profiler, self CPU {self_s:.3f} s/step, of it convolutions "
                                 f"(forward + backward) {conv_s:.3f} s/step\n{table}\n")
    return {"precision": precision, "resolved": describe(precision, dev) if describe else "fp32", "device": str(dev), "steps_timed": n,
            "s_per_step": sec, "steps_per_s": 1.0 / sec, "frame_samples_per_s": b * cfg.data.clip_length / sec,
            "load_s_per_step": sum(t_load) / max(n, 1), "batch": b, "clip_length": cfg.data.clip_length,
            "threads": threads, "config": config, "overrides": overrides,
            "final_loss": float(terms["total"].detach()), **(conv or {})}


def _is_conv(op: str) -> bool:
    return any(k in op for k in ("convolution", "conv2d", "conv_transpose", "conv_depthwise")) and not op.startswith("autograd::")


def _run_child(a, config: str, data: str, precision: str, src: str | None, extra: list, label: str) -> dict:
    """One ``--child`` run in its own process (``src``: another checkout's src/ on PYTHONPATH), with
    the command line's steps, threads, device and overrides plus ``extra``; its result dict."""
    cmd = [sys.executable, __file__, "--child", "--config", config, "--data", data, "--precisions", precision,
           "--steps", str(a.steps), "--warmup", str(a.warmup), "--threads", str(a.threads), "--device", a.device,
           *a.overrides, *extra]
    env = dict(os.environ, **({"PYTHONPATH": str(Path(src).resolve())} if src else {}))
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode:
        sys.exit(f"{label}: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="demo")
    ap.add_argument("--data", default="data/demo")
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"])
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "2")))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", default=None)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--baseline-src", default=None, help="another checkout's src/ to time as well (in --baseline-precision), e.g. main before a change")
    ap.add_argument("--baseline-config", default=None,
                    help="the baseline's config (default --config): the same recipe under the name that checkout has, "
                         "e.g. its 'demo' for this checkout's 'demo_coarse'")
    ap.add_argument("--baseline-precision", default="fp32",
                    help="the baseline's precision (fp32: a checkout from before the precision setting runs fp32 anyway)")
    ap.add_argument("--baseline-data", default=None,
                    help="the dataset for the baseline (default --data): a copy prepared by the baseline's own code, "
                         "whose cache format may differ (so that neither side reads uncached sources)")
    ap.add_argument("--profile", default=None,
                    help="write a torch.profiler operator table of the first precision here, with the step's convolution "
                         "time (no timing table); with --baseline-src the baseline's table too, as PROFILE's name + .baseline")
    ap.add_argument("--also", action="append", default=[], metavar="LABEL:KEY=VALUE[,KEY=VALUE]",
                    help="one more variant of this checkout in the first precision, with these overrides on top "
                         "(repeatable), e.g. 'no burn-in:train.burn_in_frames=0'")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("overrides", nargs="*", help="key=value config overrides")
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(a.config, a.data, a.precisions[0], a.steps, a.warmup, a.threads, a.device, a.overrides, a.profile)))
        return
    if a.profile:  # this checkout, and the baseline's checkout into PROFILE's name + .baseline
        runs = [(a.profile, a.config, a.data, a.precisions[0], None)]
        if a.baseline_src:
            pb = Path(a.profile)
            runs.insert(0, (str(pb.with_name(pb.stem + ".baseline" + pb.suffix)), a.baseline_config or a.config,
                            a.baseline_data or a.data, a.baseline_precision, a.baseline_src))
        for path, config, data, prec, src in runs:
            r = _run_child(a, config, data, prec, src, ["--profile", path], f"profile of {src or 'this checkout'}")
            print(f"{src or 'this checkout'} ({config}, {r['resolved']}): {r['s_per_step']:.3f} s/step under the profiler, "
                  f"self CPU {r['self_cpu_s_per_step']:.3f} s/step, of it convolutions {r['conv_self_s_per_step']:.3f}; "
                  f"table in {path}")
        return
    variants = [(f"baseline {a.baseline_src}", a.baseline_precision, a.baseline_src)] if a.baseline_src else []
    variants += [(p, p, None) for p in a.precisions]
    extra = {}
    for spec in a.also:
        label, sep, over = spec.partition(":")
        if not sep or not over or any("=" not in kv for kv in over.split(",")):
            sys.exit(f"--also {spec!r}: expected LABEL:KEY=VALUE[,KEY=VALUE]")
        label = f"{a.precisions[0]} {label}"
        variants.append((label, a.precisions[0], None))
        extra[label] = over.split(",")
    data_of = {f"baseline {a.baseline_src}": a.baseline_data or a.data}
    config_of = {f"baseline {a.baseline_src}": a.baseline_config or a.config}
    best: dict = {}
    for _ in range(a.repeats):
        for label, prec, src in variants:
            r = _run_child(a, config_of.get(label, a.config), data_of.get(label, a.data), prec, src,
                           extra.get(label, []), label) | {"precision": label}
            if label not in best or r["s_per_step"] < best[label]["s_per_step"]:
                best[label] = r
    rows = [best[label] for label, _, _ in variants]
    base = rows[0]["s_per_step"]
    print(f"| precision | resolved | s/step | steps/s | frame-samples/s | load s/step | speed-up vs {rows[0]['precision']} |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['precision']} | {r['resolved']} | {r['s_per_step']:.3f} | {r['steps_per_s']:.2f} | "
              f"{r['frame_samples_per_s']:.2f} | {r['load_s_per_step']:.3f} | {base / r['s_per_step']:.2f}x |")
    write_json(a.json, {"rows": rows})


if __name__ == "__main__":
    main()
