"""LeRobot's SmolVLA pre- and post-processor maths, as pure functions (``smolvla.md`` sections 2-3).

* Frames: ``uint8 / 255`` CHW, flipped in H and W (LIBERO's ``LiberoProcessorStep``), then
  ``resize_with_pad`` (``vla_utils.py``): ratio ``max(w/W, h/H)``, ``int()`` sizes, bilinear
  ``F.interpolate`` with ``align_corners=False`` and no antialias, zero padding on the
  **left and top** (so -1 after ``* 2 - 1``); a frame already at the size is left alone.
* Task text: ``task + "\\n"`` unless it already ends with one (``NewLineTaskProcessorStep``),
  tokenised without BOS, truncated to ``tokenizer_max_length``, right-padded with the pad
  id (2, ``<|im_end|>``) to that length (``max_length``) or to the batch's longest.
* MEAN_STD: ``(x - mean) / (std + 1e-8)``, inverse ``x * std + mean`` (no eps), float32.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

__all__ = ["NormStats", "SmolVLATokenizer", "SyntheticTokenizer", "frame_to_chw", "frame_to_model_image", "resize_with_pad",
           "with_newline"]

NORM_EPS = 1e-8


def resize_with_pad(img: Tensor, height: int, width: int, pad_value: float = 0.0) -> Tensor:
    """(B, C, h, w) -> (B, C, height, width): aspect kept, padding on the left and top."""
    if img.dim() != 4:
        raise ValueError(f"resize_with_pad needs (B, C, H, W), got shape {tuple(img.shape)}")
    h, w = img.shape[2:]
    if (h, w) == (height, width):
        return img
    ratio = max(w / width, h / height)
    rh, rw = int(h / ratio), int(w / ratio)
    out = F.interpolate(img, size=(rh, rw), mode="bilinear", align_corners=False)
    return F.pad(out, (max(0, width - rw), 0, max(0, height - rh), 0), value=pad_value)


def frame_to_chw(frame: Any, flip: bool = True) -> Tensor:
    """One env frame (uint8 H x W x 3) -> (3, H, W) float32 in [0, 1], flipped in H and W
    (``preprocess_observation`` then ``LiberoProcessorStep``: what the policy receives)."""
    a = np.asarray(frame)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"a camera frame must be uint8 H x W x 3, got {a.dtype} {a.shape}")
    img = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).to(torch.float32) / 255
    return torch.flip(img, dims=[1, 2]) if flip else img


def frame_to_model_image(frame: Any, size: int, flip: bool = True) -> Tensor:
    """One env frame -> the (3, size, size) float32 image in [-1, 1] the tower sees."""
    return resize_with_pad(frame_to_chw(frame, flip)[None], size, size)[0] * 2.0 - 1.0


def with_newline(task: str) -> str:
    """LeRobot's ``NewLineTaskProcessorStep``: append ``"\\n"`` unless the task ends with one."""
    if not isinstance(task, str):
        raise ValueError(f"a task must be a string, got {type(task).__name__}")
    return task if task.endswith("\n") else task + "\n"


def _pack(rows: list[list[int]], instr_rows: list[int], max_length: int, padding: str, pad_id: int) -> tuple[Tensor, Tensor, Tensor]:
    rows = [r[:max_length] for r in rows]
    if any(not r for r in rows):
        raise ValueError("a task tokenised to no tokens")
    width = max_length if padding == "max_length" else max(len(r) for r in rows)
    tokens = torch.full((len(rows), width), pad_id, dtype=torch.long)
    masks = torch.zeros(len(rows), width, dtype=torch.bool)
    instr = torch.zeros_like(masks)
    for b, (r, n) in enumerate(zip(rows, instr_rows)):
        tokens[b, : len(r)] = torch.tensor(r)
        masks[b, : len(r)] = True
        instr[b, : min(n, len(r))] = True
    return tokens, masks, instr


def _common_prefix(a: list[int], b: list[int]) -> int:
    n = 0
    while n < min(len(a), len(b)) and a[n] == b[n]:
        n += 1
    return n


class SmolVLATokenizer:
    """The VLM's ``tokenizer.json`` (HF ``tokenizers``), as LeRobot's ``TokenizerProcessorStep``
    calls it: no BOS, truncation, right padding. ``encode`` also marks the instruction tokens
    (those of the task without the closing newline) for the methods that read the task."""

    def __init__(self, path: str | Path, max_length: int = 48, padding: str = "max_length", pad_token: str = "<|im_end|>") -> None:
        from tokenizers import Tokenizer

        path = Path(path)
        if path.is_dir():
            path = path / "tokenizer.json"
        if not path.is_file():
            raise FileNotFoundError(f"tokenizer file not found: {path} (SmolVLM2's tokenizer.json)")
        if padding not in ("max_length", "longest"):
            raise ValueError(f"padding must be 'max_length' or 'longest', got {padding!r}")
        self.path, self.max_length, self.padding = path, max_length, padding
        self._tok = Tokenizer.from_file(str(path))
        pad = self._tok.token_to_id(pad_token)
        if pad is None:
            raise ValueError(f"{path} has no pad token {pad_token!r}")
        self.pad_id = pad

    @property
    def vocab_size(self) -> int:
        return self._tok.get_vocab_size()

    def ids(self, text: str) -> list[int]:
        return list(self._tok.encode(text).ids)

    def encode(self, tasks: Sequence[str]) -> tuple[Tensor, Tensor, Tensor]:
        """(tokens (B, L) long, valid (B, L) bool, instruction (B, L) bool)."""
        rows, instr = [], []
        for t in tasks:
            full = self.ids(with_newline(t))
            rows.append(full)
            instr.append(_common_prefix(full, self.ids(t.rstrip("\n"))))
        return _pack(rows, instr, self.max_length, self.padding, self.pad_id)


class SyntheticTokenizer:
    """A file-free stand-in for random-weight models: words hashed into the vocabulary, then
    a newline id; no BOS, pad id 2 (the real tokenizer's layout)."""

    NEWLINE = 3
    FIRST_WORD = 4

    def __init__(self, vocab_size: int, max_length: int = 48, padding: str = "max_length") -> None:
        if vocab_size <= self.FIRST_WORD:
            raise ValueError(f"vocab_size must be > {self.FIRST_WORD} for the synthetic tokenizer, got {vocab_size}")
        self._vocab, self.max_length, self.padding, self.pad_id = vocab_size, max_length, padding, 2
        self.path = None

    @property
    def vocab_size(self) -> int:
        return self._vocab

    def encode(self, tasks: Sequence[str]) -> tuple[Tensor, Tensor, Tensor]:
        rows, instr = [], []
        for t in tasks:
            words = [self.FIRST_WORD + zlib.crc32(w.encode()) % (self._vocab - self.FIRST_WORD) for w in with_newline(t).split()]
            rows.append(words + [self.NEWLINE])
            instr.append(len(words))
        return _pack(rows, instr, self.max_length, self.padding, self.pad_id)


@dataclass(frozen=True)
class NormStats:
    """MEAN_STD statistics of the state and the action (LeRobot's normalizer files)."""

    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray

    @classmethod
    def from_flat(cls, flat: Mapping[str, Any], source: str = "stats") -> "NormStats":
        """From ``{"observation.state.mean": ..., "action.std": ...}`` (a normalizer safetensors)."""
        need = ("observation.state.mean", "observation.state.std", "action.mean", "action.std")
        missing = [k for k in need if k not in flat]
        if missing:
            raise ValueError(f"{source} lacks {missing} (SmolVLA normalises state and action by MEAN_STD)")
        f32 = [np.asarray(torch.as_tensor(flat[k]).float().numpy(), dtype=np.float32).reshape(-1) for k in need]
        return cls(*f32)

    def normalize_state(self, state: np.ndarray) -> np.ndarray:
        x = np.asarray(state, dtype=np.float32)
        d = self.state_mean.shape[0]
        if x.shape[-1] != d:
            raise ValueError(f"state must have {d} values (the checkpoint's observation.state), got {x.shape[-1]}")
        return (x - self.state_mean) / (self.state_std + np.float32(NORM_EPS))

    def unnormalize_actions(self, actions: np.ndarray) -> np.ndarray:
        d = self.action_mean.shape[0]
        x = np.asarray(actions, dtype=np.float32)[..., :d]
        return x * self.action_std + self.action_mean


def synthetic_norm_stats(state_dim: int, action_dim: int) -> NormStats:
    """Mild fixed statistics for random-weight models (mean 0, std 1 except small offsets)."""
    g = np.random.default_rng(0)
    return NormStats(
        (0.1 * g.standard_normal(state_dim)).astype(np.float32), (1 + 0.1 * g.random(state_dim)).astype(np.float32),
        (0.1 * g.standard_normal(action_dim)).astype(np.float32), (0.5 + 0.1 * g.random(action_dim)).astype(np.float32),
    )
