"""FLOPs of one SmolVLA query (``sample_actions``), per stage, at given token counts.

Two independent counts that must agree (as :mod:`team_vla.flops.pi0` for pi0):
:func:`smolvla_analytic_flops` from closed forms (matmuls only, 2 FLOPs per multiply-add),
and :func:`smolvla_counted_flops`, ``FlopCounterMode`` over the model's own forward code on
the **meta** device. What one query computes (``docs/smolvla.md``):

* ``vision``: the SigLIP tower on each valid camera (patch conv + every block at 1024 patches);
* ``projector``: the connector's projection (64 superpatches x 16 D -> width) per camera;
* ``proprio``: ``state_proj`` (the state token);
* ``backbone_layers``: each kept text layer at the tokens entering it (its K/V only where its
  MLP did not run: the **last** layer, whose output SmolVLA never reads, and ``skip_layers``);
* ``head``: the expert: the cross-attention layers' ``k_proj``/``v_proj`` of their prefix
  layer's K/V, **once per chunk** (LeRobot recomputes them at every step: same values), then
  ``num_steps`` denoising steps: action-time MLP, each expert layer (self layers: queries over
  ``[prefix keys ; 50 action keys]``; cross layers: over the prefix keys), ``action_out_proj``.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn

from team_vla.flops.stages import StageFlops, count_flops, per_sample, prefix_layer_lengths, siglip_tower_flops

__all__ = ["smolvla_analytic_flops", "smolvla_counted_flops", "smolvla_meta_model", "smolvla_trace_flops", "is_smolvla"]


def is_smolvla(model: Any) -> bool:
    return type(getattr(model, "config", None)).__name__ == "SmolVLAConfig"


def smolvla_meta_model(config: Any = None) -> nn.Module:
    """SmolVLA on the meta device (no memory; the full size by default)."""
    from team_vla.models.smolvla import SmolVLA, SmolVLAConfig

    with torch.device("meta"):
        return SmolVLA(config if config is not None else SmolVLAConfig.full())


def _decoder_layer(width: int, g: Any, mlp_dim: int, n: int, keys: int, n_mlp: int, own_kv: bool, kv_only: bool = False) -> float:
    """One Llama layer of ``width`` with ``g``'s heads: ``n`` queries over ``keys`` keys."""
    inner, kv = g.num_heads * g.head_dim, g.num_kv_heads * g.head_dim
    kv_proj = 2.0 * n * 2 * width * kv if own_kv else 0.0
    if kv_only:
        return kv_proj
    return kv_proj + 2.0 * n * 2 * width * inner + 4.0 * n * keys * inner + 2.0 * n_mlp * 3 * width * mlp_dim


def _expert_step(cfg: Any, keys: list[int]) -> float:
    e, a, n = cfg.expert_width, cfg.max_action_dim, cfg.chunk_size
    g, x = cfg.text, cfg.expert
    flops = 2.0 * n * a * e + 2.0 * n * (2 * e) * e + 2.0 * n * e * e + 2.0 * n * e * a  # in, mlp_in/out, out
    for i, k in enumerate(keys):
        cross = cfg.is_cross_layer(i)
        flops += _decoder_layer(e, g, x.mlp_dim, n, k if cross else k + n, n, own_kv=not cross)
    return flops


def smolvla_analytic_flops(
    config: Any, views: int, seq_len_per_layer: list[int], kv_len_per_layer: list[int] | None = None,
    mlp_len_per_layer: list[int] | None = None, num_steps: int | None = None, towers: Any = None,
) -> StageFlops:
    """Per-stage FLOPs of one sample with ``views`` valid cameras and the given prefix tokens
    entering each layer (``kv_len_per_layer``: keys each layer ended with, which its expert
    layer reads; ``mlp_len_per_layer``: tokens each MLP ran on, 0 = K/V only; None = the last
    layer K/V only, every other layer full)."""
    keys, mlps = prefix_layer_lengths(config.num_vlm_layers, views, config.num_views, seq_len_per_layer,
                                      kv_len_per_layer, mlp_len_per_layer)
    steps = config.num_steps if num_steps is None else num_steps
    t, x = config.text, config.expert
    vkv, ekv = t.num_kv_heads * t.head_dim, x.num_kv_heads * x.head_dim
    cross = sum(2.0 * 2 * k * vkv * ekv for i, k in enumerate(keys) if config.is_cross_layer(i))
    return StageFlops(
        vision=views * siglip_tower_flops(config.vision, towers),
        projector=views * 2.0 * config.tokens_per_camera * config.vision.hidden_size * config.scale_factor**2 * t.width,
        proprio=2.0 * config.max_state_dim * t.width,
        backbone_layers=[_decoder_layer(t.width, t, t.mlp_dim, n, n, m, True, kv_only=m == 0)
                         for n, m in zip(seq_len_per_layer, mlps)],
        head=cross + steps * _expert_step(config, keys),
    )


def smolvla_trace_flops(
    model: Any, seq_len_per_layer: list[list[int]] | list[int], sample: int = 0,
    kv_len_per_layer: list[list[int]] | list[int] | None = None, mlp_len_per_layer: list[list[int]] | list[int] | None = None,
    views: int = 2,
) -> StageFlops:
    """:func:`smolvla_analytic_flops` from a query's recorded trace (``model.last_stats``)."""
    def one(rows: Any, what: str) -> list[int] | None:
        return per_sample(rows, sample, what) if rows else None

    lengths = one(seq_len_per_layer, "sequence lengths")
    if lengths is None:
        raise ValueError(f"seq_len_per_layer needs {model.config.num_vlm_layers} entries (one per layer), got 0")
    return smolvla_analytic_flops(model.config, views, lengths, one(kv_len_per_layer, "key counts"),
                                  one(mlp_len_per_layer, "MLP token counts"), towers=getattr(model, "tower_method", None))


def _count(fn: Any, *args: Any, **kwargs: Any) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        fn(*args, **kwargs)
    return float(counter.get_total_flops())


def smolvla_counted_flops(model: nn.Module, views: int, seq_len_per_layer: list[int],
                          mlp_len_per_layer: list[int] | None = None) -> StageFlops:
    """The same stages counted by ``FlopCounterMode`` running the model's own code on ``model``
    (built on meta): the tower and the connector on ``views`` images, ``state_proj``, each
    prefix layer through ``PrefixLlama.forward`` (a one-layer view of it: K/V only where the
    MLP count is 0), the cross K/V once and one real ``denoise_step`` over a prefix cache of
    those lengths, times ``num_steps`` (every step has the same shapes)."""
    from team_vla.compress import Compressor, SequenceState
    from team_vla.compress.layout import Role, Segment, TokenLayout
    from team_vla.models.pi0.gemma import PrefixKV
    from team_vla.models.smolvla.model import SmolPrefixCache

    cfg = model.config  # type: ignore[attr-defined]
    meta, f32 = torch.device("meta"), torch.float32
    s, t = cfg.vision.image_size, cfg.text
    flops = StageFlops(
        vision=count_flops(model.vision, torch.empty(views, 3, s, s, device=meta)) if views else 0.0,  # type: ignore[attr-defined]
        projector=count_flops(model.connector, torch.empty(views, cfg.vision.num_patches, cfg.vision.hidden_size, device=meta))  # type: ignore[attr-defined]
        if views else 0.0,
        proprio=count_flops(model.model.state_proj, torch.empty(1, cfg.max_state_dim, device=meta)),  # type: ignore[attr-defined]
    )
    mlps = list(mlp_len_per_layer) if mlp_len_per_layer is not None else [*seq_len_per_layer[:-1], 0]
    prefix = model.prefix_lm  # type: ignore[attr-defined]
    per_shape: dict[tuple[int, int], float] = {}
    for i, (n, m) in enumerate(zip(seq_len_per_layer, mlps)):
        if (n, m) in per_shape:  # every prefix layer has the same shape: count each (length, MLP) once
            flops.backbone_layers.append(per_shape[n, m])
            continue
        if m not in (0, n):
            raise ValueError("the counted model runs each MLP on all its tokens or none (ToMe's partial MLP: analytic only)")
        one = copy.copy(prefix)  # a one-layer view sharing the weights (its own module table)
        one._modules = {**prefix._modules, "layers": nn.ModuleList([prefix.layers[i]])}
        layout = TokenLayout.from_segments([[Segment(Role.INSTRUCTION, n - 1), Segment(Role.PROPRIO, 1)]], cfg.grid, device=meta)
        state = SequenceState(torch.empty(1, n, t.width, device=meta), torch.arange(n, device=meta)[None], layout)
        per_shape[n, m] = _count(one, state, Compressor(), need_hidden=m > 0)
        flops.backbone_layers.append(per_shape[n, m])
    kv = [PrefixKV(torch.empty(1, t.num_kv_heads, n, t.head_dim, device=meta), torch.empty(1, t.num_kv_heads, n, t.head_dim, device=meta),
                   torch.ones(1, n, dtype=torch.bool, device=meta)) for n in seq_len_per_layer]
    counter_cross: list[Any] = []
    flops.head = _count(lambda: counter_cross.append(model.expert.cross_kv(kv)))  # type: ignore[attr-defined]
    cache = SmolPrefixCache(kv, counter_cross[0], torch.zeros(1, dtype=torch.long, device=meta), None, None, None, None)  # type: ignore[arg-type]
    x_t = torch.empty(1, cfg.chunk_size, cfg.max_action_dim, device=meta)
    time = torch.empty(1, device=meta)
    flops.head += cfg.num_steps * _count(model.denoise_step, cache, x_t, time)  # every step has the same shape
    return flops
