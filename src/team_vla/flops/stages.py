"""Per-stage FLOPs of one forward pass and FlopCounterMode counting: shared by every model's
FLOPs model (:mod:`team_vla.flops.oft` for OpenVLA-OFT, :mod:`team_vla.flops.pi0`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

__all__ = ["StageFlops", "count_flops", "per_sample", "prefix_layer_lengths"]


@dataclass
class StageFlops:
    """FLOPs per stage of one forward pass (batch 1)."""

    vision: float = 0.0
    projector: float = 0.0
    proprio: float = 0.0
    backbone_layers: list[float] = field(default_factory=list)
    head: float = 0.0
    method: float = 0.0  # the compression method's own matmuls (see team_method_flops)
    #: an autoregressive model's decode steps after the prefill (the original OpenVLA's 6;
    #: their LM-head rows are in ``head``); 0 for one-pass models
    decode: float = 0.0

    @property
    def backbone(self) -> float:
        return float(sum(self.backbone_layers))

    @property
    def total(self) -> float:
        return self.vision + self.projector + self.proprio + self.backbone + self.head + self.method + self.decode

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["backbone"] = self.backbone
        out["total"] = self.total
        return out


def count_flops(module: nn.Module, *inputs: Any, **kwargs: Any) -> float:
    """FLOPs of ``module(*inputs, **kwargs)`` as counted by FlopCounterMode."""
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        module(*inputs, **kwargs)
    return float(counter.get_total_flops())


def per_sample(rows: list[list[int]] | list[int], sample: int, name: str) -> list[int]:
    """One sample's values from a per-layer series (``[layer][sample]``, or already one sample's list)."""
    lengths: list[int] = []
    for row in rows:
        if isinstance(row, (list, tuple)):
            if not 0 <= sample < len(row):
                raise ValueError(f"sample must be in [0, {len(row) - 1}], got {sample}")
            lengths.append(int(row[sample]))
        else:
            lengths.append(int(row))
    if any(n < 0 for n in lengths):
        raise ValueError(f"{name} must be >= 0, got {lengths}")
    return lengths


def vit_block_flops(n_attn: int, n_mlp: int, d: int, mlp_hidden: int) -> float:
    """One ViT block: q/k/v/o projections and QK^T, AV at ``n_attn`` tokens, the MLP at
    ``n_mlp`` (a tower method merges between them, or runs only one branch merged)."""
    return 2.0 * n_attn * 4 * d * d + 4.0 * n_attn * n_attn * d + 2.0 * n_mlp * 2 * d * mlp_hidden


def siglip_tower_flops(v: Any, towers: Any = None) -> float:
    """One image through a SigLIP tower of config ``v`` (patch conv + every layer); under a
    tower method (``compress.towers.TowerMethod``, docs/towers.md) each layer at its own
    (attention, MLP) lengths, plus the method's matching matmuls."""
    p, d = v.num_patches, v.hidden_size
    patch = 2.0 * p * 3 * v.patch_size**2 * d
    if towers is None:
        return patch + v.num_hidden_layers * vit_block_flops(p, p, d, v.intermediate_size)
    g = v.image_size // v.patch_size
    lengths = towers.lengths(v.num_hidden_layers, 0, (g, g))
    own = towers.matching_flops(v.num_hidden_layers, 0, (g, g), d // v.num_attention_heads, d)
    return patch + sum(vit_block_flops(a, m, d, v.intermediate_size) for a, m in lengths) + own


def prefix_layer_lengths(
    depth: int,
    views: Any,
    num_views: int,
    seq_len_per_layer: Any,
    kv_len_per_layer: Any = None,
    mlp_len_per_layer: Any = None,
) -> tuple[list[int], list[int]]:
    """The keys each prefix layer ends with and the tokens each MLP runs on, checked: the
    flow-matching families' (pi0, SmolVLA) prefix schedules share this reading (None: keys =
    tokens entering, the last layer K/V only, every other MLP full)."""
    for name, rows in (("seq_len_per_layer", seq_len_per_layer), ("kv_len_per_layer", kv_len_per_layer),
                       ("mlp_len_per_layer", mlp_len_per_layer)):
        if rows is not None and len(rows) != depth:
            raise ValueError(f"{name} needs {depth} entries (one per prefix layer), got {len(rows)}")
    if isinstance(views, bool) or not isinstance(views, int) or not 0 <= views <= num_views:
        raise ValueError(f"views must be an integer in [0, {num_views}], got {views!r}")
    keys = list(kv_len_per_layer) if kv_len_per_layer is not None else list(seq_len_per_layer)
    mlps = list(mlp_len_per_layer) if mlp_len_per_layer is not None else [*seq_len_per_layer[:-1], 0]
    bad = [i for i, (n, m) in enumerate(zip(seq_len_per_layer, mlps)) if m > n]
    if bad:
        raise ValueError(f"layer(s) {bad} have more MLP tokens than tokens entering them: mlp_len_per_layer must be "
                         "<= seq_len_per_layer (0 = K/V only)")
    return keys, mlps
