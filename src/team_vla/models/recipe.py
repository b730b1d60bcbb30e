"""The golden weight recipe every family's golden data was made with (``oft_golden``,
``openvla_golden``, ``pi0_golden``, ``smolvla_golden`` READMEs): every tensor from its name and shape.

Each unique parameter gets a fresh generator seeded with ``crc32(name)`` (``seed=0``; other
seeds append ``#seed=N`` to the name), then ``randn * 1/sqrt(fan_in)`` for matrices and
convolutions, ``0.02 * randn`` for biases and ``1 + 0.1 * randn`` for other vectors.
"""

from __future__ import annotations

import math
import zlib
from typing import Sequence

import torch
from torch import Tensor

__all__ = ["recipe_tensor"]


def recipe_tensor(name: str, shape: Sequence[int], seed: int = 0) -> Tensor:
    """One float32 tensor of the golden recipe (``seed=0`` is exactly the README's)."""
    key = name if seed == 0 else f"{name}#seed={seed}"
    g = torch.Generator().manual_seed(zlib.crc32(key.encode("utf-8")))
    shape = tuple(int(s) for s in shape)
    if len(shape) >= 2:
        fan_in = math.prod(shape[1:]) if len(shape) == 4 else shape[-1]
        return torch.randn(shape, generator=g) * (1.0 / math.sqrt(fan_in))
    if name.endswith(".bias"):
        return 0.02 * torch.randn(shape, generator=g)
    return 1.0 + 0.1 * torch.randn(shape, generator=g)
