"""Which model a benchmark can afford on this machine: native bfloat16 or the labelled fallback.

A CPU with native bfloat16 matmuls (x86 AMX-BF16 / AVX512-BF16, Arm BF16) runs the 7B
OpenVLA-OFT in bfloat16 in seconds a forward; without them a bf16 7B layer takes seconds
and the float32 7B (~30 GB) does not fit a 24 GB machine. There the benchmarks run a
labelled fallback instead of hours: the real width (every matmul the 7B shape), fewer
decoder layers, float32. Detection reads ``/proc/cpuinfo`` and is injectable for tests.
"""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from pathlib import Path

#: CPU flags that mean bfloat16 matmuls run in hardware
BF16_FLAGS = ("amx_bf16", "avx512_bf16", "bf16")
#: decoder layers of the float32 fallback (full width, so each layer costs what a 7B layer does)
FALLBACK_LAYERS = 4
#: memory a float32 7B OpenVLA-OFT needs (weights ~30 GB plus activations)
FLOAT32_7B_BYTES = 34 * 2**30


def cpu_flags(cpuinfo: str | None = None) -> set[str]:
    """The flags of the first CPU in ``cpuinfo`` (default: ``/proc/cpuinfo``; empty if unreadable)."""
    if cpuinfo is None:
        path = Path("/proc/cpuinfo")
        cpuinfo = path.read_text(errors="replace") if path.is_file() else ""
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):  # x86 / Arm
            return set(value.split())
    return set()


def has_native_bf16(cpuinfo: str | None = None) -> bool:
    """True if the CPU has bfloat16 matmul instructions (AMX-BF16, AVX512-BF16, Arm BF16)."""
    return bool(cpu_flags(cpuinfo) & set(BF16_FLAGS))


def total_memory_bytes() -> int:
    """Physical memory of this machine (0 if unknown)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 0


@dataclass(frozen=True)
class ModelPlan:
    """What a benchmark builds: ``config`` (full / tiny), dtype, depth, and why."""

    config: str
    dtype: str
    layers: int | None  # None: the config's own depth
    device: str
    fallback: bool
    reason: str

    @property
    def label(self) -> str:
        depth = f"{self.layers} layers, truncated" if self.layers is not None else "all layers"
        tag = (" [TRUNCATED]" if self.reason.startswith("truncated on request") else " [FALLBACK]") if self.fallback else ""
        return f"{self.config} ({depth}), {self.dtype}, {self.device}{tag}"


def plan_model(
    config: str,
    device: str,
    dtype: str | None = None,
    *,
    native_bf16: bool | None = None,
    memory_bytes: int | None = None,
    fallback_layers: int = FALLBACK_LAYERS,
    truncate_layers: int | None = None,
) -> ModelPlan:
    """Choose the benchmark model: the one asked for, or the labelled fallback on a CPU that
    cannot run it (no native bf16, or not enough memory for float32 7B).

    ``truncate_layers`` asks for the 7B width with that many decoder layers in the chosen
    dtype (to save time), labelled as truncated like the fallback."""
    if config not in ("full", "tiny"):
        raise ValueError(f"config must be 'full' or 'tiny', got {config!r}")
    if dtype is not None and dtype not in ("bfloat16", "float32", "float16"):
        raise ValueError(f"dtype must be bfloat16, float32 or float16, got {dtype!r}")
    if fallback_layers < 1:
        raise ValueError(f"fallback_layers must be >= 1, got {fallback_layers}")
    on_cpu = device == "cpu"
    if truncate_layers is not None:
        if config != "full" or truncate_layers < 1:
            raise ValueError(f"truncate_layers applies to config 'full' with >= 1 layers, got {truncate_layers!r}")
        base = plan_model(config, device, dtype, native_bf16=native_bf16, memory_bytes=memory_bytes,
                          fallback_layers=fallback_layers)
        layers = min(truncate_layers, base.layers or truncate_layers)
        return ModelPlan("full", base.dtype, layers, device, True,
                         f"truncated on request to {layers} of 32 decoder layers at full width (time); {base.reason}")
    if config == "tiny" or not on_cpu:
        default = "float32" if config == "tiny" else "bfloat16"
        return ModelPlan(config, dtype or default, None, device, False, "as asked")
    dtype = dtype or "bfloat16"
    native = has_native_bf16() if native_bf16 is None else native_bf16
    memory = total_memory_bytes() if memory_bytes is None else memory_bytes
    if dtype == "bfloat16" and native:
        return ModelPlan("full", "bfloat16", None, device, False, f"native bfloat16 on this CPU ({platform.machine()})")
    if dtype == "float32" and memory >= FLOAT32_7B_BYTES:
        return ModelPlan("full", "float32", None, device, False, "float32 7B fits this machine's memory")
    why = (
        f"this CPU has no native bfloat16 ({', '.join(BF16_FLAGS)} absent): a 7B bf16 layer takes seconds"
        if dtype != "float32"
        else f"the float32 7B needs ~{FLOAT32_7B_BYTES / 2**30:.0f} GB, this machine has {memory / 2**30:.0f} GB"
    )
    return ModelPlan(
        "full", "float32", fallback_layers, device, True,
        f"{why}; fallback: {fallback_layers} decoder layers at full width in float32",
    )
