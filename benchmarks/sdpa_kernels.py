"""Which scaled-dot-product-attention kernels a call ran, read off the profiler.

PyTorch picks SDPA's kernel per call from the inputs (dtype, head size, a mask or not, the
device): on a GPU the flash kernel takes no arbitrary mask, so a layer run with a bool mask
(the compiled layer runs always pass one) goes to the memory-efficient kernel (or cuDNN's)
where eager batch 1 without padding uses flash. A speed-up between two rows is only read
right when their kernels are known: each timed row of the GPU window names them.

The profiler's op names say it on every device (``aten::_scaled_dot_product_flash_attention``,
``..._efficient_attention``, ``..._cudnn_attention``, ``..._attention_math``,
``..._flash_attention_for_cpu``); a CUDA-graph replay records no ops, so its GPU kernels'
names are read too (``flash_fwd``, ``fmha_cutlass`` / ``efficient``, ``cudnn``).
"""

from __future__ import annotations

from typing import Any, Callable

import torch

#: (label, substrings of a lower-cased op or kernel name), first match wins per name
PATTERNS = (
    ("cpu-flash", ("_scaled_dot_product_flash_attention_for_cpu",)),
    ("flash", ("_scaled_dot_product_flash_attention", "flash_fwd", "pytorch_flash::")),
    ("memory-efficient", ("_scaled_dot_product_efficient_attention", "fmha_cutlass", "efficient_attention",
                          "mem_efficient")),
    ("cudnn", ("_scaled_dot_product_cudnn_attention", "cudnn_sdpa", "cudnn::fmha")),
    ("math", ("_scaled_dot_product_attention_math",)),
)


def classify(names: Any) -> list[str]:
    """The SDPA kernel labels among op/kernel ``names`` (sorted; empty: no SDPA call)."""
    found = set()
    for name in names:
        low = str(name).lower()
        for label, keys in PATTERNS:
            if any(k in low for k in keys):
                found.add(label)
                break
    return sorted(found)


def sdpa_kernels(fn: Callable[[], Any]) -> list[str]:
    """Run ``fn()`` once under the profiler (CPU ops, and CUDA kernels where CUDA is up) and
    name the SDPA kernels it ran; ``["unknown: ..."]`` if the profiler cannot run here."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU]
    if torch.cuda.is_available():
        activities.append(ProfilerActivity.CUDA)
    try:
        with profile(activities=activities) as prof:
            fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
    except Exception as e:  # the profiler is a report here, never a reason to lose the row
        return [f"unknown: {type(e).__name__}: {e}"[:200]]
    return classify(e.name for e in prof.events()) or ["none (explicit softmax only)"]
