"""Shared by the benchmark scripts."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

# the instruction sets that decide which kernels PyTorch's CPU convolutions take
_CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def machine_info(cpuinfo: str = "/proc/cpuinfo") -> dict:
    """What the figures were measured on: the CPU model and its relevant flags, the cores, the
    PyTorch build, what ``compute.precision=auto`` resolves to on the CPU, and the GPU if any. A
    figure is only comparable with one measured on the same kind of machine (an AVX2 CPU runs
    the same model in fp32 at a fraction of an AMX CPU's bf16 speed)."""
    import torch

    from world4v2x.precision import cpu_info, describe

    model, flags = cpu_info(cpuinfo)
    info = {"cpu": model or platform.processor() or platform.machine() or "unknown",
            "cpu_flags": [f for f in _CPU_FLAGS if f in flags], "logical_cpus": os.cpu_count(),
            "torch": torch.__version__, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cpu_auto_precision": describe("auto", torch.device("cpu")), "torch_threads": torch.get_num_threads()}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def machine_line(info: dict | None = None) -> str:
    """One line saying what ``machine_info`` found, printed under a benchmark's table."""
    m = info or machine_info()
    flags = ", ".join(m["cpu_flags"]) or "none of " + "/".join(_CPU_FLAGS)
    gpu = f", GPU {m['gpu']}" if "gpu" in m else ""
    return (f"machine: {m['cpu']}, {m['logical_cpus']} logical CPUs ({flags}), auto precision -> "
            f"{m['cpu_auto_precision']}, torch {m['torch']}{gpu}")


def write_json(path, obj) -> None:
    """Writes a benchmark's results (creating the folder) with ``machine_info()`` under
    ``machine`` when ``obj`` is a dict; prints the machine line either way (no file when ``path``
    is None)."""
    info = machine_info()
    print(machine_line(info))
    if path:
        if isinstance(obj, dict) and "machine" not in obj:
            obj = {"machine": info, **obj}
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(obj, indent=2))
        print(f"wrote {path}")
