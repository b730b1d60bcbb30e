"""ToMe (Bolya et al. 2023): bipartite soft matching of visual tokens, merged in every layer.

From ``facebookresearch/ToMe`` (``tome/merge.py``, ``tome/patch/timm.py``): per block, the
head-mean keys (L2-normalised) split into alternating sets A (even) and B (odd); each A
token takes its most similar B token; the ``r`` A tokens with the best matches merge into
their B partners by a size-weighted mean, ``x_b = (s_b x_b + sum s_a x_a) / (s_b + sum s_a)``,
sizes add up, and with proportional attention later layers add ``log(size)`` to the logits
of every key. Code defaults: ``prop_attn=True`` (the patch's default); ``r`` has no
published value for an LLM, so the README's off-the-shelf ViT setting ``r=13`` is used.

Inside the OFT backbone (peers-single-frame.md 4(f)): only visual tokens merge (over all
views jointly, alternating in sequence order); the metric is the *pre-RoPE* key (the
post-RoPE keys the model hands over are rotated back), so position does not mix in; a
merged token keeps its destination's position id and, by default (``order="position"``),
the survivors stay in position order: with RoPE every token carries its own position id, so
the order changes nothing in a layer, only which tokens the next layer's alternating A/B
split pairs, and position order keeps that split spatial (neighbouring patches) in every
layer, as ToMe's first layer has it. ``order="tome"`` is the code's order instead,
``[unmerged A by best match descending, then all B]`` (``tome/merge.py`` @af95e4b L59-62,
L80), which changes the A/B split from the second layer on. Either way the read-out is
untouched; ``r`` is capped at half the visual tokens left. As in the
code, each layer merges between its attention residual and its MLP (the ``before_mlp``
hook), from that layer's keys, so every layer's MLP (the last one's too) runs on ``r``
fewer tokens. With a constant ``r`` every sample of a batch keeps the same count, and
padding never enters the metric.

Host reads (tests/test_host_reads.py): 25 per query on the 8-layer test model, 3 per merge layer: the kept counts after the merge (ToMe's order is gathered by ``take``), the packed visual width, and its stats.

Compiled forward (``team_vla.compile``, docs/compile.md): these reads keep it from being one fullgraph forward. Its merge layers (every layer with the defaults) run eagerly. Only the towers, the projector and the head are compiled, plus any layer run outside ``layers``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from team_vla.compress.api import register_method
from team_vla.compress.base import Compressor, SequenceState, Timer
from team_vla.compress.layout import Role, gather_tokens
from team_vla.methods.common import visual_slots
from team_vla.ops.bipartite import bipartite_soft_matching, merge_in_place
from team_vla.methods.options import MethodOptions, check_bool, check_choice, check_float, check_int


@dataclass(frozen=True)
class ToMeOptions(MethodOptions):
    """Attributes:
    r: visual tokens merged away per layer (0 = keep everything).
    prop_attn: proportional attention (log-size bias on keys in later layers).
    rope_theta: RoPE base of the backbone (Llama-2: 10000), to rotate keys back.
    order: survivors' sequence order after a merge: "position" (default) or "tome" (the
        code's ``[unmerged A by score, then B]``); see the module docstring.
    """

    r: int = 13
    prop_attn: bool = True
    rope_theta: float = 10000.0
    order: Literal["position", "tome"] = "position"

    def __post_init__(self) -> None:
        check_int("r", self.r, 0)
        check_bool("prop_attn", self.prop_attn)
        check_float("rope_theta", self.rope_theta, 1.0, 1e9)
        check_choice("order", self.order, ("position", "tome"))


def unrotate_keys(k: Tensor, position_ids: Tensor, theta: float) -> Tensor:
    """Undo Llama RoPE on (B, H, S, hd) keys at (B, S) positions (float32 result)."""
    hd = k.shape[-1]
    inv_freq = 1.0 / (theta ** (torch.arange(0, hd, 2, device=k.device, dtype=torch.float32) / hd))
    freqs = position_ids.to(torch.float32)[:, :, None] * inv_freq[None, None, :]
    emb = torch.cat([freqs, freqs], dim=-1)[:, None]
    cos, sin = emb.cos(), emb.sin()
    kf = k.to(torch.float32)
    half = hd // 2
    rotated = torch.cat([-kf[..., half:], kf[..., :half]], dim=-1)
    return kf * cos - rotated * sin


def bipartite_merge(x: Tensor, metric: Tensor, sizes: Tensor, r: int) -> tuple[Tensor, Tensor, Tensor]:
    """One ToMe step on (B, N, D) tokens with (B, N, C) metric and (B, N) sizes.

    Returns (x, sizes, kept): B tokens hold their size-weighted merges, ``kept`` (B, N)
    marks the tokens that survive (all but the ``r`` merged A tokens). Ties: lower index.
    """
    out, new_sizes, kept, _ = bipartite_merge_ordered(x, metric, sizes, r)
    return out, new_sizes, kept


def bipartite_merge_ordered(x: Tensor, metric: Tensor, sizes: Tensor, r: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`bipartite_merge` plus ``order`` (B, N - r): the survivors' indices in the order
    ToMe's code returns them, ``cat([unmerged A, all B])`` with the unmerged A by their best
    match descending (``tome/merge.py`` L59-62, L80; the re-sort of L66-68 applies only with
    a class token, which the visual span has not)."""
    b, n, _ = x.shape
    matching = bipartite_soft_matching(metric, r)
    out, new_sizes = merge_in_place(x, sizes, matching.src, matching.dst)
    kept = torch.ones(b, n, dtype=torch.bool, device=x.device)
    kept.scatter_(1, matching.src, False)
    return out, new_sizes, kept, matching.order


class ToMeCompressor(Compressor):
    name = "tome"

    def __init__(self, options: ToMeOptions) -> None:
        super().__init__()
        if not isinstance(options, ToMeOptions):
            raise ValueError(f"options must be ToMeOptions, got {type(options).__name__}")
        self.options = options
        self._metric: Tensor | None = None
        self._sizes: Tensor | None = None  # (B, S) float32, aligned with the current state
        self.kv_layers = self.mlp_layers = frozenset()

    def check_model(self, num_layers: int) -> None:
        layers = frozenset(range(num_layers)) if self.options.r > 0 else frozenset()
        self.kv_layers = layers  # the metric: each layer's own keys
        self.mlp_layers = layers  # the merge: after that layer's attention, before its MLP

    def begin(self, state: SequenceState) -> None:
        super().begin(state)
        self._metric, self._sizes = None, None

    def transform_kv(self, layer: int, key: Tensor, value: Tensor, state: SequenceState) -> tuple[Tensor, Tensor]:
        with Timer(self.stats, "method.metric", state.hidden.device):
            self._metric = unrotate_keys(key, state.position_ids, self.options.rope_theta).mean(dim=1)
        return key, value

    def before_mlp(self, layer: int, state: SequenceState) -> SequenceState:
        if self._metric is None:
            return state
        with Timer(self.stats, "method.merge", state.hidden.device):
            out = self._merge(state, self._metric)
        self._metric = None
        self.stats.visual_after_stage2 = out.layout.count(Role.VISUAL).tolist()
        return out

    def _merge(self, state: SequenceState, metric: Tensor) -> SequenceState:
        layout = state.layout
        vis_pos, vis_valid = visual_slots(layout)
        if vis_pos.shape[1] < 2:
            return state
        if self._sizes is None:
            self._sizes = torch.ones(layout.roles.shape, dtype=torch.float32, device=state.hidden.device)
        sizes = gather_tokens(self._sizes, vis_pos)
        x = gather_tokens(state.hidden, vis_pos)
        # every sample holds the same number of visual tokens (constant r), so no padding here
        merged, new_sizes, kept, order = bipartite_merge_ordered(x, gather_tokens(metric, vis_pos), sizes, self.options.r)
        rows = torch.arange(x.shape[0], device=x.device)[:, None].expand_as(vis_pos)
        hidden = state.hidden.clone()
        hidden[rows, vis_pos] = merged
        all_sizes = self._sizes.clone()
        all_sizes[rows, vis_pos] = new_sizes
        keep = layout.valid.clone()
        keep[rows, vis_pos] = kept & vis_valid
        bias = torch.log(all_sizes) if self.options.prop_attn else state.attention_bias
        index, valid = layout.pack_index(keep)
        if self.options.order == "tome":
            index = _visual_in_order(index, layout.visual, gather_tokens(vis_pos, order))
        sizes = torch.where(valid, gather_tokens(all_sizes, index), torch.ones_like(index, dtype=torch.float32))
        out = SequenceState(hidden, state.position_ids, layout, state.extras, bias).take(index, valid)
        pad = out.hidden.shape[1] - sizes.shape[1]  # take pads to the layout's bucket
        self._sizes = torch.cat([sizes, sizes.new_ones(sizes.shape[0], pad)], dim=1) if pad else sizes
        return out


def _visual_in_order(index: Tensor, visual: Tensor, ordered: Tensor) -> Tensor:
    """``index`` (B, S') of the kept slots in position order, its visual entries replaced, in
    turn, by ``ordered`` (B, V') visual slots (the same V' per row: ToMe's r is constant)."""
    is_vis = torch.gather(visual, 1, index)
    out = index.clone()
    out[is_vis] = ordered.reshape(-1)
    return out


register_method(
    "tome", ToMeOptions, ToMeCompressor,
    "merge the r most similar visual token pairs (bipartite matching on keys) in every layer, before its MLP",
)
