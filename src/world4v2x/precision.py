"""Numerical precision of the network stages: ``fp32``, ``bf16`` or ``auto``.

``bf16`` runs the convolution / linear stages under ``torch.autocast`` (bfloat16); the layout is
``channels_last`` where it pays (``use_channels_last``); what is numerically sensitive stays fp32
and is computed outside the autocast region by the callers: the SOM normalisation, the BEV warps,
the DDIM arithmetic of eq. 8-9, the losses, box decoding, NMS and IoU. ``auto`` picks bf16 only
where the hardware runs it fast, detected at run time for the device the inputs live on:

- CPU: the ``amx_bf16`` or ``avx512_bf16`` instruction flags (Linux ``/proc/cpuinfo``); anything
  else (or no such file) -> fp32, since bf16 emulated on AVX2 is slower than fp32.
- CUDA: compute capability 8.0 or newer (Ampere, Hopper, ...) with bf16 support.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from pathlib import Path

import torch

log = logging.getLogger(__name__)

PRECISIONS = ("fp32", "bf16", "auto")


def cpu_info(cpuinfo: str = "/proc/cpuinfo") -> tuple[str | None, set]:
    """The first CPU's model name and instruction flags from ``cpuinfo`` (Linux); (None, empty)
    where there is no such file."""
    model, flags = None, set()
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return model, flags
    for line in text.splitlines():
        if line.startswith("model name") and model is None:
            model = line.split(":", 1)[1].strip()
        elif line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            break
    return model, flags


@functools.lru_cache(maxsize=1)
def cpu_has_fast_bf16() -> bool:
    """True when this CPU advertises AMX-BF16 or AVX512-BF16 (Linux); False otherwise."""
    return bool({"amx_bf16", "avx512_bf16"} & cpu_info()[1])


@functools.lru_cache(maxsize=8)
def _cuda_fast_bf16(index: int) -> bool:
    major, _ = torch.cuda.get_device_capability(index)
    return major >= 8 and torch.cuda.is_bf16_supported()


def use_bf16(precision: str, device: torch.device) -> bool:
    """Whether ``precision`` means bf16 on ``device`` (``auto`` resolved by the hardware)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "fp32":
        return False
    if device.type == "cuda":
        fast = _cuda_fast_bf16(device.index if device.index is not None else torch.cuda.current_device())
    elif device.type == "cpu":
        fast = cpu_has_fast_bf16()
    else:
        fast = False
    if precision == "bf16":
        if not fast and device.type in ("cpu", "cuda"):
            _warn_slow_bf16(device.type)
        return device.type in ("cpu", "cuda")
    return fast


_WARNED_SLOW: set = set()


def _warn_slow_bf16(kind: str) -> None:
    """Once per device kind: bf16 was asked for where the hardware has no fast bf16. On a CPU
    without AMX-BF16 / AVX512-BF16 (an AVX2 one) PyTorch's bf16 convolutions leave oneDNN for a
    slow reference path: a demo training step measured 9.6x slower than in fp32
    (12.8 against 1.3 s, `benchmarks/train_speed.py --config demo_coarse --precisions fp32 bf16`)."""
    if kind in _WARNED_SLOW:
        return
    _WARNED_SLOW.add(kind)
    what = ("this CPU has no amx_bf16 / avx512_bf16 instructions, so bf16 convolutions run on a slow "
            "reference path (a training step measured about 10x slower than in fp32)" if kind == "cpu"
            else "this GPU has no fast bf16 (compute capability below 8.0)")
    log.warning("compute.precision=bf16 on %s: %s; compute.precision=auto picks fp32 here", kind, what)


def use_channels_last(channels_last: bool, precision: str, device: torch.device) -> bool:
    """Whether the conv stages run channels-last (``compute.channels_last``): on a CPU in either
    precision (oneDNN's native layout: the BEV canvas, filled as (rows, H, W, C), goes in as it is,
    and the convolutions skip their layout reorders; measured 1.3x on top of bf16 on an AMX CPU,
    and 1.15x on the full-grid fp32 encoder of an AVX2 CPU), on a GPU only in bf16 (fp32 there
    is unmeasured)."""
    if not channels_last:
        return False
    return device.type == "cpu" or use_bf16(precision, device)


def describe(precision: str, device: torch.device) -> str:
    """``'bf16'`` or ``'fp32'``: what ``precision`` resolves to on ``device``."""
    return "bf16" if use_bf16(precision, device) else "fp32"


def autocast(enabled: bool, device: torch.device):
    """A bf16 autocast context for ``device`` (a no-op context when not ``enabled``)."""
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def full_precision(device: torch.device):
    """An fp32 region inside an autocast one (the cast cache of the outer region is kept)."""
    return torch.autocast(device_type=device.type, enabled=False)


def compute_dtype(t: torch.Tensor) -> torch.Tensor:
    """``t`` in the dtype the enclosing autocast region computes in (unchanged outside one).

    For a stage input that feeds several convolutions: autocast would cast it once per
    convolution (its cast cache keeps weights only), this casts it once."""
    dev = t.device.type
    if t.is_floating_point() and torch.is_autocast_enabled(dev):
        return t.to(torch.get_autocast_dtype(dev))
    return t
