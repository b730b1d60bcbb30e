"""What the two temporal methods (VLA-Cache, SpecPrune-VLA) share: the frames the policy saw,
pixel-patch cosine similarity between two frames, the static-patch pick, and the checks that
a forward carries what a frame-difference method reads."""

from __future__ import annotations

import torch
from torch import Tensor

from team_vla.compress.base import Compressor, SequenceState
from team_vla.methods.options import MethodOptions


class FrameDiffCompressor(Compressor):
    """Base of the frame-difference methods (VLA-Cache, SpecPrune-VLA): they read the frames
    of each forward, keep one episode's state (cleared by :meth:`reset`, which ``__init__``
    calls), and compute their attention probabilities beside SDPA, so a query with nothing to
    reuse or prune is the plain model bit for bit."""

    probs_beside_sdpa = True
    needs_frames = True  # compares this query's frames with an earlier one's
    #: the options class the method takes (a ValueError names it otherwise)
    options_type: type[MethodOptions] = MethodOptions

    def __init__(self, options: MethodOptions) -> None:
        super().__init__()
        if not isinstance(options, self.options_type):
            raise ValueError(f"options must be {self.options_type.__name__}, got {type(options).__name__}")
        self.options = options
        self.reset()


def frames_of(state: SequenceState, method: str) -> Tensor:
    """(V, 3, H, W) float32 0-255 frames of the (single) sample, or a ValueError saying why not."""
    frames = state.extras.get("frames")
    if frames is None:
        raise ValueError(
            f"method {method!r} compares the frames of consecutive queries, but this model passes none "
            "(extras['frames'], OpenVLA-OFT's forward provides it; pi0 does not)"
        )
    return frames[0]


def check_single_sample(state: SequenceState, method: str) -> None:
    b = state.hidden.shape[0]
    if b != 1:
        raise ValueError(
            f"method {method!r} keeps one episode's state, so a forward must hold one sample, got batch size {b}; "
            "to step B episodes together give each its own compressor (team_vla.compress.wrappers.rows.RowwiseCompressor)"
        )


def patch_cosine(current: Tensor, previous: Tensor, grid: int) -> Tensor:
    """(V, grid^2) float32 cosine <x, y> / (|x| |y| + 1e-8) of each (H/grid)^2 x 3 pixel patch,
    patches row-major as the layout numbers them (both inputs (V, 3, H, W), raw 0-255 values)."""
    if current.shape != previous.shape:
        raise ValueError(f"frames to compare must have one shape, got {tuple(current.shape)} and {tuple(previous.shape)}")
    v, c, h, w = current.shape
    if h % grid or w % grid:
        raise ValueError(f"frames of {h} x {w} pixels do not split into a {grid} x {grid} patch grid")

    def patches(x: Tensor) -> Tensor:
        x = x.to(torch.float32).reshape(v, c, grid, h // grid, grid, w // grid)
        return x.permute(0, 2, 4, 1, 3, 5).reshape(v, grid * grid, -1)

    a, b = patches(current), patches(previous)
    return (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1) + 1e-8)


def static_patches(cosine: Tensor, threshold: float, cap: int) -> Tensor:
    """(V, P) bool: per view, the at most ``cap`` most similar patches with cosine >= ``threshold``
    (most similar first; equal scores keep the lower patch id)."""
    order = torch.argsort(cosine, dim=1, descending=True, stable=True)
    rank = torch.empty_like(order).scatter_(1, order, torch.arange(order.shape[1], device=order.device).expand_as(order))
    return (cosine >= threshold) & (rank < cap)


def top_per_view(scores: Tensor, k: int) -> Tensor:
    """(V, P) bool: the ``k`` highest scores of each view (stable: lower patch id first)."""
    order = torch.argsort(scores, dim=1, descending=True, stable=True)
    rank = torch.empty_like(order).scatter_(1, order, torch.arange(order.shape[1], device=order.device).expand_as(order))
    return rank < k


def tensor_bytes(*items: object) -> int:
    """Bytes held by the tensors among ``items`` (lists/tuples of tensors counted through)."""
    total = 0
    for item in items:
        if isinstance(item, Tensor):
            total += item.numel() * item.element_size()
        elif isinstance(item, (list, tuple)):
            total += tensor_bytes(*item)
    return total


def patch_positions(state: SequenceState, views: int, patches: int, method: str) -> Tensor:
    """(V, P) sequence position of each (view, patch) of the single sample; a ValueError
    naming ``method`` if a patch is missing (another pruner ran before it)."""
    lay = state.layout
    vis = lay.visual[0]
    out = torch.full((views, patches), -1, dtype=torch.long, device=state.hidden.device)
    out[lay.views[0][vis], lay.patches[0][vis]] = state.position_ids[0][vis]
    if bool((out < 0).any()):
        raise ValueError(f"{method} needs every patch of every view in its input (run it without another pruner)")
    return out
