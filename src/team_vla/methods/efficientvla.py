"""EfficientVLA (Yang et al. 2025): task-relevant plus diverse visual tokens, and layer skipping.

No public code exists; this follows the paper (arXiv 2506.10100) on CogACT. Token part, at
one early layer: relevance r_i = head-mean attention from the instruction tokens to visual
token i (summed over them; a min-max normalisation would not change the ranking); the
``key_tokens`` most relevant are kept (V_key); of the remaining budget
``K_aug = keep - key_tokens``, ``floor(alpha * K_aug)`` next-most-relevant are kept (V_task);
the rest (V_div) are chosen from the others as the least cosine-similar to what is already
kept ("greedy": one at a time, each against everything kept so far; "one_shot": against
V_key + V_task only). Features for the cosine: the visual hidden states at the cut.

Layer part: the paper removes the layers whose input and output hidden states are most
alike, ``I(l) = 1 - mean cos(x_in, x_out)`` over an *offline calibration set*. There is no
calibration data here (and random weights would make one meaningless), so the removed
layers are an option, ``skip_layers``, empty by default; :func:`layer_importance` and
:func:`layers_to_remove` compute the paper's criterion from a user's own calibration
states. The diffusion-head caching part does not apply to OFT's one-pass L1 head.

Defaults, all unpublished for OpenVLA-OFT (the TEAM paper quotes EfficientVLA at 35 %
FLOPs on OFT without its setting): ``keep=112`` (the paper's larger CogACT setting, 112
visual tokens), ``key_tokens=4`` (the paper's small V_key), ``alpha=0.5``, scoring with
layer 2's attention and cutting after it, query rows = the instruction tokens.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from team_vla.compress.api import register_method
from team_vla.compress.base import Compressor, SequenceState, Timer
from team_vla.compress.layout import Role, gather_tokens
from team_vla.methods.common import QUERY_ROLES, check_cut_layers, reads_instruction_only, keep_visual, query_attention, rank_desc, visual_slots
from team_vla.methods.options import (
    MethodOptions,
    check_choice,
    check_float,
    check_int,
    check_layers,
    coerce_tuple,
    fit_layer,
)

#: the paper's larger CogACT visual-token budget
DEFAULT_KEEP = 112


@dataclass(frozen=True)
class EfficientVLAOptions(MethodOptions):
    """Attributes:
    keep: K_final, visual tokens left after the cut (>= the visual count keeps all);
        None = 112.
    key_tokens: K_key, the most relevant tokens always kept.
    alpha: share of ``keep - key_tokens`` chosen by relevance; the rest by diversity.
    score_layer: 0-based layer whose attention gives the relevance; the cut follows it.
    query: rows that give relevance: "instruction", "prompt" or "action".
    diversity: "greedy" or "one_shot" (see the module docstring).
    skip_layers: layers removed (identity), from an offline calibration; () = none.
    """

    keep: int | None = None
    key_tokens: int = 4
    alpha: float = 0.5
    score_layer: int = 2
    query: Literal["instruction", "prompt", "action"] = "instruction"
    diversity: Literal["greedy", "one_shot"] = "greedy"
    skip_layers: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "skip_layers", coerce_tuple(self.skip_layers))
        check_int("keep", self.keep, 1, allow_none=True)
        check_int("key_tokens", self.key_tokens, 0)
        check_float("alpha", self.alpha, 0.0, 1.0)
        check_int("score_layer", self.score_layer, 0)
        check_choice("query", self.query, ("instruction", "prompt", "action"))
        check_choice("diversity", self.diversity, ("greedy", "one_shot"))
        check_layers("skip_layers", self.skip_layers)
        if self.keep is not None and self.key_tokens > self.keep:
            raise ValueError(f"key_tokens must be <= keep ({self.keep}), got {self.key_tokens}")
        if self.score_layer in self.skip_layers:
            raise ValueError(f"score_layer {self.score_layer} cannot be in skip_layers {self.skip_layers}")

    def fit_to_depth(self, depth: int) -> "EfficientVLAOptions":
        """``score_layer`` moved to the same relative depth if it does not fit; removed layers
        come from a calibration of *this* backbone, so one out of range is an error (it used
        to be dropped with every other entry, silently running without layer skipping)."""
        bad = [s for s in self.skip_layers if s >= depth]
        if bad:
            raise ValueError(f"skip_layers must be in [0, {depth - 1}] for a backbone of {depth} layers, got {list(self.skip_layers)}")
        if self.score_layer <= depth - 2:
            return self
        score = fit_layer(self.score_layer, depth, depth - 2)
        if score in self.skip_layers:
            raise ValueError(
                f"score_layer {self.score_layer} moves to layer {score} on a backbone of {depth} layers, "
                f"which skip_layers {list(self.skip_layers)} removes"
            )
        return self.replace(score_layer=score)  # type: ignore[return-value]

    @property
    def budget(self) -> int:
        return DEFAULT_KEEP if self.keep is None else self.keep


# ----------------------------------------------------------------------------- pure steps
def select_tokens(
    relevance: Tensor, features: Tensor, valid: Tensor, keep: int, key_tokens: int, alpha: float,
    diversity: str = "greedy",
) -> Tensor:
    """(B, N) bool: V_key + V_task by relevance, V_div by least cosine to the kept ones."""
    b, n = relevance.shape
    counts = valid.sum(dim=1)
    out = torch.zeros_like(valid)
    feats = torch.nn.functional.normalize(features.float(), dim=-1, eps=1e-6)  # zero vectors stay 0
    order = rank_desc(relevance.masked_fill(~valid, float("-inf")))
    for i in range(b):
        k_final = min(keep, int(counts[i]))
        k_key = min(key_tokens, k_final)
        k_task = int(alpha * (k_final - k_key))
        k_rel = k_key + k_task
        chosen = out[i]
        chosen[order[i, :k_rel]] = True
        k_div = k_final - k_rel
        if k_div <= 0:
            continue
        candidates = valid[i] & ~chosen
        f = feats[i]
        if k_rel:
            closeness = (f @ f[chosen].T).max(dim=1).values
        else:
            closeness = torch.full((n,), -2.0, device=f.device)
        if diversity == "one_shot":
            pick = rank_desc((-closeness).masked_fill(~candidates, float("-inf"))[None])[0, :k_div]
            chosen[pick] = True
            continue
        for _ in range(k_div):
            masked = closeness.masked_fill(~candidates, float("inf"))
            j = int(torch.argmin(masked))  # ties: the lowest index
            chosen[j] = True
            candidates[j] = False
            closeness = torch.maximum(closeness, f @ f[j])
    return out


def layer_importance(x_in: Tensor, x_out: Tensor, valid: Tensor | None = None) -> float:
    """I(l) = 1 - mean cosine(x_in, x_out) over tokens (zero-norm tokens skipped)."""
    a, b = x_in.float().reshape(-1, x_in.shape[-1]), x_out.float().reshape(-1, x_out.shape[-1])
    ok = (a.norm(dim=-1) > 0) & (b.norm(dim=-1) > 0)
    if valid is not None:
        ok &= valid.reshape(-1)
    if not bool(ok.any()):
        raise ValueError("layer_importance needs at least one token with non-zero input and output")
    cos = torch.nn.functional.cosine_similarity(a[ok], b[ok], dim=-1)
    return float(1.0 - cos.mean())


def layers_to_remove(importance: list[float], n: int) -> tuple[int, ...]:
    """The ``n`` least important layers (ties: the lower index), sorted, for ``skip_layers``."""
    check_int("n", n, 0, len(importance))
    order = sorted(range(len(importance)), key=lambda i: (importance[i], i))
    return tuple(sorted(order[:n]))


# ----------------------------------------------------------------------------- compressor
class EfficientVLACompressor(Compressor):
    name = "efficientvla"

    def __init__(self, options: EfficientVLAOptions) -> None:
        super().__init__()
        if not isinstance(options, EfficientVLAOptions):
            raise ValueError(f"options must be EfficientVLAOptions, got {type(options).__name__}")
        self.options = options
        self.skip_layers = frozenset(options.skip_layers)
        self._relevance: Tensor | None = None

    @property
    def needs_instruction_roles(self) -> bool:  # type: ignore[override]
        return reads_instruction_only(self.options.query)

    def check_model(self, num_layers: int) -> None:
        check_cut_layers("score_layer", self.options.score_layer, num_layers)
        bad = [s for s in self.options.skip_layers if s >= num_layers]
        if bad:
            raise ValueError(f"skip_layers must be in [0, {num_layers - 1}], got {list(self.options.skip_layers)}")

    def begin(self, state: SequenceState) -> None:
        super().begin(state)
        self._relevance = None
        visual = int(state.layout.count(Role.VISUAL).max())
        self.attention_layers = frozenset({self.options.score_layer}) if self.options.budget < visual else frozenset()

    def after_attention(self, layer: int, probs: Tensor, state: SequenceState) -> None:
        with Timer(self.stats, "method.score", state.hidden.device):
            vis_pos, _ = visual_slots(state.layout)
            rows = state.layout.mask(*QUERY_ROLES[self.options.query])
            self._relevance = query_attention(probs, rows, vis_pos)

    @property
    def before_layers(self) -> frozenset[int]:  # type: ignore[override]
        """It prunes before the layer after each one it scores (a compiled forward splits there)."""
        return frozenset(layer + 1 for layer in self.attention_layers)

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        if layer != self.options.score_layer + 1 or self._relevance is None:
            return state
        o = self.options
        with Timer(self.stats, "method.prune", state.hidden.device):
            vis_pos, valid = visual_slots(state.layout)
            feats = gather_tokens(state.hidden, vis_pos)
            slots = select_tokens(self._relevance, feats, valid, o.budget, o.key_tokens, o.alpha, o.diversity)
            out = keep_visual(state, vis_pos, slots)
        self._relevance = None
        self.stats.defer("visual_after_stage2", out.layout.count(Role.VISUAL))
        return out


register_method(
    "efficientvla", EfficientVLAOptions, EfficientVLACompressor,
    "task-relevant + diverse visual tokens after score_layer; optional skip_layers from a calibration",
    cut_layer=("score_layer", 1),
)
