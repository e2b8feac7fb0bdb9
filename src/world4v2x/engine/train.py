"""Training: clips of L frames, truncated back-propagation through each clip, reads top to bottom.

Multi-GPU / multi-node: launch the same command with ``torchrun``; each process takes its share
of every global batch and DistributedDataParallel (NCCL on GPUs, gloo on CPUs) averages the
gradients. One DDP forward per step: the whole clip runs inside ``ClipObjective.forward``.
"""

from __future__ import annotations

import logging
import math
import os
import time
from pathlib import Path

import torch
import torch.nn as nn

from ..config import Config, ConfigError, save_config
from ..data import ClipDataset, CoopDataset, DatasetError, LaneClipDataset, collate_clips, loader_iter
from ..models import build_model
from ..models.outputs import WorldState
from ..precision import describe as describe_precision
from ..precision import autocast, full_precision, use_bf16
from .checkpoint import CheckpointError, init_from_checkpoint, load_checkpoint, load_model_state, save_checkpoint
from .evaluate import results_dict, run_stream, wild_for, describe_model, write_json
from .inference import default_device, to_memory_format

log = logging.getLogger(__name__)


def get_lr(step: int, total: int, cfg: Config) -> float:
    """Linear warm-up, then the configured decay (cosine to 5 %, step x0.1 at 2/3, or constant)."""
    t = cfg.train
    if t.warmup_steps > 0 and step < t.warmup_steps:
        return t.lr * (step + 1) / t.warmup_steps
    if t.lr_schedule == "constant" or total <= t.warmup_steps:
        return t.lr
    frac = (step - t.warmup_steps) / max(1, total - t.warmup_steps)
    if t.lr_schedule == "step":
        return t.lr * (0.1 if frac >= 2 / 3 else 1.0)
    return t.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))


def burn_in_frames(cfg: Config, model: nn.Module) -> int:
    """``train.burn_in_frames`` for a model with a memory; 0 for one without (nothing to carry):
    its clips are then loaded without them."""
    return cfg.train.burn_in_frames if getattr(model, "stateful", False) else 0


def carries_memory(cfg: Config, model: nn.Module) -> bool:
    """``train.carry_memory`` for a model with a memory (streaming training); False without one."""
    return bool(cfg.train.carry_memory) and getattr(model, "stateful", False)


class ClipObjective(nn.Module):
    """Runs the model over a clip (memory carried frame to frame) and returns the mean loss.

    Streaming training (``carries_memory``): the clip starts from ``state_in`` (the memory its
    lane's last clip ended with; None: empty) and leaves its own last memory, detached, in
    ``state_out`` for the lane's next clip."""

    def __init__(self, model: nn.Module, cfg: Config):
        super().__init__()
        self.model = model
        self.cfg = cfg
        self.state_in: WorldState | None = None
        self.state_out: WorldState | None = None

    def forward(self, steps: list) -> dict:
        cfg = self.cfg
        dev = steps[0].pillars.device
        # one autocast region over the clip: bf16 weight casts are made once per clip, not per frame
        with autocast(use_bf16(cfg.compute.precision, dev), dev):
            return self._clip(steps, lambda: full_precision(dev))

    def _clip(self, steps: list, fp32) -> dict:
        net = self.model
        state = None
        burn = burn_in_frames(self.cfg, net)
        if burn:
            if len(steps) != burn + self.cfg.data.clip_length:
                raise ValueError(f"a clip of {len(steps)} frames: train.burn_in_frames={burn} needs {burn} burn-in frames "
                                 f"before the data.clip_length={self.cfg.data.clip_length} (ClipDataset(..., burn_in="
                                 f"burn_in_frames(cfg, model)) loads them)")
            warm, steps = steps[:burn], steps[burn:]
            # the memory the deployed model would carry into the clip: eval mode (running
            # BatchNorm statistics, the full noise-free reverse chain), no gradient
            was_training = net.training
            net.eval()
            try:
                with torch.no_grad():
                    for batch in warm:
                        state = net(batch, state).state
            finally:
                if was_training:
                    train_mode(net, self.cfg)
            state = state.detach()
        elif carries_memory(self.cfg, net):
            state = self.state_in
        return self._clip_from(steps, state, fp32)

    def _clip_from(self, steps: list, state, fp32=None) -> dict:
        """The clip's mean loss from ``state`` (None: an empty memory)."""
        net = self.model
        fp32 = fp32 or (lambda: full_precision(steps[0].pillars.device))
        terms = {}
        for batch in steps:
            out = net(batch, state)
            state = out.state
            with fp32():  # the loss in fp32; the model owns it (its head assigns the targets)
                loss = net.get_loss(out, batch)
            for k, v in loss.items():
                terms[k] = terms.get(k, 0.0) + v / len(steps)
        self.state_out = state.detach() if state is not None and carries_memory(self.cfg, net) else None
        return terms


def freeze(model: nn.Module, cfg: Config) -> None:
    """``train.trainable``: every parameter outside the named modules stops requiring a gradient.
    Raises ConfigError naming a module the model does not have."""
    names = cfg.train.trainable
    if not names:
        return
    children = dict(model.named_children())
    for n in names:
        if n not in children or not any(True for _ in children[n].parameters()):
            have = sorted(k for k, c in children.items() if any(True for _ in c.parameters()))
            raise ConfigError(f"train.trainable: the model has no module '{n}' with parameters; its modules: {', '.join(have)}")
    for n, c in children.items():
        c.requires_grad_(n in names)


def train_mode(model: nn.Module, cfg: Config) -> nn.Module:
    """``model.train()``, but with ``train.trainable`` only the named modules: the frozen rest
    runs as at inference (running BatchNorm statistics, the noise-free reverse chain)."""
    if not cfg.train.trainable:
        return model.train()
    model.eval()
    for n in cfg.train.trainable:
        getattr(model, n).train()
    return model


def make_optimizer(model: nn.Module, cfg: Config) -> torch.optim.Optimizer:
    """Adam over every parameter that trains (``train.trainable``), with ``train.lr`` and
    ``train.weight_decay``. The fused implementation (one kernel over all parameters, on CPUs and
    GPUs) where every parameter is a float tensor on one CPU or CUDA device; the per-parameter
    loop otherwise."""
    params = [p for p in model.parameters() if p.requires_grad]
    devs = {p.device.type for p in params}
    fused = len(devs) == 1 and devs <= {"cpu", "cuda"} and all(p.is_floating_point() for p in params)
    return torch.optim.Adam(params, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay, fused=fused or None)


def train_step(runner: nn.Module, opt: torch.optim.Optimizer, steps: list, model: nn.Module, cfg: Config) -> dict:
    """One optimiser step on one batch of clips: the clip loss, backward, gradient clipping
    (``train.grad_clip``), Adam. Returns the loss terms. The trainer and the training benchmark
    both run this, so the benchmark times the trainer's own step."""
    terms = runner(steps)
    opt.zero_grad(set_to_none=True)
    terms["total"].backward()
    if cfg.train.grad_clip > 0:
        nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
    opt.step()
    return terms


def _dist_setup():
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, None
    import torch.distributed as dist

    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend)
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device("cuda", local) if backend == "nccl" else None
    if dev is not None:
        torch.cuda.set_device(dev)
    return dist.get_rank(), world, dev


def _batches(n_items: int, batch: int, seed: int, epoch: int) -> list[list[int]]:
    g = torch.Generator().manual_seed(seed * 1000 + epoch)
    perm = torch.randperm(n_items, generator=g).tolist()
    return [perm[i : i + batch] for i in range(0, n_items - batch + 1, batch)] or [perm]


def train(cfg: Config, out_dir, resume: str | None = None, progress: bool = True, max_steps: int | None = None,
          max_minutes: float | None = None, device: torch.device | None = None, validate: bool = True) -> dict:
    """Trains ``cfg`` into ``out_dir`` (latest.pt, best.pt, config.yaml, TensorBoard events).

    ``resume``: a run folder or checkpoint to continue exactly where it stopped. ``max_steps``
    stops early at that global step (the schedule still spans the configured length), so a run
    can be split into pieces that add up to the uninterrupted run.
    """
    from tqdm import tqdm

    rank, world, ddp_dev = _dist_setup()
    device = ddp_dev or device or default_device()
    out = Path(out_dir)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out / "config.yaml")
    torch.manual_seed(cfg.train.seed)

    model = build_model(cfg).to(device)
    if cfg.train.init_from and not resume:
        loaded, fresh = init_from_checkpoint(model, cfg.train.init_from)
        log.info("warm start from %s: %d weights loaded, %d initialised (%s)", cfg.train.init_from, len(loaded),
                 len(fresh), ", ".join(sorted({k.split(".")[0] for k in fresh})) or "none")
    freeze(model, cfg)
    to_memory_format(model, cfg, device)
    log.info("precision %s on %s", describe_precision(cfg.compute.precision, device), device)
    objective = ClipObjective(model, cfg)
    opt = make_optimizer(model, cfg)
    step, best = 0, None
    if resume:
        ck = load_checkpoint(resume, map_location=device, prefer="latest")
        if ck.get("optimizer") is None:
            raise CheckpointError(f"{ck['path']}: holds no optimiser state (an exported / shipped checkpoint) and "
                                  "cannot be resumed; to fine-tune from it, start a new run with "
                                  f"train.init_from={ck['path']}")
        load_model_state(model, ck)
        opt.load_state_dict(ck["optimizer"])
        step, best = ck["step"], ck["best"]
        torch.set_rng_state(ck["rng_torch"].cpu())
        carried = (ck.get("extra") or {}).get("carried_memory")
        objective.state_in = WorldState.from_dict(carried, device) if carried is not None else None
        log.info("resumed %s at step %d", ck["path"], step)
    runner = objective
    if world > 1:
        runner = nn.parallel.DistributedDataParallel(objective, device_ids=[device.index] if device.type == "cuda" else None)

    base = CoopDataset(cfg.data, cfg.wild, "train")
    base.prime_for_workers(cfg.train.num_workers)  # every epoch's worker inherits the source hashes
    burn = burn_in_frames(cfg, model)
    stream = carries_memory(cfg, model)
    two = cfg.train.async_finetune_fraction > 0
    mem = bool(getattr(model, "stateful", False))
    sync_clips = ClipDataset(base, cfg, wild_for(cfg, "sync") if two else cfg.wild, burn_in=burn, memory=mem)
    async_clips = ClipDataset(base, cfg, wild_for(cfg, "async"), burn_in=burn, memory=mem) if two else None
    global_batch = cfg.train.batch_size * world
    # an epoch is the random clips' count in either order, so epochs mean the same steps
    per_epoch = max(1, len(sync_clips) // global_batch)
    total = cfg.train.max_steps or cfg.train.epochs * per_epoch
    async_from = int(round(total * (1 - cfg.train.async_finetune_fraction))) if async_clips else total + 1
    stop_at = min(total, max_steps) if max_steps else total
    if stream:  # one lane per clip of the global batch; this rank walks lanes rank, rank + world, ...
        sync_clips = LaneClipDataset(base, cfg, sync_clips.wild, global_batch, total)
        async_clips = LaneClipDataset(base, cfg, async_clips.wild, global_batch, total) if two else None

    writer = None
    if rank == 0:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"))
    t_start = time.time()
    bar = tqdm(total=stop_at, initial=step, desc=f"train {cfg.name}", disable=not progress or rank != 0)
    last_loss = float("nan")
    out_of_time = False
    while step < stop_at and not out_of_time:
        epoch = step // per_epoch
        use_async = step >= async_from
        clips = async_clips if use_async else sync_clips
        clips.set_epoch(epoch)
        # the rest of this epoch (or up to the switch to async), each rank taking its share
        end = min(per_epoch, stop_at - epoch * per_epoch, (async_from - epoch * per_epoch) if not use_async else per_epoch)
        if stream:  # step s takes every lane's clip s; the memory starts empty where the setting changes
            mine = [[(epoch * per_epoch + i) * global_batch + lane for lane in range(rank, global_batch, world)]
                    for i in range(step - epoch * per_epoch, end)]
            if step == async_from:
                objective.state_in = None
        else:
            order = _batches(len(clips), global_batch, cfg.train.seed, epoch)
            mine = [order[i % len(order)][rank::world] for i in range(step - epoch * per_epoch, end)]
        # its own generator: creating a loader must not draw from the global RNG (exact resume)
        loader = torch.utils.data.DataLoader(clips, batch_sampler=mine, collate_fn=collate_clips,
                                             num_workers=cfg.train.num_workers,
                                             generator=torch.Generator().manual_seed(cfg.train.seed * 1000 + epoch))
        with loader_iter(loader) as clip_iter:
            for steps in clip_iter:
                steps = [b.to(device) for b in steps]
                for g in opt.param_groups:
                    g["lr"] = get_lr(step, total, cfg)
                train_mode(model, cfg)
                terms = train_step(runner, opt, steps, model, cfg)
                objective.state_in = objective.state_out
                step += 1
                last_loss = float(terms["total"].detach())
                if rank == 0:
                    bar.update(1)
                    bar.set_postfix(loss=f"{last_loss:.3f}", lr=f"{opt.param_groups[0]['lr']:.1e}")
                    if step % cfg.train.log_every == 0 or step == stop_at:
                        for k, v in terms.items():
                            writer.add_scalar(f"loss/{k}", float(v.detach()), step)
                        writer.add_scalar("lr", opt.param_groups[0]["lr"], step)
                    if step % cfg.train.ckpt_every == 0 and step < stop_at:
                        save_checkpoint(out / "latest.pt", model=model, cfg=cfg, optimizer=opt, step=step, epoch=epoch, best=best,
                                        extra=_carried(objective))
                    if validate and cfg.train.eval_every and step % cfg.train.eval_every == 0 and step < stop_at:
                        best = _validate(model, cfg, out, writer, step, best, opt, epoch)
                if max_minutes and time.time() - t_start > 60 * max_minutes:
                    log.warning("time budget of %.1f min reached at step %d of %d", max_minutes, step, total)
                    out_of_time = True
                    break
    bar.close()
    info = {"steps": step, "total_steps": total, "minutes": (time.time() - t_start) / 60, "last_loss": last_loss}
    if rank == 0:
        save_checkpoint(out / "latest.pt", model=model, cfg=cfg, optimizer=opt, step=step, epoch=step // per_epoch, best=best,
                        extra={"train": info, **_carried(objective)})
        if validate:
            best = _validate(model, cfg, out, writer, step, best, opt, step // per_epoch)
        writer.close()
    if world > 1:
        import torch.distributed as dist

        dist.destroy_process_group()
    info["best_val"] = best
    return info


def _carried(objective: ClipObjective) -> dict:
    """What latest.pt keeps of streaming training: the lanes' memory (rank 0's), so a resumed run
    goes on from it."""
    return {"carried_memory": objective.state_in.to_dict()} if objective.state_in is not None else {}


def _validate(model, cfg, out: Path, writer, step, best, opt, epoch):
    """AP on the validation split (sync); best.pt keeps the best mean of AP@0.5 and AP@0.7 (global)."""
    try:
        run = run_stream(model, cfg, "validate", wild_for(cfg, "sync"), max_frames=cfg.train.val_max_frames, progress=False)
    except DatasetError as exc:
        log.warning("no validation: %s", exc)
        return best
    res = results_dict(run, cfg, wild_for(cfg, "sync"), "validate", describe_model(model, cfg, out))
    score = 0.5 * (res["ap"]["0.5"]["global"] + res["ap"]["0.7"]["global"])
    for thr, v in res["ap"].items():
        writer.add_scalar(f"val/ap{thr}_global", v["global"], step)
        writer.add_scalar(f"val/ap{thr}_local", v["local"], step)
    write_json(res, out / f"val_step{step}.json")
    if best is None or score > best:
        best = score
        save_checkpoint(out / "best.pt", model=model, cfg=cfg, optimizer=opt, step=step, epoch=epoch, best=best)
    train_mode(model, cfg)
    return best
