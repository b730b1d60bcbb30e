"""ToMe inside the vision towers (Bolya et al., ICLR 2023), as the authors' code does it.

From ``facebookresearch/ToMe`` @af95e4b (read for the rules; the code is ours):

- where: every block merges between its attention residual and its MLP
  (``tome/patch/timm.py`` L34-56), from that block's keys' head mean (``k.mean(1)``, L96);
- matching: bipartite soft matching, A = even / B = odd tokens, cosine, the ``r`` best
  edges (``tome/merge.py`` L18-68), r capped at half the unprotected tokens (L43-44):
  :func:`team_vla.ops.bipartite.bipartite_soft_matching`;
- prefix tokens never merge: ToMe protects the class token (``class_token``, L54-55) and a
  distillation token (``distill_token``, L56-57); here every prefix token of the tower
  (DINOv2's CLS + 4 registers; SigLIP has none) is protected the same way;
- merge: size-weighted mean, sizes add up (``merge_wavg``, L210-224);
- proportional attention: ``log(size)`` added to every key's logit (``timm.py`` L84-86),
  on by default (``apply_patch(prop_attn=True)``, L117);
- r per block: ``parse_r`` (``tome/utils.py`` L80-105): an int (constant), a list (per
  block, zero-padded), or ``(r, inflection)`` (inflection -1 = the paper's decreasing
  schedule); also ``inflection=`` as an option (the same tuple, spelt for the CLI);
- source tracking (``merge_source``, L227-239, here always on as a slot index): at the
  tower's output every original token takes its group's feature (team_vla.compress.towers).

Deviations, all deliberate: the schedule spans the blocks the tower runs (OFT's towers stop
one block early, so ``parse_r`` gets ``depth - 1``; ToMe patches every block); a
one-block tower gets ``[int(r * (1 - inflection))]`` where ``parse_r`` would divide by zero;
sums are float32 whatever the tower's dtype (ToMe sums in the model dtype), and untouched
tokens keep their exact values; ties in the ranking keep the lower slot (ToMe's argsort is
not stable); the metric is the key after timm's ``k_norm`` (an identity in these towers;
ToMe's timm had none); drop-path is not run (eval only).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from team_vla.compress.towers import TowerMethod, TowerState, register_tower_method
from team_vla.methods.options import MethodOptions, check_bool, check_float, check_int
from team_vla.ops.bipartite import apply_matching, bipartite_soft_matching, slot_map


class PerBlock(tuple):
    """ToMe's list form of ``r`` (one count per block), kept distinct from ``(r, inflection)``."""


def parse_r(num_blocks: int, r: int | tuple | list, inflection: float = 0.0) -> list[int]:
    """Tokens merged at each block, by ToMe's ``parse_r`` rules (``tome/utils.py`` L80-105)."""
    if isinstance(r, (list, PerBlock)):
        values = list(r)[:num_blocks]
        return values + [0] * (num_blocks - len(values))
    if isinstance(r, tuple):
        r, inflection = r
    low = int(r * (1.0 - inflection))
    high = 2 * r - low
    if num_blocks == 1:
        return [low]
    step = (high - low) / (num_blocks - 1)
    return [int(low + step * i) for i in range(num_blocks)]


@dataclass(frozen=True)
class TowerToMeOptions(MethodOptions):
    """Attributes:
    r: tokens merged per block: an int, a list (per block; also a tuple of any length but 2),
        or ToMe's ``(r, inflection)`` (a 2-tuple).
    inflection: with an int ``r``: -1 decreasing ... 0 constant ... +1 increasing.
    prop_attn: proportional attention (log-size bias on keys).
    """

    r: Any = 16
    inflection: float = 0.0
    prop_attn: bool = True

    def __post_init__(self) -> None:
        r = self.r
        if isinstance(r, list) or (isinstance(r, tuple) and not isinstance(r, PerBlock) and len(r) != 2):
            r = PerBlock(r)  # a tuple of another length than 2 (the command line's lists): per block
            object.__setattr__(self, "r", r)
        if isinstance(r, PerBlock):
            for i, v in enumerate(r):
                check_int(f"r[{i}]", v, 0)
        elif isinstance(r, tuple):
            check_int("r[0]", r[0], 0)
            check_float("r[1] (inflection)", r[1], -1.0, 1.0)
        else:
            check_int("r", r, 0)
        check_float("inflection", self.inflection, -1.0, 1.0)
        check_bool("prop_attn", self.prop_attn)

    def schedule(self, num_blocks: int) -> list[int]:
        return parse_r(num_blocks, self.r, self.inflection)


class TowerToMe(TowerMethod):
    name = "tome"

    def __init__(self, options: TowerToMeOptions) -> None:
        super().__init__()
        if not isinstance(options, TowerToMeOptions):
            raise ValueError(f"options must be TowerToMeOptions, got {type(options).__name__}")
        self.options = options

    def lengths(self, num_blocks: int, prefix: int, grid: tuple[int, int]) -> list[tuple[int, int]]:
        n = prefix + grid[0] * grid[1]
        out = []
        for r in self.options.schedule(num_blocks):
            attn = n
            n -= max(0, min(r, (n - prefix) // 2))
            out.append((attn, n))
        return out

    def matching_flops(self, num_blocks: int, prefix: int, grid: tuple[int, int], head_dim: int, width: int) -> float:
        """Per merging block, the A x B cosine matrix of the keys' head mean (``a @ b.T``)."""
        total = 0.0
        for (n, after) in self.lengths(num_blocks, prefix, grid):
            if after < n:
                total += 2.0 * ((n + 1) // 2) * (n // 2) * head_dim
        return total

    def begin(self, state: TowerState) -> TowerState:
        state.carry["r"] = self.options.schedule(state.num_blocks)
        return state

    def acts_at(self, i: int, state: TowerState) -> bool:
        return state.carry["r"][i] > 0 or (self.options.prop_attn and state.sizes is not None)

    def key_bias(self, i: int, state: TowerState) -> Tensor | None:
        if not self.options.prop_attn or state.sizes is None:
            return None
        return state.sizes.log()

    def after_attention(self, i: int, state: TowerState, keys: Tensor) -> TowerState:
        r = state.carry["r"][i]
        if r <= 0:
            return state
        matching = bipartite_soft_matching(keys, r, state.prefix)
        if matching.r == 0:
            return state
        n = state.hidden.shape[1]
        sizes = state.sizes if state.sizes is not None else torch.ones(
            state.hidden.shape[:2], dtype=torch.float32, device=state.hidden.device
        )
        state.hidden, state.sizes = apply_matching(state.hidden, sizes, matching)
        moved = slot_map(matching, n)
        state.source = moved if state.source is None else torch.gather(moved, 1, state.source)
        return state


register_tower_method(
    "tome", TowerToMeOptions, TowerToMe,
    "ToMe in each tower block: bipartite matching on the keys' head mean, r merged per block "
    "(int / per-block list / (r, inflection)), size-weighted, proportional attention, prefix protected",
)
