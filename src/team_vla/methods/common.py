"""Helpers the methods share: where the visual tokens are, scores from attention rows,
top-k with a stable tie-break, and keeping a chosen visual subset (roles from the layout)."""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import Tensor

from team_vla.compress.base import Compressor, SequenceState, Timer
from team_vla.compress.layout import Role, TokenLayout, gather_tokens, scatter_where

#: query rows a method may score visual tokens with
QUERY_ROLES: dict[str, tuple[Role, ...]] = {
    # every position before the action placeholders (VLA-Pruner's OFT "prefill" rows)
    "prefill": (Role.BOS, Role.VISUAL, Role.PROPRIO, Role.TEMPLATE, Role.INSTRUCTION),
    "last": (Role.STOP,),
    "prompt": (Role.TEMPLATE, Role.INSTRUCTION),
    "instruction": (Role.INSTRUCTION,),
    "action": (Role.ACTION,),
}


def reads_instruction_only(query: str) -> bool:
    """True when the ``query`` rows tell the task text from the template words: the model
    must then know them (an ``instruction_mask``, or the official prompt's ids)."""
    roles = QUERY_ROLES[query]
    return Role.INSTRUCTION in roles and Role.TEMPLATE not in roles


def check_cut_layers(field: str, value: int | Sequence[int], num_layers: int) -> None:
    """A cut after layer ``l`` needs a layer after it: ``value`` (one layer or several) in
    [0, num_layers - 2], else a ValueError naming ``field``."""
    layers = [value] if isinstance(value, int) else list(value)
    if any(layer > num_layers - 2 for layer in layers):
        raise ValueError(
            f"{field} must be in [0, {num_layers - 2}] for a backbone of {num_layers} layers "
            f"(the cut needs a layer after it), got {value if isinstance(value, int) else layers}"
        )


def visual_slots(layout: TokenLayout) -> tuple[Tensor, Tensor]:
    """(B, Nv) sequence positions of the visual tokens (in sequence order) and their validity."""
    return layout.pack_roles(Role.VISUAL)


def query_attention(probs: Tensor, rows: Tensor, vis_pos: Tensor) -> Tensor:
    """(B, Nv) float32: head-mean attention from the ``rows`` (B, S) bool queries to each
    visual key, averaged over the rows (no row: zeros)."""
    weights = rows.to(torch.float32)
    weights = weights / weights.sum(dim=1, keepdim=True).clamp(min=1.0)
    per_key = torch.einsum("bq,bhqk->bk", weights, probs.to(torch.float32)) / probs.shape[1]
    return torch.gather(per_key, 1, vis_pos)


def rank_desc(scores: Tensor) -> Tensor:
    """(B, N) slots ordered best first; equal scores keep the lowest slot first."""
    return torch.argsort(scores, dim=1, descending=True, stable=True)


def top_k_mask(scores: Tensor, valid: Tensor, k: Tensor | int) -> Tensor:
    """(B, N) bool: the ``k`` (per row, or one int) best valid slots (stable tie-break)."""
    scores = scores.masked_fill(~valid, float("-inf"))
    order = rank_desc(scores)
    rank = torch.empty_like(order).scatter_(1, order, torch.arange(order.shape[1], device=order.device).expand_as(order))
    k_t = torch.as_tensor(k, device=scores.device).reshape(-1, 1) if not isinstance(k, int) else k
    return valid & (rank < k_t)


def per_view_top_k(scores: Tensor, views: Tensor, valid: Tensor, keep: int, num_views: int) -> Tensor:
    """Top ``keep`` split evenly over the views (remainder to the first views), per sample."""
    out = torch.zeros_like(valid)
    base, extra = divmod(keep, num_views)
    for view in range(num_views):
        out |= top_k_mask(scores, valid & (views == view), base + (1 if view < extra else 0))
    return out


def keep_visual(state: SequenceState, vis_pos: Tensor, keep_slots: Tensor) -> SequenceState:
    """The state with every non-visual token and the visual slots marked in ``keep_slots``."""
    layout = state.layout
    keep = ~layout.visual & layout.valid
    # Only the real slots: padded ones point at position 0, which is a visual token in some
    # models (pi0), and a scatter through them could clear a kept token there.
    real = torch.arange(vis_pos.shape[1], device=vis_pos.device).unsqueeze(0) < layout.visual.sum(dim=1, keepdim=True)
    return state.select(scatter_where(keep, vis_pos, keep_slots, real))


def evenly_spaced(total: int, n: int) -> Tensor:
    """``round(linspace(0, total - 1, n))`` in exact integer arithmetic (halves round up)."""
    if n <= 0:
        return torch.zeros(0, dtype=torch.long)
    if n == 1:
        return torch.zeros(1, dtype=torch.long)
    i = torch.arange(n, dtype=torch.long)
    return (2 * i * (total - 1) + (n - 1)) // (2 * (n - 1))


def visual_in_view_order(layout: TokenLayout) -> tuple[Tensor, Tensor]:
    """Visual positions sorted by (view, patch), with validity: the concatenation of all views."""
    vis_pos, valid = visual_slots(layout)
    p = layout.grid * layout.grid
    flat = gather_tokens(layout.views, vis_pos) * p + gather_tokens(layout.patches, vis_pos)
    flat = flat.masked_fill(~valid, torch.iinfo(torch.long).max)
    order = flat.argsort(dim=1, stable=True)
    return torch.gather(vis_pos, 1, order), torch.gather(valid, 1, order)


def keep_before_layer0(
    method: Compressor, state: SequenceState, keep: int, choose: Callable[[Tensor, int], Tensor]
) -> SequenceState:
    """Keep ``keep`` visual tokens before layer 0, the one cut of random and uniform:
    ``choose(valid, n)`` marks the kept slots of the view-ordered visual positions
    (:func:`visual_in_view_order`; ``n`` slots, ``valid`` the real ones); the choice is timed
    as ``method.select`` and the kept counts per view recorded for the method's stats."""
    with Timer(method.stats, "method.select", state.hidden.device):
        vis_pos, valid = visual_in_view_order(state.layout)
        n = vis_pos.shape[1]
        out = state if keep >= n else keep_visual(state, vis_pos, choose(valid, n) & valid)
    method.stats.defer("visual_after_stage1", out.layout.visual_per_view())
    return out
