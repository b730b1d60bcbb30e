"""Input validation shared by the operators: every error names the argument, its value and
the allowed range, so a wrong call fails loudly instead of returning a wrong mask."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def check_tensor(name: str, x: object, ndim: int, what: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor of shape {what}, got {type(x).__name__}")
    if x.dim() != ndim:
        raise ValueError(f"{name} must have shape {what} ({ndim} dims), got shape {tuple(x.shape)}")
    return x


def check_float(name: str, x: Tensor) -> None:
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")


def check_finite(name: str, x: Tensor) -> None:
    if x.numel() and not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name} contains {bad} NaN/inf values; embeddings must be finite")


def check_bool(name: str, x: Tensor) -> None:
    if x.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool tensor, got dtype {x.dtype}")


def check_kernel_size(kernel_size: object) -> int:
    if isinstance(kernel_size, bool) or not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be an odd integer >= 1 (1, 3, 5, ...), got {kernel_size!r}")
    return kernel_size


def check_tau(tau: object) -> float:
    if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not math.isfinite(tau) or tau < 0:
        raise ValueError(f"tau must be a finite number >= 0, got {tau!r}")
    return float(tau)


def check_ratio(name: str, ratio: object) -> float:
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not (0.0 <= ratio <= 1.0):
        raise ValueError(f"{name} must be a number in [0, 1], got {ratio!r}")
    return float(ratio)


def grid_side(name: str, num_patches: int) -> int:
    """Side of a square patch grid with ``num_patches`` cells, or a ValueError."""
    side = math.isqrt(num_patches)
    if num_patches < 1 or side * side != num_patches:
        raise ValueError(
            f"{name} must hold a square grid of patches (p*p = 1, 4, 9, ..., 256, ...), got {num_patches}"
        )
    return side
