"""TEAM as a compressor: stage 1 before layer 0, stage 2 before ``merge_layer``.

Both stages read token roles from the layout (visual tokens of each view, instruction,
action placeholders) and are batched over samples: each sample keeps its own tokens, and
rows are packed and right-padded by :meth:`SequenceState.select`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from team_vla.compress.base import Compressor, SequenceState, Timer
from team_vla.compress.layout import Role, TokenLayout, gather_tokens, pack_positions
from team_vla.config import TeamConfig
from team_vla.ops import context_indices, expand_mask, find_anchors, rank_by_guidance, soft_bipartite_merge


@dataclass(frozen=True)
class Stage1Masks:
    """Stage 1 of one forward, per sample: ``anchors`` and ``expanded`` (B, V, p, p) bool
    (None when the config skips them), ``context`` the indices into the V*P visual tokens,
    ``kept`` (B, V*P) bool, their union."""

    anchors: Tensor | None
    expanded: Tensor | None
    context: Tensor
    kept: Tensor


class TeamCompressor(Compressor):
    """Token Expand-And-Merge (team-spec.md), on the shared compressor interface."""

    name = "team"

    def __init__(self, config: TeamConfig) -> None:
        super().__init__()
        if not isinstance(config, TeamConfig):
            raise ValueError(f"config must be a TeamConfig, got {type(config).__name__}")
        self.config = config
        self._generator: torch.Generator | None = None

    # ------------------------------------------------------------------ lifecycle
    def check_model(self, num_layers: int) -> None:
        layer = self.config.merge_layer
        if self.config.merge_budget is not None and not (0 <= layer < num_layers):
            raise ValueError(
                f"merge_layer must be in [0, {num_layers - 1}] for a backbone of {num_layers} layers, got {layer}"
            )

    @property
    def needs_instruction_roles(self) -> bool:  # type: ignore[override]
        """Anchors (when they can change the kept set) and merge guides read the instruction."""
        cfg = self.config
        if cfg.anchor_tokens == "prompt":
            return False  # every prompt word counts: roles inside the prompt do not matter
        return (cfg.use_anchors and cfg.context_ratio < 1.0) or cfg.merge_budget is not None

    def reset(self) -> None:
        """Re-seed the expansion's generator, so every episode replays the same draws."""
        self._generator = None

    @property
    def generator(self) -> torch.Generator:
        """The sparse expansion's CPU generator, seeded from the config (device-independent draws)."""
        if self._generator is None:
            self._generator = torch.Generator(device="cpu").manual_seed(self.config.seed)
        return self._generator

    def _text_roles(self) -> tuple[Role, ...]:
        if self.config.anchor_tokens == "prompt":
            return (Role.INSTRUCTION, Role.TEMPLATE)
        return (Role.INSTRUCTION,)

    # ------------------------------------------------------------------ stage 1
    def visual_keep_mask(self, image_emb: Tensor, text_emb: Tensor, text_mask: Tensor, grid: int) -> Tensor:
        """(B, V*P) bool: anchors, their expansion and the context set (team-spec 1-9)."""
        return self.stage1_masks(image_emb, text_emb, text_mask, grid).kept

    def stage1_masks(self, image_emb: Tensor, text_emb: Tensor, text_mask: Tensor, grid: int) -> Stage1Masks:
        """Stage 1's masks on the way to the kept set (what ``team_vla.compress.team_trace`` shows)."""
        cfg = self.config
        b, v, p, _ = image_emb.shape
        anchors = expanded = None
        if cfg.use_anchors:
            anchors = find_anchors(image_emb, text_emb, text_mask, scope=cfg.anchor_scope).reshape(b, v, grid, grid)
            grid_mask = anchors
            if cfg.use_expansion:
                grid_mask = expanded = expand_mask(grid_mask, cfg.kernel_size, cfg.tau, self.generator)
            keep = grid_mask.reshape(b, v * p).clone()  # a copy: the masks above stay as they were
        else:
            keep = torch.zeros(b, v * p, dtype=torch.bool, device=image_emb.device)
        ctx = context_indices(v * p, cfg.context_ratio, device=image_emb.device)
        keep[:, ctx] = True
        empty = ~keep.any(dim=1)
        if bool(empty.any()):
            warnings.warn(
                "TEAM kept no visual token (context_ratio=0 without anchors); keeping the first patch of each view",
                RuntimeWarning,
                stacklevel=3,
            )
            firsts = torch.arange(v, device=keep.device) * p
            keep[empty.nonzero(as_tuple=True)[0].unsqueeze(1), firsts.unsqueeze(0)] = True
        return Stage1Masks(anchors=anchors, expanded=expanded, context=ctx, kept=keep)

    def before_backbone(self, state: SequenceState) -> SequenceState:
        layout = state.layout
        with Timer(self.stats, "stage1", state.hidden.device):
            v, grid = layout.num_views, layout.grid
            p = grid * grid
            visual = layout.visual
            counts = visual.sum(dim=1)
            if not bool((counts == v * p).all()):
                raise ValueError(
                    f"TEAM stage 1 needs all {v} x {p} visual tokens before layer 0, got {counts.tolist()}"
                )
            vis_pos, _ = pack_positions(visual)  # (B, V*P): visual positions in sequence order
            # Order by (view, patch) so the reshape to (B, V, P) is right whatever the layout.
            flat_id = gather_tokens(layout.views, vis_pos) * p + gather_tokens(layout.patches, vis_pos)
            vis_pos = torch.gather(vis_pos, 1, flat_id.argsort(dim=1))
            b, _, d = state.hidden.shape
            image_emb = gather_tokens(state.hidden, vis_pos).reshape(b, v, p, d)
            text_pos, text_mask = pack_positions(layout.mask(*self._text_roles()))
            if text_pos.shape[1] == 0 and self.config.use_anchors:
                raise ValueError(
                    f"TEAM anchors need text tokens with role(s) {[r.name for r in self._text_roles()]}; "
                    "the layout has none (empty instruction?)"
                )
            text_emb = gather_tokens(state.hidden, text_pos)
            keep_visual = self.visual_keep_mask(image_emb, text_emb, text_mask, grid)
            keep = ~visual
            keep.scatter_(1, vis_pos, keep_visual)
            keep &= layout.valid
            self._record_kept(layout, keep)
            out = state.select(keep)
        self.stats.visual_after_stage1 = out.layout.visual_per_view().tolist()
        return out

    def _record_kept(self, layout: TokenLayout, keep: Tensor) -> None:
        kept = keep & layout.visual
        self.stats.kept_patches = [
            [layout.patches[b][kept[b] & (layout.views[b] == view)].tolist() for view in range(layout.num_views)]
            for b in range(layout.batch_size)
        ]

    # ------------------------------------------------------------------ stage 2
    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        cfg = self.config
        if cfg.merge_budget is None or layer != cfg.merge_layer:
            return state
        with Timer(self.stats, "stage2", state.hidden.device):
            out = self._merge(state, cfg.merge_budget)
        self.stats.visual_after_stage2 = out.layout.count(Role.VISUAL).tolist()
        return out

    def _merge(self, state: SequenceState, budget: int) -> SequenceState:
        layout = state.layout
        visual = layout.visual
        counts = visual.sum(dim=1)
        if not bool((counts > budget).any()):
            return state  # nothing to merge anywhere: the identity
        hidden = state.hidden
        vis_pos, vis_valid = pack_positions(visual)  # (B, Nv)
        vis = gather_tokens(hidden, vis_pos)
        extra = layout.mask(Role.ACTION) if self.config.merge_guides == "actions" else layout.readout
        guide_pos, guide_valid = pack_positions(layout.mask(*self._text_roles()) | extra)
        scores = rank_by_guidance(vis, gather_tokens(hidden, guide_pos), guide_valid)
        scores = scores.masked_fill(~vis_valid, float("-inf"))
        order = torch.argsort(scores, dim=1, descending=True, stable=True)  # ties: lowest index first
        rank = torch.empty_like(order).scatter_(1, order, torch.arange(order.shape[1], device=order.device).expand_as(order))
        is_source = vis_valid & (rank < budget)
        n_src = min(budget, vis_pos.shape[1])
        src_slots = order[:, :n_src]  # top-M slots (into vis), best first
        tgt_slots = order[:, n_src:]
        tgt_valid = torch.gather(vis_valid, 1, tgt_slots)
        src_seq = torch.gather(vis_pos, 1, src_slots)  # sequence positions of the sources
        if self.config.merge_mode == "merge":
            merged = soft_bipartite_merge(
                gather_tokens(vis, src_slots), gather_tokens(vis, tgt_slots), tgt_valid
            )
            src_valid = torch.gather(vis_valid, 1, src_slots)
            hidden = hidden.clone()
            rows = torch.arange(hidden.shape[0], device=hidden.device).unsqueeze(1).expand_as(src_seq)
            hidden[rows[src_valid], src_seq[src_valid]] = merged[src_valid]
        keep = ~visual & layout.valid
        # Index with the real slots only: padded slots of vis_pos point at position 0, which is
        # a visual token in pi0's layout, and a scatter would let them overwrite its flag.
        rows = torch.arange(keep.shape[0], device=keep.device).unsqueeze(1).expand_as(vis_pos)
        keep[rows[is_source], vis_pos[is_source]] = True
        return SequenceState(hidden, state.position_ids, layout, state.extras).select(keep)
