"""FLOPs of one original-OpenVLA query: the prefill, then the decode steps on its KV cache.

One query = vision + projector (one image) + the causal prefill at each layer's length +
``steps - 1`` decode steps (one token each, attending to that layer's prefill keys plus the
tokens decoded before it) + ``steps`` LM-head rows (ours computes the last prefill row
only; the official ``lm_head`` also runs over the whole prefill and throws those rows away,
which is not priced here). Attention is priced in full (``4 n n_k d``) as for OFT; a causal
kernel may skip the upper triangle. The closed form is checked against ``FlopCounterMode``
at the 7B shape on the meta device (``tests/test_openvla_flops.py``).
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import torch
from torch import nn

from team_vla.flops.oft import llama_layer_flops, projector_flops, tower_dims, vit_flops
from team_vla.flops.stages import StageFlops, count_flops

__all__ = [
    "openvla_meta_model",
    "openvla_analytic_flops",
    "openvla_counted_flops",
    "at_depth",
    "openvla_flops_percent_7b",
]


def openvla_meta_model(config: Any) -> nn.Module:
    """The original OpenVLA built on the meta device (no memory), for counting."""
    from team_vla.models.openvla import OpenVLA

    with torch.device("meta"):
        return OpenVLA(config)


def _decode_keys(prefill_keys: list[int], steps: int) -> list[list[int]]:
    """[step][layer] keys a decode step's query attends to: the cache plus itself and the
    earlier decoded tokens; None-like 0 stays 0 (a skipped layer)."""
    return [[k + j if k else 0 for k in prefill_keys] for j in range(1, steps)]


def openvla_analytic_flops(
    model: nn.Module,
    seq_len_per_layer: list[int],
    kv_len_per_layer: list[int] | None = None,
    mlp_len_per_layer: list[int] | None = None,
    decode_kv_len_per_layer: list[int] | None = None,
    steps: int | None = None,
) -> StageFlops:
    """Closed-form FLOPs of one sample's query; lengths as ``CompressionStats`` records them
    (``decode_kv_len_per_layer`` None: the keys each prefill layer attended to)."""
    cfg = model.config
    text = cfg.text
    steps = cfg.action_dim if steps is None else steps
    vis = model.vision_backbone
    towers = [tower_dims(t, len(t.blocks), getattr(vis, "tower_method", None)) for t in (vis.featurizer, vis.fused_featurizer)]
    keys = kv_len_per_layer or seq_len_per_layer
    mlps = mlp_len_per_layer or seq_len_per_layer
    cache = decode_kv_len_per_layer or keys
    args = (text.hidden_size, text.intermediate_size, text.num_attention_heads, text.num_key_value_heads)
    decode = sum(
        llama_layer_flops(1, *args, n_keys=k) for row in _decode_keys(list(cache), steps) for k in row if k
    )
    return StageFlops(
        vision=cfg.num_images * sum(vit_flops(t) for t in towers),
        projector=projector_flops(towers[0].patches * cfg.num_images, sum(t.embed_dim for t in towers), text.hidden_size),
        backbone_layers=[
            llama_layer_flops(n, *args, n_keys=k, n_mlp=m) if n else 0.0 for n, k, m in zip(seq_len_per_layer, keys, mlps)
        ],
        head=2.0 * steps * text.hidden_size * text.vocab_size,
        decode=decode,
    )


@functools.lru_cache(maxsize=1)
def _seven_b() -> nn.Module:
    """OpenVLA-7B on the meta device, built once per process (timm's meta build takes seconds)."""
    from team_vla.models.openvla import OpenVLAConfig

    return openvla_meta_model(OpenVLAConfig.full_size())


def at_depth(values: Sequence[float], depth: int) -> list[int]:
    """A per-layer series of another depth, each of ``depth`` layers taking the traced layer
    at the same relative depth (a 2-layer run priced at 32: layers 0-15 like layer 0)."""
    n = len(values)
    return [int(round(values[min(i * n // depth, n - 1)])) for i in range(depth)]


def openvla_flops_percent_7b(layer_lengths: dict[str, Any], kept_stage1: float) -> float:
    """FLOPs % of the full OpenVLA-7B query for a stored run's mean per-layer lengths
    (``{"seq", "kv", "mlp", "visual_in"}``; the decode steps read the keys each prefill layer
    attended to, ``kv``). The full prefill is the run's non-visual tokens plus its visual
    input; a shallower run's layers are spread over the 32 (:func:`at_depth`). The
    methods' own small matmuls are not included."""
    model = _seven_b()
    depth = model.config.text.num_hidden_layers
    seq = list(layer_lengths["seq"])
    kv = list(layer_lengths.get("kv") or seq)
    mlp = list(layer_lengths.get("mlp") or seq)
    full = int(round(seq[0] - kept_stage1 + float(layer_lengths.get("visual_in") or 256)))
    got = openvla_analytic_flops(model, at_depth(seq, depth), at_depth(kv, depth), at_depth(mlp, depth))
    return 100.0 * got.total / openvla_analytic_flops(model, [full] * depth).total


def openvla_counted_flops(model: nn.Module, seq_len_per_layer: list[int], steps: int | None = None) -> StageFlops:
    """The same query counted by ``FlopCounterMode`` on the meta device (no compression:
    each prefill layer at its length with SDPA's causal path, each decode step through the
    decoder layer with a cache of that layer's prefill keys)."""
    from team_vla.models.prismatic.backbone import rope_cos_sin

    cfg = model.config
    text = cfg.text
    steps = cfg.action_dim if steps is None else steps
    device, dtype = torch.device("meta"), torch.float32
    d, size = text.hidden_size, model.vision_backbone.image_size
    patches = cfg.num_images * model.vision_backbone.patches_per_image
    flops = StageFlops(
        vision=count_flops(model.vision_backbone, torch.empty(1, 6 * cfg.num_images, size, size, device=device)),
        projector=count_flops(model.projector, torch.empty(1, patches, model.vision_backbone.embed_dim, device=device)),
        head=steps * count_flops(model.language_model.lm_head, torch.empty(1, d, device=device)),
    )
    layer = model.language_model.model.layers[0]
    per_length: dict[int, float] = {}
    for n in seq_len_per_layer:
        if n not in per_length:
            x = torch.empty(1, n, d, device=device, dtype=dtype)
            cos, sin = rope_cos_sin(torch.arange(n, device=device)[None], text.head_dim, text.rope_theta, dtype)
            per_length[n] = count_flops(layer, x, cos, sin, (None, None))
        flops.backbone_layers.append(per_length[n])
    kv = text.num_key_value_heads
    per_keys: dict[int, float] = {}
    for row in _decode_keys(list(seq_len_per_layer), steps):
        for k in row:
            if k in per_keys:  # every layer has the same shape: count each key count once
                flops.decode += per_keys[k]
                continue
            cached = torch.empty(1, kv, k - 1, text.head_dim, device=device, dtype=dtype)

            def with_cache(key: torch.Tensor, value: torch.Tensor, cached: torch.Tensor = cached) -> tuple:
                valid = torch.ones(1, cached.shape[2] + 1, dtype=torch.bool, device=device)
                return torch.cat([cached, key], 2), torch.cat([cached, value], 2), valid

            x = torch.empty(1, 1, d, device=device, dtype=dtype)
            cos, sin = rope_cos_sin(torch.zeros(1, 1, dtype=torch.long, device=device), text.head_dim, text.rope_theta, dtype)
            counter_input = (x, cos, sin, (None, None))
            per_keys[k] = _count_decode(layer, counter_input, with_cache)
            flops.decode += per_keys[k]
    return flops


def _count_decode(layer: nn.Module, inputs: tuple, hook: Any) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        x, _ = layer.attention_residual(*inputs, kv_hook=hook, key_masks=lambda valid: (None, None))
        layer.mlp_residual(x)
    return float(counter.get_total_flops())
