"""Bipartite soft matching and size-weighted merging (ToMe), as pure tensor functions.

The rules are those of ``facebookresearch/ToMe`` @af95e4b, ``tome/merge.py``; the code here
is our own. A :class:`Matching` says which tokens merge into which (``src`` -> ``dst``) and
the order of the survivors; :func:`merge_in_place` folds the sources into their
destinations by a size-weighted mean; :func:`apply_matching` also packs the survivors;
:func:`slot_map` says where every old token went, which is how a source map is tracked
(ToMe's ``merge_source``, L227-239, keeps the same thing as a dense 0/1 matrix; an index per
original token is that matrix's argmax, one gather to unmerge instead of a matmul).

Used by the language-side ``tome`` method (visual span only, no protected tokens) and by
the tower stage (``team_vla.methods.tower_tome``, prefix tokens protected).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Matching", "bipartite_soft_matching", "grid_dst_matching", "merge_in_place", "apply_matching", "slot_map"]


@dataclass(frozen=True)
class Matching:
    """One merge step over N tokens (every sample merges the same count).

    src: (B, r) token slots merged away (best match first).
    dst: (B, r) the slot each of them merges into (``dst[:, j]`` receives ``src[:, j]``).
    order: (B, N - r) the survivors' old slots, in their new order.
    """

    src: Tensor
    dst: Tensor
    order: Tensor

    @property
    def r(self) -> int:
        return int(self.src.shape[1])


def _rank_desc(scores: Tensor) -> Tensor:
    """(B, N) slots best first; equal scores keep the lower slot first (ToMe's argsort is not
    stable, so its tie order is undefined: ours is the lower index)."""
    return torch.argsort(scores, dim=1, descending=True, stable=True)


def bipartite_soft_matching(metric: Tensor, r: int, protected: int = 0) -> Matching:
    """ToMe's matching (``tome/merge.py`` L18-68) on (B, N, C) ``metric``.

    Set A = even slots, B = odd slots (L51); cosine of every A to every B (L50-52); each A
    token's best B (L59); the ``r`` A tokens with the best matches merge (L60-64), ``r``
    capped at ``(N - protected) // 2`` (L43-44). The first ``protected`` slots (ToMe's
    ``class_token`` / ``distill_token``, L36-40, generalised to any number of prefix tokens,
    e.g. CLS + registers) never merge away (their A rows are ``-inf``, L54-55) and never
    receive (their B columns are ``-inf``, L56-57).

    Order of the survivors (L77-80): ``[unmerged A, all B]``, the unmerged A by best match
    descending; with protected tokens the unmerged A are re-sorted by slot (L66-68) and the
    protected tokens lead in slot order (L77-78 puts the distill token, slot 1, right after
    the class token). With one class token this is exactly ``cat([sorted unm, dst])``; with
    class + distill exactly L78; more prefix tokens (registers) follow the same rule.
    """
    if metric.dim() != 3:
        raise ValueError(f"metric must be (B, N, C), got shape {tuple(metric.shape)}")
    if protected < 0 or protected > metric.shape[1]:
        raise ValueError(f"protected must be in [0, {metric.shape[1]}] (the token count), got {protected}")
    b, n, _ = metric.shape
    dev = metric.device
    r = max(0, min(int(r), (n - protected) // 2))
    a_idx = torch.arange(0, n, 2, device=dev)
    b_idx = torch.arange(1, n, 2, device=dev)
    if r == 0:
        return _no_merge(b, n, dev)
    m = metric.float()
    m = m / m.norm(dim=-1, keepdim=True)
    scores = m[:, a_idx] @ m[:, b_idx].transpose(1, 2)  # (B, Na, Nb)
    pa, pb = (protected + 1) // 2, protected // 2  # protected slots in A (0, 2, ...) and in B (1, 3, ...)
    if pa:
        scores[:, :pa, :] = float("-inf")
    if pb:
        scores[:, :, :pb] = float("-inf")
    best, partner = scores.max(dim=-1)
    ranked = _rank_desc(best)
    src_a, unm_a = ranked[:, :r], ranked[:, r:]
    dst_b = torch.gather(partner, 1, src_a)
    if protected:
        unm_a = unm_a.sort(dim=1).values
    unm_tok, all_b = a_idx[unm_a], b_idx.expand(b, -1)
    prefix = torch.arange(protected, device=dev).expand(b, protected)  # = [unm_tok[:, :pa], all_b[:, :pb]] interleaved
    order = torch.cat([prefix, unm_tok[:, pa:], all_b[:, pb:]], dim=1)
    return Matching(a_idx[src_a], b_idx[dst_b], order)


def grid_dst_matching(
    metric: Tensor, grid: tuple[int, int], stride: tuple[int, int], r: int, choice: Tensor | None = None, offset: int = 0
) -> Matching:
    """ToMeSD's matching (``dbolya/tomesd`` @27a14a3, ``tomesd/merge.py`` L20-97) on the
    ``grid`` (h, w) patch tokens that follow ``offset`` prefix tokens of (B, N, C) ``metric``.

    One destination per ``stride`` (sy, sx) cell: the cell's slot ``choice`` (hsy, wsx) long in
    ``[0, sy*sx)`` (``None``: the top-left one, tomesd's ``no_rand``, L49-50), the rest are
    sources (L55-75); cells cut off by a grid not divisible by the stride hold sources only
    (L59-64). Each source takes its most similar destination, the ``r`` best merge (L84-97),
    ``r`` capped at the source count (L89). Prefix tokens take no part and stay first.
    Survivor order: ``[prefix, unmerged sources (best match descending), destinations]``
    (L107), sources and destinations in tomesd's argsort order of the grid.
    """
    b, n, _ = metric.shape
    h, w = grid
    sy, sx = stride
    if offset + h * w != n:
        raise ValueError(f"metric holds {n} tokens, expected {offset} prefix + {h}x{w} grid")
    dev = metric.device
    hsy, wsx = h // sy, w // sx
    if choice is None:
        choice = torch.zeros(hsy, wsx, dtype=torch.long)
    choice = choice.to(device=dev, dtype=torch.long).reshape(hsy, wsx, 1)
    cell = torch.zeros(hsy, wsx, sy * sx, dtype=torch.long, device=dev)
    cell.scatter_(2, choice, -1)  # dst = -1, src = 0 (L55-56)
    flags = cell.view(hsy, wsx, sy, sx).transpose(1, 2).reshape(hsy * sy, wsx * sx)
    full = torch.zeros(h, w, dtype=torch.long, device=dev)
    full[: hsy * sy, : wsx * sx] = flags
    split = torch.argsort(full.reshape(-1), stable=True)  # dst | src (L67)
    num_dst = hsy * wsx
    dst_idx, src_idx = split[:num_dst] + offset, split[num_dst:] + offset
    r = max(0, min(int(r), int(src_idx.shape[0])))
    prefix = torch.arange(offset, device=dev).expand(b, offset)
    if r == 0:
        return _no_merge(b, n, dev)
    m = metric.float()
    m = m / m.norm(dim=-1, keepdim=True)
    scores = m[:, src_idx] @ m[:, dst_idx].transpose(1, 2)
    best, partner = scores.max(dim=-1)
    ranked = _rank_desc(best)
    src = src_idx[ranked[:, :r]]
    dst = dst_idx[torch.gather(partner, 1, ranked[:, :r])]
    order = torch.cat([prefix, src_idx[ranked[:, r:]], dst_idx.expand(b, -1)], dim=1)
    return Matching(src, dst, order)


def merge_in_place(x: Tensor, sizes: Tensor, src: Tensor, dst: Tensor) -> tuple[Tensor, Tensor]:
    """(B, N, D) tokens and (B, N) sizes after ``src`` folds into ``dst``, slots unchanged.

    ``x_dst = (s_dst x_dst + sum s_src x_src) / (s_dst + sum s_src)`` and sizes add up
    (ToMe's ``merge_wavg``, ``tome/merge.py`` L210-224, with ``scatter_reduce(sum)``, L75),
    accumulated in float32 and cast back to ``x``'s dtype; tokens that receive nothing keep
    their exact values (a float ``x * s / s`` need not round-trip). ``src`` slots keep stale
    values: the caller drops them.
    """
    if src.shape[1] == 0:
        return x, sizes
    b = x.shape[0]
    rows = torch.arange(b, device=x.device)[:, None].expand_as(src)
    s32 = sizes.float()
    weighted = x.float() * s32[..., None]
    acc = weighted.index_put((rows, dst), weighted[rows, src], accumulate=True)
    new_sizes = s32.index_put((rows, dst), s32[rows, src], accumulate=True)
    merged = (acc / new_sizes[..., None]).to(x.dtype)
    touched = torch.zeros(sizes.shape, dtype=torch.bool, device=x.device)
    touched[rows, dst] = True
    return torch.where(touched[..., None], merged, x), new_sizes


def apply_matching(x: Tensor, sizes: Tensor, matching: Matching) -> tuple[Tensor, Tensor]:
    """(B, N - r, D) merged tokens and their (B, N - r) sizes, in ``matching.order``."""
    merged, new_sizes = merge_in_place(x, sizes, matching.src, matching.dst)
    order = matching.order
    return torch.gather(merged, 1, order[..., None].expand(-1, -1, x.shape[-1])), torch.gather(new_sizes, 1, order)


def slot_map(matching: Matching, n: int) -> Tensor:
    """(B, n) long: the new slot of every old slot (a merged-away token: its destination's)."""
    order = matching.order
    b, kept = order.shape
    new = torch.empty(b, n, dtype=torch.long, device=order.device)
    new.scatter_(1, order, torch.arange(kept, device=order.device).expand(b, kept))
    if matching.src.shape[1]:
        new.scatter_(1, matching.src, torch.gather(new, 1, matching.dst))
    return new


def _no_merge(b: int, n: int, device: torch.device) -> Matching:
    """The matching that merges nothing: every token keeps its place."""
    empty = torch.zeros(b, 0, dtype=torch.long, device=device)
    return Matching(empty, empty, torch.arange(n, device=device).expand(b, n))
