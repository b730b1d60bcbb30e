"""FLOPs of an OpenVLA-OFT forward pass at given token counts, per stage.

Two independent counts that must agree:

* :func:`analytic_flops` from closed forms (matmuls only: 2 FLOPs per multiply-add; norms,
  activations, softmax and RoPE are ignored, as ``FlopCounterMode`` ignores them);
* :func:`counted_flops` with ``torch.utils.flop_counter.FlopCounterMode`` running each stage
  on the **meta** device (no memory, no weights), at the same token counts.

A compressed forward is described by its sequence length entering each decoder layer
(``seq_len_per_layer``, what the compressor's accounting records), so any method's
FLOPs come out of the same function.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from team_vla.flops.stages import StageFlops, count_flops, per_sample, vit_block_flops  # noqa: F401  (StageFlops, count_flops: public here too)


@dataclass(frozen=True)
class TowerDims:
    """What a ViT tower's FLOPs depend on."""

    embed_dim: int
    blocks_run: int
    mlp_hidden: int
    tokens: int  # patches + prefix tokens
    patches: int
    patch_size: int
    in_chans: int = 3
    #: per block, the (attention, MLP) token counts under a tower method (None: ``tokens``)
    block_lengths: tuple[tuple[int, int], ...] | None = None
    #: the tower method's own matmuls (its similarity products), one image
    method: float = 0.0


# ----------------------------------------------------------------------------- closed forms
def vit_flops(t: TowerDims) -> float:
    """Patch embedding + the blocks that run (attention + MLP), one image; under a tower
    method each block at its own lengths (the tower stage, docs/towers.md), plus its matching."""
    patch = 2.0 * t.patches * (t.in_chans * t.patch_size**2) * t.embed_dim
    lengths = t.block_lengths if t.block_lengths is not None else ((t.tokens, t.tokens),) * t.blocks_run
    return patch + sum(vit_block_flops(a, m, t.embed_dim, t.mlp_hidden) for a, m in lengths) + t.method


def llama_layer_flops(
    n: int, hidden: int, intermediate: int, heads: int, kv_heads: int, n_keys: int | None = None,
    n_mlp: int | None = None,
) -> float:
    """One decoder layer at ``n`` tokens: q/o + k/v projections, SwiGLU MLP, QK^T and AV.

    ``n_keys``: keys the ``n`` queries attend to when a method reuses cached keys/values of
    tokens it did not compute (VLA-Cache); None = the ``n`` tokens themselves. ``n_mlp``:
    tokens the MLP runs on when a method merged some between attention and MLP (ToMe);
    None = ``n``."""
    kv_dim = hidden * kv_heads // heads
    proj = 2.0 * n * (2 * hidden * hidden + 2 * hidden * kv_dim)
    mlp = 2.0 * (n if n_mlp is None else n_mlp) * 3 * hidden * intermediate
    attn = 4.0 * n * (n if n_keys is None else n_keys) * hidden
    return proj + mlp + attn


def projector_flops(patches: int, vision_dim: int, llm_dim: int) -> float:
    mid = 4 * vision_dim
    return 2.0 * patches * (vision_dim * mid + mid * llm_dim + llm_dim * llm_dim)


def proprio_flops(proprio_dim: int, llm_dim: int) -> float:
    return 2.0 * (proprio_dim * llm_dim + llm_dim * llm_dim)


def head_flops(chunk: int, action_dim: int, llm_dim: int, blocks: int = 2) -> float:
    """L1 head: Linear(action_dim * D -> D), ``blocks`` x Linear(D -> D), Linear(D -> action_dim)."""
    return 2.0 * chunk * (action_dim * llm_dim * llm_dim + blocks * llm_dim * llm_dim + llm_dim * action_dim)


def team_method_flops(
    text_tokens: int, visual: int, kept: int, merge_budget: int | None, guides: int, hidden: int
) -> float:
    """TEAM's own matmuls: stage-1 cosines (text x all patches) and, when ``kept > M``, the
    stage-2 ranking (kept x guides), similarities (targets x sources) and the merge itself."""
    flops = 2.0 * text_tokens * visual * hidden
    if merge_budget is not None and kept > merge_budget:
        targets = kept - merge_budget
        flops += 2.0 * kept * guides * hidden + 4.0 * targets * merge_budget * hidden
    return flops


def tower_dims(tower: nn.Module, blocks_run: int, method: Any = None) -> TowerDims:
    """Read a timm ViT's dimensions (works on the meta device); ``method``: a tower method
    (``team_vla.compress.towers.TowerMethod``) whose merged lengths the blocks run at."""
    embed = tower.patch_embed
    patch_size = int(embed.patch_size[0])
    patches = int(embed.num_patches)
    fc1 = tower.blocks[0].mlp.fc1
    prefix = int(getattr(tower, "num_prefix_tokens", 0))
    lengths, own = None, 0.0
    if method is not None:
        grid = tuple(int(g) for g in embed.grid_size)
        lengths = tuple(method.lengths(blocks_run, prefix, grid))
        own = method.matching_flops(blocks_run, prefix, grid, int(tower.blocks[0].attn.head_dim), int(tower.embed_dim))
    return TowerDims(
        embed_dim=int(tower.embed_dim),
        blocks_run=blocks_run,
        mlp_hidden=int(fc1.out_features),
        tokens=patches + prefix,
        patches=patches,
        patch_size=patch_size,
        block_lengths=lengths,
        method=own,
    )


def analytic_flops(
    towers: list[TowerDims],
    num_images: int,
    seq_len_per_layer: list[int],
    hidden: int,
    intermediate: int,
    heads: int,
    kv_heads: int,
    proprio_dim: int = 8,
    chunk: int = 8,
    action_dim: int = 7,
    kv_len_per_layer: list[int] | None = None,
    mlp_len_per_layer: list[int] | None = None,
) -> StageFlops:
    """Per-stage FLOPs of one sample with the given sequence length entering each layer
    (and, for KV reuse, the keys each layer attended to; for a merge before the MLP, the
    tokens each MLP ran on)."""
    vision_dim = sum(t.embed_dim for t in towers)
    patches = towers[0].patches * num_images
    keys = kv_len_per_layer if kv_len_per_layer is not None else [None] * len(seq_len_per_layer)
    mlps = mlp_len_per_layer if mlp_len_per_layer is not None else [None] * len(seq_len_per_layer)
    return StageFlops(
        vision=num_images * sum(vit_flops(t) for t in towers),
        projector=projector_flops(patches, vision_dim, hidden),
        proprio=proprio_flops(proprio_dim, hidden),
        backbone_layers=[
            llama_layer_flops(n, hidden, intermediate, heads, kv_heads, k, m)
            for n, k, m in zip(seq_len_per_layer, keys, mlps)
        ],
        head=head_flops(chunk, action_dim, hidden),
    )


# ----------------------------------------------------------------------------- counted
def token_counts(
    full_len: int, visual_full: int, kept_stage1: int, merge_budget: int | None, merge_layer: int, num_layers: int
) -> list[int]:
    """Sequence length entering each layer for a TEAM-like two-stage schedule (one sample)."""
    non_visual = full_len - visual_full
    first = non_visual + kept_stage1
    if merge_budget is None:
        return [first] * num_layers
    after = non_visual + min(merge_budget, kept_stage1)
    return [first if i < merge_layer else after for i in range(num_layers)]


# ----------------------------------------------------------------------------- OpenVLA-OFT
def oft_meta_model(config: Any) -> nn.Module:
    """OpenVLA-OFT built on the meta device (no memory), for counting."""
    from team_vla.models.openvla_oft import OpenVLAOFT

    with torch.device("meta"):
        return OpenVLAOFT(config)


def oft_analytic_flops(
    model: nn.Module, seq_len_per_layer: list[int], kv_len_per_layer: list[int] | None = None,
    mlp_len_per_layer: list[int] | None = None,
) -> StageFlops:
    """Closed-form per-stage FLOPs of ``model`` (any device, meta included); the towers at
    the lengths of the model's tower method, if one is attached."""
    cfg = model.config
    vis = model.vision_backbone
    method = getattr(vis, "tower_method", None)
    towers = [tower_dims(t, len(t.blocks), method) for t in (vis.featurizer, vis.fused_featurizer)]
    text = cfg.text
    return analytic_flops(
        towers,
        cfg.num_images,
        seq_len_per_layer,
        text.hidden_size,
        text.intermediate_size,
        text.num_attention_heads,
        text.num_key_value_heads,
        cfg.proprio_dim,
        cfg.chunk,
        cfg.action_dim,
        kv_len_per_layer,
        mlp_len_per_layer,
    )


def trace_flops(
    model: nn.Module,
    seq_len_per_layer: list[list[int]] | list[int],
    sample: int = 0,
    kv_len_per_layer: list[list[int]] | list[int] | None = None,
    mlp_len_per_layer: list[list[int]] | list[int] | None = None,
) -> StageFlops:
    """Per-stage FLOPs of what a forward actually ran, from its recorded trace.

    ``seq_len_per_layer`` is ``model.last_stats.seq_len_per_layer`` ([layer][sample]: the
    real tokens entering each decoder layer, 0 for a layer a method skipped) or one
    sample's list; ``model`` gives the shape (any device, meta included). Any method's
    FLOPs % is ``trace_flops(model, stats).total / trace_flops(model, [full] * L).total``.
    Methods that rescore with explicit attention probabilities add no matmuls (the same
    QK^T and AV run); the methods' own small matmuls are not counted here
    (``team_method_flops`` gives TEAM's). ``kv_len_per_layer`` (``last_stats.kv_len_per_layer``)
    prices attention at the keys each layer attended to: with KV reuse (VLA-Cache) the
    computed queries still attend to every cached key. Empty or None = the queries themselves.
    ``mlp_len_per_layer`` (``last_stats.mlp_len_per_layer``) prices each MLP at the tokens it
    ran on (ToMe merges between attention and MLP). Empty or None = the layer's input.
    A pi0 / pi0.5 model is priced by :func:`team_vla.flops.pi0.pi0_trace_flops` (its
    two valid LIBERO views; the prefix's last layer computes K/V only).
    """
    from team_vla.flops.pi0 import is_pi0, pi0_trace_flops

    if is_pi0(model):
        return pi0_trace_flops(model, seq_len_per_layer, sample, kv_len_per_layer, mlp_len_per_layer)
    depth = model.config.text.num_hidden_layers

    def series(rows: list[list[int]] | list[int] | None, name: str, what: str) -> list[int] | None:
        if not rows:
            return None
        if len(rows) != depth:
            raise ValueError(f"{name} needs {depth} entries (one per layer), got {len(rows)}")
        return per_sample(rows, sample, what)

    lengths = series(seq_len_per_layer, "seq_len_per_layer", "sequence lengths")
    if lengths is None:
        raise ValueError(f"seq_len_per_layer needs {depth} entries (one per layer), got 0")
    keys = series(kv_len_per_layer, "kv_len_per_layer", "key counts")
    mlps = series(mlp_len_per_layer, "mlp_len_per_layer", "MLP token counts")
    return oft_analytic_flops(model, lengths, keys, mlps)


def oft_counted_flops(model: nn.Module, seq_len_per_layer: list[int]) -> StageFlops:
    """Per-stage FLOPs of ``model`` (built on meta) counted by FlopCounterMode.

    Each decoder layer runs at its own sequence length with no padding mask (the SDPA
    path), which is what a batch-1 compressed forward executes.
    """
    from team_vla.models.prismatic.backbone import rope_cos_sin

    cfg = model.config
    device, dtype = torch.device("meta"), torch.float32
    d = cfg.text.hidden_size
    size = model.vision_backbone.image_size
    pixels = torch.empty(1, 6 * cfg.num_images, size, size, device=device, dtype=dtype)
    patches = cfg.num_images * model.vision_backbone.patches_per_image
    features = torch.empty(1, patches, model.vision_backbone.embed_dim, device=device, dtype=dtype)
    flops = StageFlops(
        vision=count_flops(model.vision_backbone, pixels),
        projector=count_flops(model.projector, features),
        proprio=count_flops(model.proprio_projector, torch.empty(1, cfg.proprio_dim, device=device, dtype=dtype)),
        head=count_flops(model.action_head, torch.empty(1, cfg.chunk * cfg.action_dim, d, device=device, dtype=dtype)),
    )
    layers = model.language_model.model.layers
    if len(seq_len_per_layer) != len(layers):
        raise ValueError(f"seq_len_per_layer needs {len(layers)} entries (one per layer), got {len(seq_len_per_layer)}")
    per_length: dict[int, float] = {}
    for n in seq_len_per_layer:
        if n not in per_length:  # all layers have the same shape: count each length once
            x = torch.empty(1, n, d, device=device, dtype=dtype)
            pos = torch.arange(n, device=device).unsqueeze(0)
            cos, sin = rope_cos_sin(pos, cfg.text.head_dim, cfg.text.rope_theta, dtype)
            per_length[n] = count_flops(layers[0], x, cos, sin, (None, None))
        flops.backbone_layers.append(per_length[n])
    return flops
