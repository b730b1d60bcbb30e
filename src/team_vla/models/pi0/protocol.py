"""openpi's LIBERO protocol for pi0 / pi0.5 (``pi0-libero.md`` section 1), as pure functions.

* Images: the env's agent and wrist frames rotated 180 degrees, ``resize_with_pad`` to 224
  (PIL bilinear on uint8; 256 x 256 gives exactly 224 x 224), **no JPEG, no centre crop**; the
  third camera slot is zeros (-1.0 after ``/255*2-1``) with mask False.
* State: ``eef_pos(3) | axis-angle(3) | gripper_qpos(2)`` normalised (pi0: z-score, pi0.5:
  quantile), zero-padded to 32.
* Actions: un-normalised (pi0: ``x * (std + 1e-6) + mean``; pi0.5: first 7 dims,
  ``(x + 1) / 2 * (q99 - q01 + 1e-6) + q01``), then pi0_libero only
  (``extra_delta_transform``): ``actions[:, :6] += state[:6]``; keep ``[..., :7]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Mapping

import numpy as np
from PIL import Image

__all__ = ["NormStats", "resize_with_pad", "libero_frame", "STATE_DIM", "ACTION_DIM"]

STATE_DIM = 8
ACTION_DIM = 7
NormMode = Literal["zscore", "quantile"]


def resize_with_pad(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """openpi_client's ``resize_with_pad`` for one uint8 H x W x 3 image: keep the aspect ratio
    with PIL bilinear, then pad with zeros, centred; an image of the target size is returned as is."""
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    ratio = max(w / width, h / height)
    rw, rh = int(w / ratio), int(h / ratio)
    resized = np.asarray(Image.fromarray(image).resize((rw, rh), resample=Image.BILINEAR))
    out = np.zeros((height, width, image.shape[2]), dtype=image.dtype)
    top, left = (height - rh) // 2, (width - rw) // 2
    out[top : top + rh, left : left + rw] = resized
    return out


def libero_frame(frame: np.ndarray, size: int, rotate: bool = True) -> np.ndarray:
    """One env frame -> the uint8 ``size x size x 3`` image the policy gets."""
    a = np.asarray(frame)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"a camera frame must be uint8 H x W x 3, got {a.dtype} {a.shape}")
    if rotate:
        a = a[::-1, ::-1]
    return resize_with_pad(np.ascontiguousarray(a), size, size)


def _vec(stats: Mapping[str, Any], key: str, what: str, dim: int) -> np.ndarray:
    if key not in stats:
        raise ValueError(f"norm stats for {what!r} have no {key!r} (keys: {sorted(stats)})")
    v = np.asarray(stats[key], dtype=np.float64).reshape(-1)
    if v.shape[0] < dim or not np.isfinite(v).all():
        raise ValueError(f"norm stats {what}.{key} must hold >= {dim} finite numbers, got {v.shape[0]}")
    return v


@dataclass(frozen=True)
class NormStats:
    """State and action statistics with the normalisation the checkpoint was trained with."""

    state: dict[str, np.ndarray]
    actions: dict[str, np.ndarray]
    mode: NormMode
    eps: float = 1e-6
    formula: Literal["openpi", "lerobot"] = "openpi"  # LeRobot: eps 1e-8 and its own formulas (.lerobot)

    @classmethod
    def from_openpi(cls, data: Mapping[str, Any], mode: NormMode, source: str = "norm_stats.json") -> "NormStats":
        """``{"norm_stats": {"state": {mean, std, q01, q99}, "actions": {...}}}``."""
        root = data.get("norm_stats", data) if isinstance(data, Mapping) else None
        if not isinstance(root, Mapping) or "state" not in root or "actions" not in root:
            raise ValueError(f"{source}: expected {{'norm_stats': {{'state': ..., 'actions': ...}}}}")
        keys = ("mean", "std") if mode == "zscore" else ("q01", "q99")
        out = {}
        for what, dim in (("state", STATE_DIM), ("actions", ACTION_DIM)):
            if not isinstance(root[what], Mapping):
                raise ValueError(f"{source}: norm_stats.{what} must be an object")
            out[what] = {k: _vec(root[what], k, f"{source}: {what}", dim) for k in keys}
        return cls(out["state"], out["actions"], mode)

    def normalize_state(self, state: np.ndarray, pad_to: int) -> np.ndarray:
        s = np.asarray(state, dtype=np.float64)
        if s.ndim != 2 or s.shape[1] != STATE_DIM:
            raise ValueError(f"state must be ({STATE_DIM},) or (B, {STATE_DIM}) (eef pos, axis-angle, gripper), got {s.shape}")
        st = self.state
        if self.formula == "lerobot":
            from team_vla.models.pi0.lerobot import normalize

            n = normalize(s, st, self.mode, self.eps, STATE_DIM)
        elif self.mode == "zscore":
            n = (s - st["mean"][:STATE_DIM]) / (st["std"][:STATE_DIM] + self.eps)
        else:
            lo, hi = st["q01"][:STATE_DIM], st["q99"][:STATE_DIM]
            n = (s - lo) / (hi - lo + self.eps) * 2.0 - 1.0
        out = np.zeros((s.shape[0], pad_to), dtype=np.float32)
        out[:, :STATE_DIM] = n
        return out

    def unnormalize_actions(self, actions: np.ndarray) -> np.ndarray:
        """(B, H, >= 7) normalised -> (B, H, 7) float64 in dataset units."""
        st = self.actions
        if self.formula == "lerobot":
            from team_vla.models.pi0.lerobot import unnormalize

            return unnormalize(actions, st, self.mode, self.eps, ACTION_DIM).astype(np.float64)
        a = np.asarray(actions, dtype=np.float64)[..., :ACTION_DIM]
        if self.mode == "zscore":
            return a * (st["std"][:ACTION_DIM] + self.eps) + st["mean"][:ACTION_DIM]
        lo, hi = st["q01"][:ACTION_DIM], st["q99"][:ACTION_DIM]
        return (a + 1.0) / 2.0 * (hi - lo + self.eps) + lo


def synthetic_norm_stats() -> dict[str, Any]:
    """openpi-format statistics for random test models (unit state, small actions)."""
    def block(dim: int, scale: float) -> dict[str, list[float]]:
        return {"mean": [0.0] * dim, "std": [scale] * dim, "q01": [-scale] * dim, "q99": [scale] * dim}

    return {"norm_stats": {"state": block(STATE_DIM, 1.0), "actions": block(ACTION_DIM, 0.1)}}
