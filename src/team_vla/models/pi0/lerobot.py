"""LeRobot's pi0 / pi0.5 processor maths, as pure functions (``pi0_golden/lerobot/README.md``).

Read from LeRobot 0.4.4 / 0.6.1 (``processor/normalize_processor.py``, ``policies/pi0/
modeling_pi0.py``, ``policies/pi05/processor_pi05.py``, ``processor/relative_action_processor.py``),
written here without LeRobot at run time. Everything is float32, as LeRobot's tensors are.

* Frames: ``uint8 / 255`` CHW, flipped in H and W (``LiberoProcessorStep``), then
  ``resize_with_pad_torch``: ``F.interpolate`` bilinear, ``align_corners=False``, **no
  antialias**, centred padding (0.4.4 pads the [0, 1] image with -1.0, 0.6.1 with 0.0), then
  ``* 2 - 1``.
* Normalisation (eps 1e-8): MEAN_STD ``(x - mean) / (std + eps)``, un-normalised
  ``x * std + mean`` (no eps); QUANTILES ``2 (x - q01) / d - 1`` and ``(x + 1) d / 2 + q01``
  with ``d = q99 - q01`` replaced by eps only where it is 0.
* pi0.5's state bins: ``digitize(state, linspace(-1, 1, 257)[:-1]) - 1``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as F

__all__ = ["frame_to_model_image", "normalize", "unnormalize", "state_bins"]


def frame_to_model_image(frame: np.ndarray, size: int, pad_value: float = 0.0, rotate: bool = True) -> torch.Tensor:
    """One env frame (uint8 H x W x 3) -> the (3, size, size) float32 image in [-1, 1] LeRobot's model sees."""
    a = np.asarray(frame)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"a camera frame must be uint8 H x W x 3, got {a.dtype} {a.shape}")
    img = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).to(torch.float32) / 255
    if rotate:
        img = torch.flip(img, dims=[1, 2])
    h, w = img.shape[1:]
    if (h, w) != (size, size):
        ratio = max(w / size, h / size)
        rh, rw = int(h / ratio), int(w / ratio)
        img = F.interpolate(img[None], size=(rh, rw), mode="bilinear", align_corners=False)[0].clamp(-1.0, 1.0)
        top, left = (size - rh) // 2, (size - rw) // 2
        img = F.pad(img, (left, size - rw - left, top, size - rh - top), value=pad_value)
    return img * 2.0 - 1.0


def _f32(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=np.float32)


def _span(hi: np.ndarray, lo: np.ndarray, eps: float) -> np.ndarray:
    d = _f32(hi) - _f32(lo)
    return np.where(d == 0, np.float32(eps), d).astype(np.float32)


def normalize(x: np.ndarray, stats: dict[str, np.ndarray], mode: str, eps: float, dims: int) -> np.ndarray:
    """LeRobot's NormalizerProcessorStep on the first ``dims`` values (float32)."""
    x = _f32(x)
    if mode == "zscore":
        return (x - _f32(stats["mean"][:dims])) / (_f32(stats["std"][:dims]) + np.float32(eps))
    q01 = _f32(stats["q01"][:dims])
    return np.float32(2.0) * (x - q01) / _span(stats["q99"][:dims], q01, eps) - np.float32(1.0)


def unnormalize(x: np.ndarray, stats: dict[str, np.ndarray], mode: str, eps: float, dims: int) -> np.ndarray:
    """LeRobot's UnnormalizerProcessorStep on the first ``dims`` values (float32)."""
    x = _f32(x)[..., :dims]
    if mode == "zscore":
        return x * _f32(stats["std"][:dims]) + _f32(stats["mean"][:dims])
    q01 = _f32(stats["q01"][:dims])
    return (x + np.float32(1.0)) * _span(stats["q99"][:dims], q01, eps) / np.float32(2.0) + q01


def state_bins(norm_state: np.ndarray) -> np.ndarray:
    """pi0.5's discretised state: 256 bins over [-1, 1] (openpi ``PaligemmaTokenizer``, LeRobot's prompt step)."""
    return np.digitize(np.asarray(norm_state), bins=np.linspace(-1, 1, 256 + 1)[:-1]) - 1
