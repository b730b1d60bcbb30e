"""FastV (Chen et al. 2024): after one early layer, drop the least-attended visual tokens.

Defaults follow the published OpenVLA-OFT port (VLA-Pruner ``src/openvla-oft``,
``fastv_forward``): the scores are the attention of layer 3 itself and the cut comes right
after it (``score_layer=3``, i.e. FastV's K = 4); the query rows are the "prefill" rows
(every position before the action placeholders: BOS, patches, proprio, prompt); the budget
is split per view; pruning ratio R = 0.5, so ``keep=None`` keeps half the visual tokens
(256 of 512). FastV's own paper setting is ``score_layer=1`` (K = 2) with
``query="last"`` (the last token's row), joint over the image.

Differences from the reference code, on purpose: each sample of a batch is ranked by its
own attention (the reference indexes sample 0); scores are head means in float32 and equal
scores keep the lower index; only the scoring layer computes explicit probabilities
(SDPA elsewhere), and the cut keeps the original position ids, as FastV does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from torch import Tensor

from team_vla.compress.api import register_method
from team_vla.compress.base import Compressor, SequenceState, Timer
from team_vla.compress.layout import Role
from team_vla.methods.common import QUERY_ROLES, check_cut_layers, reads_instruction_only, keep_visual, per_view_top_k, query_attention, top_k_mask, visual_slots
from team_vla.methods.options import MethodOptions, check_bool, check_choice, check_int, fit_layer

Query = Literal["prefill", "last", "prompt", "instruction", "action"]
#: FastV's pruning ratio in the OFT port's default setting
DEFAULT_RATIO = 0.5


@dataclass(frozen=True)
class FastVOptions(MethodOptions):
    """Attributes:
    keep: visual tokens left after the cut, over all views (>= the visual count keeps all);
        None = round(N * (1 - 0.5)).
    score_layer: 0-based layer whose attention ranks the tokens; the cut follows it.
    query: rows that score: "prefill" (OFT port), "last" (FastV paper: the last token, here
        the stop token), "prompt", "instruction" or "action".
    per_view: split ``keep`` evenly over the views (OFT port) instead of one joint top-k.
    """

    keep: int | None = None
    score_layer: int = 3
    query: Query = "prefill"
    per_view: bool = True

    def __post_init__(self) -> None:
        check_int("keep", self.keep, 1, allow_none=True)
        check_int("score_layer", self.score_layer, 0)
        check_choice("query", self.query, tuple(QUERY_ROLES))
        check_bool("per_view", self.per_view)

    def fit_to_depth(self, depth: int) -> "FastVOptions":
        if self.score_layer <= depth - 2:
            return self
        return self.replace(score_layer=fit_layer(self.score_layer, depth, depth - 2))  # type: ignore[return-value]


class FastVCompressor(Compressor):
    name = "fastv"

    def __init__(self, options: FastVOptions) -> None:
        super().__init__()
        if not isinstance(options, FastVOptions):
            raise ValueError(f"options must be FastVOptions, got {type(options).__name__}")
        self.options = options
        self._scores: Tensor | None = None

    @property
    def needs_instruction_roles(self) -> bool:  # type: ignore[override]
        return reads_instruction_only(self.options.query)

    def check_model(self, num_layers: int) -> None:
        check_cut_layers("score_layer", self.options.score_layer, num_layers)

    def budget(self, visual: int) -> int:
        keep = self.options.keep
        return round(visual * (1 - DEFAULT_RATIO)) if keep is None else keep

    def begin(self, state: SequenceState) -> None:
        super().begin(state)
        self._scores = None
        visual = int(state.layout.count(Role.VISUAL).max())
        active = self.budget(visual) < visual
        # keep-everything asks for no probabilities: the plain SDPA path, bit for bit
        self.attention_layers = frozenset({self.options.score_layer}) if active else frozenset()

    def after_attention(self, layer: int, probs: Tensor, state: SequenceState) -> None:
        with Timer(self.stats, "method.score", state.hidden.device):
            vis_pos, _ = visual_slots(state.layout)
            rows = state.layout.mask(*QUERY_ROLES[self.options.query])
            self._scores = query_attention(probs, rows, vis_pos)

    @property
    def before_layers(self) -> frozenset[int]:  # type: ignore[override]
        """It prunes before the layer after each one it scores (a compiled forward splits there)."""
        return frozenset(layer + 1 for layer in self.attention_layers)

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        if layer != self.options.score_layer + 1 or self._scores is None:
            return state
        with Timer(self.stats, "method.prune", state.hidden.device):
            out = prune_by_scores(state, self._scores, self.budget(int(state.layout.count(Role.VISUAL).max())),
                                  self.options.per_view)
        self._scores = None
        self.stats.defer("visual_after_stage2", out.layout.count(Role.VISUAL))
        return out


def prune_by_scores(state: SequenceState, scores: Tensor, keep: int, per_view: bool) -> SequenceState:
    """Keep the ``keep`` best-scored visual tokens (per view or jointly) and all others."""
    layout = state.layout
    vis_pos, valid = visual_slots(layout)
    if per_view:
        views = layout.views.gather(1, vis_pos)
        slots = per_view_top_k(scores, views, valid, keep, layout.num_views)
    else:
        slots = top_k_mask(scores, valid, keep)
    return keep_visual(state, vis_pos, slots)


register_method(
    "fastv", FastVOptions, FastVCompressor,
    "drop the least-attended visual tokens after score_layer (attention of that one layer)",
    cut_layer=("score_layer", 1),
)
