"""TEAM as a compressor: stage 1 before layer 0, stage 2 before ``merge_layer``.

Both stages read token roles from the layout (visual tokens of each view, instruction,
action placeholders) and are batched over samples: each sample keeps its own tokens, and
rows are packed and right-padded by :meth:`SequenceState.select`.

Host reads: ONE per forward, stage 1's kept counts (which fix the new sequence width).
Every other size comes from the layout's host counts: stage 2 keeps exactly
``min(merge_budget, visual)`` visual tokens per row, known without looking; the stats are
recorded as device tensors. Inputs are validated on the host (every row needs text tokens);
the finiteness checks of the ops are left to the model's check of its actions.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from team_vla.compress.base import Compressor, SequenceState, Timer
from team_vla.compress.layout import Role, TokenLayout, gather_tokens, pack_positions, scatter_where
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
    def visual_keep_mask(
        self, image_emb: Tensor, text_emb: Tensor, text_mask: Tensor, grid: int, validate: bool = True
    ) -> Tensor:
        """(B, V*P) bool: anchors, their expansion and the context set (team-spec 1-9)."""
        return self.stage1_masks(image_emb, text_emb, text_mask, grid, validate).kept

    def stage1_masks(
        self, image_emb: Tensor, text_emb: Tensor, text_mask: Tensor, grid: int, validate: bool = True
    ) -> Stage1Masks:
        """Stage 1's masks on the way to the kept set (what ``team_vla.compress.team_trace`` shows).

        ``validate=False``: the caller checked on the host that every row has a text token;
        the anchors' device-side checks are skipped (no device read)."""
        cfg = self.config
        b, v, p, _ = image_emb.shape
        anchors = expanded = None
        if cfg.use_anchors:
            anchors = find_anchors(image_emb, text_emb, text_mask, scope=cfg.anchor_scope, validate=validate)
            anchors = anchors.reshape(b, v, grid, grid)
            grid_mask = anchors
            if cfg.use_expansion:
                grid_mask = expanded = expand_mask(grid_mask, cfg.kernel_size, cfg.tau, self.generator)
            keep = grid_mask.reshape(b, v * p).clone()  # a copy: the masks above stay as they were
        else:
            keep = torch.zeros(b, v * p, dtype=torch.bool, device=image_emb.device)
        ctx = context_indices(v * p, cfg.context_ratio, device=image_emb.device)
        keep[:, ctx] = True
        # Anchors mark >= 1 patch per row (every row has a text token), so a row can only be
        # empty without anchors and without context: then every row is, known on the host.
        if not cfg.use_anchors and ctx.numel() == 0:
            warnings.warn(
                "TEAM kept no visual token (context_ratio=0 without anchors); keeping the first patch of each view",
                RuntimeWarning,
                stacklevel=3,
            )
            keep[:, torch.arange(v, device=keep.device) * p] = True
        return Stage1Masks(anchors=anchors, expanded=expanded, context=ctx, kept=keep)

    def before_backbone(self, state: SequenceState) -> SequenceState:
        layout = state.layout
        with Timer(self.stats, "stage1", state.hidden.device):
            v, grid = layout.num_views, layout.grid
            p = grid * grid
            visual = layout.visual
            host = layout.known_host()
            counts = host.count(Role.VISUAL)
            if any(c != v * p for c in counts):
                raise ValueError(f"TEAM stage 1 needs all {v} x {p} visual tokens before layer 0, got {list(counts)}")
            vis_pos, _ = layout.pack_roles(Role.VISUAL)  # (B, V*P): visual positions in sequence order
            # Order by (view, patch) so the reshape to (B, V, P) is right whatever the layout.
            flat_id = gather_tokens(layout.views, vis_pos) * p + gather_tokens(layout.patches, vis_pos)
            vis_pos = torch.gather(vis_pos, 1, flat_id.argsort(dim=1))
            b, _, d = state.hidden.shape
            image_emb = gather_tokens(state.hidden, vis_pos).reshape(b, v, p, d)
            text_counts = host.count(*self._text_roles())
            text_pos, text_mask = layout.pack_roles(*self._text_roles())
            if self.config.use_anchors and min(text_counts) == 0:
                empty = [b for b, n in enumerate(text_counts) if n == 0]
                raise ValueError(
                    f"TEAM anchors need text tokens with role(s) {[r.name for r in self._text_roles()]}; "
                    f"sample(s) {empty} have none (empty instruction?)"
                )
            text_emb = gather_tokens(state.hidden, text_pos)
            keep_visual = self.visual_keep_mask(image_emb, text_emb, text_mask, grid, validate=False)
            keep = ~visual
            keep.scatter_(1, vis_pos, keep_visual)
            keep &= layout.valid
            self._record_kept(layout, keep)
            out = state.select(keep)  # the one host read: the kept counts (the new width)
        self.stats.defer("visual_after_stage1", out.layout.visual_per_view())
        return out

    def _record_kept(self, layout: TokenLayout, keep: Tensor) -> None:
        """``stats.kept_patches`` [sample][view] -> patch ids, listed at ``stats.resolve()``."""
        kept, patches, views, num_views = keep & layout.visual, layout.patches, layout.views, layout.num_views

        def lists() -> list[list[list[int]]]:
            k, pa, vi = kept.cpu(), patches.cpu(), views.cpu()
            return [[pa[b][k[b] & (vi[b] == view)].tolist() for view in range(num_views)] for b in range(k.shape[0])]

        self.stats.defer("kept_patches", lists)

    # ------------------------------------------------------------------ stage 2
    @property
    def before_layers(self) -> frozenset[int]:  # type: ignore[override]
        """Stage 2 acts before ``merge_layer`` only: a compiled forward runs layers
        0..merge_layer-1 and merge_layer..N-1 as two graphs, the stages eagerly in between."""
        cfg = self.config
        return frozenset() if cfg.merge_budget is None else frozenset({cfg.merge_layer})

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        cfg = self.config
        if cfg.merge_budget is None or layer != cfg.merge_layer:
            return state
        with Timer(self.stats, "stage2", state.hidden.device):
            out = self._merge(state, cfg.merge_budget)
        if out.layout.host is not None:
            self.stats.visual_after_stage2 = list(out.layout.host.count(Role.VISUAL))
        else:
            self.stats.defer("visual_after_stage2", out.layout.count(Role.VISUAL))
        return out

    def _merge(self, state: SequenceState, budget: int) -> SequenceState:
        layout = state.layout
        visual = layout.visual
        host = layout.known_host()
        counts = host.count(Role.VISUAL)
        if not any(c > budget for c in counts):
            return state  # nothing to merge anywhere: the identity
        hidden = state.hidden
        vis_pos, vis_valid = layout.pack_roles(Role.VISUAL)  # (B, Nv)
        vis = gather_tokens(hidden, vis_pos)
        if self.config.merge_guides == "actions":  # roles only: the width from the host counts
            guide_roles = (*self._text_roles(), Role.ACTION)
            guide_counts = host.count(*guide_roles)
            guide_pos, guide_valid = layout.pack_roles(*guide_roles)
        else:  # the read-out positions may overlap the text roles: the exact count is unknown on the host
            guides = layout.mask(*self._text_roles()) | layout.readout
            text, readout = host.count(*self._text_roles()), host.readout()
            # packed to the no-overlap width (text + read-out): the extra slots are invalid
            # guides, which rank_by_guidance masks out of its maximum; a row has a guide iff
            # it has a text or a read-out position (no device read either way)
            guide_counts = tuple(max(t, r) for t, r in zip(text, readout))
            guide_pos, guide_valid = pack_positions(guides, None, max(t + r for t, r in zip(text, readout)))
        if min(guide_counts) == 0:
            raise ValueError(
                f"TEAM stage 2 ranks visual tokens by their guides (merge_guides={self.config.merge_guides!r}); "
                "some sample has none"
            )
        scores = rank_by_guidance(vis, gather_tokens(hidden, guide_pos), guide_valid, validate=False)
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
                gather_tokens(vis, src_slots), gather_tokens(vis, tgt_slots), tgt_valid, validate=False
            )
            hidden = scatter_where(hidden, src_seq, merged, torch.gather(vis_valid, 1, src_slots))
        # Write through the real slots only: padded slots of vis_pos point at position 0, which
        # is a visual token in pi0's layout, and would overwrite its flag.
        keep = scatter_where(~visual & layout.valid, vis_pos, torch.ones_like(is_source), is_source)
        kept = host.with_counts(Role.VISUAL, [min(budget, c) for c in counts])  # the sources, per row
        return SequenceState(hidden, state.position_ids, layout, state.extras).select(keep, kept)
