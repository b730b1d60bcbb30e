"""What TEAM did to one query, step by step: stage 1's masks and the merge's sources.

:func:`trace_team` runs one forward pass with a :class:`TeamTracer`, a
:class:`~team_vla.compress.team.TeamCompressor` that keeps what the real compressor
computes on its way (its own ``stage1_masks``, and the states around the merge), so the
figures of ``team-vla viz`` show the very tokens the model kept, not a re-computation
that could drift from it. The only extra arithmetic is read-only: the density map ``F``
(``ops.density`` of the anchors, the count ``expand_mask`` thresholds) and the merge
weights (``ops.merge_weights`` of the sources and targets, the softmax the merge applies).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from team_vla.compress.api import compressed
from team_vla.compress.base import SequenceState
from team_vla.compress.layout import TokenLayout
from team_vla.compress.team import Stage1Masks, TeamCompressor
from team_vla.config import TeamConfig
from team_vla.ops import density, merge_weights

__all__ = ["MergeTrace", "TeamTrace", "TeamTracer", "trace_team"]


@dataclass(frozen=True)
class MergeTrace:
    """Stage 2 of one query. Token ids are flat visual ids ``view * P + patch``.

    Attributes:
        layer: the decoder layer whose input was merged.
        mode: ``"merge"`` (targets folded into sources) or ``"prune"`` (targets dropped).
        sources: (Ns,) the visual tokens that stay (the top-M by guidance), sequence order.
        targets: (Nt,) the visual tokens merged away.
        weights: (Nt, Ns) float32 softmax weights each target spreads over the sources
            (``ops.merge_weights``); None in prune mode (nothing is absorbed).
    """

    layer: int
    mode: str
    sources: np.ndarray
    targets: np.ndarray
    weights: np.ndarray | None

    @property
    def assignment(self) -> np.ndarray:
        """(Nt,) index into ``sources`` of the source that gets most of each target (-1: none)."""
        if self.weights is None or self.weights.shape[0] == 0:
            return np.full(len(self.targets), -1, dtype=np.int64)
        return self.weights.argmax(axis=1).astype(np.int64)

    @property
    def received(self) -> np.ndarray:
        """(Ns,) soft weight each source absorbs (``s = W.T @ 1``; 0 in prune mode)."""
        if self.weights is None:
            return np.zeros(len(self.sources), dtype=np.float32)
        return self.weights.sum(axis=0)


@dataclass(frozen=True)
class TeamTrace:
    """TEAM on one query, per view as (V, p, p) grids (row-major patches, the towers' order).

    ``anchors``, ``density`` and ``expanded`` are None when the config turns that step off;
    ``merge`` is None when the config has no stage 2 (``merge_budget=None``).
    """

    config: TeamConfig
    grid: int
    anchors: np.ndarray | None  # bool
    density: np.ndarray | None  # int64, anchors in each k x k window (F)
    expanded: np.ndarray | None  # bool, anchors + dense and sparse expansion
    context: np.ndarray  # bool, the evenly spaced context tokens
    kept: np.ndarray  # bool, the union: what enters layer 0
    merge: MergeTrace | None

    @property
    def num_views(self) -> int:
        return self.kept.shape[0]

    def merge_grid(self) -> np.ndarray:
        """(V, p, p) int64: each cell's source (index into ``merge.sources``) after the merge.

        A source maps to itself, a target to the source that receives most of its weight,
        a token pruned in stage 1 (or a dropped target in prune mode) to -1.
        """
        out = np.full(self.kept.shape, -1, dtype=np.int64)
        if self.merge is None:
            return out
        flat = out.reshape(-1)
        flat[self.merge.sources] = np.arange(len(self.merge.sources))
        if self.merge.weights is not None:
            flat[self.merge.targets] = self.merge.assignment
        return out


def _grid(mask: Tensor | None, sample: int) -> np.ndarray | None:
    return None if mask is None else mask[sample].detach().cpu().numpy()


def _visual_ids(layout: TokenLayout, sample: int) -> tuple[Tensor, Tensor]:
    """Sequence positions and flat ids (view * P + patch) of one sample's visual tokens."""
    pos = layout.visual[sample].nonzero(as_tuple=True)[0]
    p = layout.grid * layout.grid
    return pos, layout.views[sample, pos] * p + layout.patches[sample, pos]


class TeamTracer(TeamCompressor):
    """TEAM, recording what it computes for sample 0 of each forward (see :func:`trace_team`)."""

    def __init__(self, config: TeamConfig) -> None:
        super().__init__(config)
        self._stage1: Stage1Masks | None = None
        self._merge_trace: MergeTrace | None = None
        self._grid_side = 0

    def begin(self, state: SequenceState) -> None:
        super().begin(state)
        if state.layout.batch_size != 1:
            raise ValueError(f"TeamTracer traces one query at a time, got a batch of {state.layout.batch_size}")
        self._stage1, self._merge_trace = None, None
        self._grid_side = state.layout.grid

    def stage1_masks(
        self, image_emb: Tensor, text_emb: Tensor, text_mask: Tensor, grid: int, validate: bool = True
    ) -> Stage1Masks:
        masks = super().stage1_masks(image_emb, text_emb, text_mask, grid, validate)
        self._stage1 = masks
        return masks

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        out = super().before_layer(layer, state)
        if self.config.merge_budget is not None and layer == self.config.merge_layer:
            self._merge_trace = self._trace_merge(layer, state, out)
        return out

    def _trace_merge(self, layer: int, before: SequenceState, after: SequenceState) -> MergeTrace:
        """Sources = the visual tokens the real merge kept; weights = the softmax it applied."""
        pos, ids = _visual_ids(before.layout, 0)
        _, kept_ids = _visual_ids(after.layout, 0)
        is_source = torch.isin(ids, kept_ids)
        src_pos, tgt_pos = pos[is_source], pos[~is_source]
        weights = None
        if self.config.merge_mode == "merge":
            hidden = before.hidden[0]
            weights = merge_weights(hidden[src_pos][None], hidden[tgt_pos][None])[0].cpu().numpy()
        return MergeTrace(
            layer=layer,
            mode=self.config.merge_mode,
            sources=ids[is_source].cpu().numpy(),
            targets=ids[~is_source].cpu().numpy(),
            weights=weights,
        )

    def trace(self) -> TeamTrace:
        """The last forward's trace (sample 0)."""
        masks = self._stage1
        if masks is None:
            raise ValueError("no forward pass has run through this TeamTracer yet (stage 1 never ran)")
        kept = masks.kept
        b = kept.shape[0]
        g = self._grid_side
        v = kept.shape[1] // (g * g)
        context = torch.zeros_like(kept)
        context[:, masks.context] = True
        anchors = masks.anchors
        return TeamTrace(
            config=self.config,
            grid=g,
            anchors=_grid(anchors, 0),
            density=_grid(density(anchors, self.config.kernel_size) if anchors is not None else None, 0),
            expanded=_grid(masks.expanded, 0),
            context=context.reshape(b, v, g, g)[0].cpu().numpy(),
            kept=kept.reshape(b, v, g, g)[0].cpu().numpy(),
            merge=self._merge_trace,
        )


def trace_team(model: object, config: TeamConfig, forward: Callable[[], object]) -> TeamTrace:
    """TEAM's masks and merge on the one query that ``forward()`` runs through ``model``.

    ``config`` must fit the model (e.g. ``team_vla.eval.policy.fit_to_depth``); the model's
    own method is restored afterwards. ``forward`` runs exactly one forward pass of batch 1
    (for OpenVLA-OFT: ``model.forward_tokens(...)`` on the processor's output).
    """
    if not isinstance(config, TeamConfig):
        raise ValueError(f"config must be a TeamConfig, got {type(config).__name__}")
    tracer = TeamTracer(config)
    with compressed(model, tracer):  # type: ignore[arg-type]
        forward()
    return tracer.trace()

