"""FLOPs of one pi0 / pi0.5 query (``sample_actions``), per stage, at given token counts.

Two independent counts that must agree (as :mod:`team_vla.flops.oft` for OpenVLA-OFT):
:func:`pi0_analytic_flops` from closed forms (matmuls only, 2 FLOPs per multiply-add), and
:func:`pi0_counted_flops`, ``FlopCounterMode`` over the model's own modules on the **meta**
device. What one query computes (``docs/pi0.md``):

* ``vision``: SigLIP on each valid view (patch embedding + every layer), ``projector``;
* ``backbone_layers``: the PaliGemma prefix layer by layer at the tokens entering it. A
  layer whose MLP did not run (``mlp_len`` 0: the **last** layer, which only computes the
  K/V the expert reads, and a method's ``skip_layers``) costs its K/V projections only;
  ToMe's merge before the MLP prices the MLP at ``mlp_len``;
* ``head``: the ``num_steps`` expert steps: suffix embedding (pi0: ``state_proj`` and the
  action-time MLP; pi0.5: the time MLP and every adaRMS ``dense``), each expert layer with its
  queries attending to ``[the prefix keys of that layer ; the suffix]`` (the compressed
  prefix), and ``action_out_proj`` on the action tokens.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from team_vla.flops.stages import StageFlops, count_flops, per_sample, prefix_layer_lengths, siglip_tower_flops

__all__ = ["pi0_analytic_flops", "pi0_counted_flops", "pi0_trace_flops", "pi0_meta_model", "is_pi0"]


def is_pi0(model: Any) -> bool:
    """True for a pi0 / pi0.5 model (its config has the two Gemmas)."""
    return hasattr(getattr(model, "config", None), "vlm")


def pi0_meta_model(config: Any) -> nn.Module:
    """pi0 / pi0.5 on the meta device (no memory), for counting and pricing."""
    from team_vla.models.pi0 import Pi0

    with torch.device("meta"):
        return Pi0(config)


def _gemma_layer(g: Any, n: int, keys: int, n_mlp: int, kv_only: bool) -> float:
    """One Gemma layer: ``n`` queries over ``keys`` keys, the MLP on ``n_mlp`` tokens; K/V only if ``kv_only``."""
    inner, kv = g.num_heads * g.head_dim, g.num_kv_heads * g.head_dim
    kv_proj = 2.0 * n * 2 * g.width * kv
    if kv_only:
        return kv_proj
    q_o = 2.0 * n * 2 * g.width * inner
    attn = 4.0 * n * keys * inner
    mlp = 2.0 * n_mlp * 3 * g.width * g.mlp_dim
    return kv_proj + q_o + attn + mlp


def _expert_step(cfg: Any, prefix_keys: list[int]) -> float:
    """One denoising step: suffix embedding, every expert layer, ``action_out_proj``."""
    e, a, h = cfg.expert.width, cfg.action_dim, cfg.action_horizon
    ls = cfg.suffix_len
    flops = 2.0 * h * a * e + 2.0 * h * e * a  # action_in_proj, action_out_proj
    if cfg.is_pi05:
        flops += 2 * 2.0 * e * e  # time_mlp_in / out (one condition per sample)
        flops += (2 * cfg.expert.depth + 1) * 2.0 * e * 3 * e  # every adaRMS dense, the final norm's included
    else:
        flops += 2.0 * a * e + 2.0 * h * (2 * e) * e + 2.0 * h * e * e  # state_proj, action_time_mlp_in / out
    return flops + sum(_gemma_layer(cfg.expert, ls, sp + ls, ls, False) for sp in prefix_keys)


def pi0_analytic_flops(
    config: Any,
    views: int,
    seq_len_per_layer: list[int],
    kv_len_per_layer: list[int] | None = None,
    mlp_len_per_layer: list[int] | None = None,
    num_steps: int | None = None,
    towers: Any = None,
) -> StageFlops:
    """Per-stage FLOPs of one sample with ``views`` valid camera views (SigLIP runs on each,
    at the lengths of ``towers``, a tower method, when given)
    and the given prefix tokens entering each layer (``kv_len_per_layer``: the keys each
    layer ended with, which the expert attends to; ``mlp_len_per_layer``: tokens each MLP ran
    on, 0 = K/V only; None = the last layer K/V only, every other layer full)."""
    keys, mlps = prefix_layer_lengths(config.vlm.depth, views, config.num_views, seq_len_per_layer, kv_len_per_layer,
                                      mlp_len_per_layer)
    steps = config.num_steps if num_steps is None else num_steps
    p = config.vision.num_patches
    return StageFlops(
        vision=views * siglip_tower_flops(config.vision, towers),
        projector=views * 2.0 * p * config.vision.hidden_size * config.vlm.width,
        backbone_layers=[_gemma_layer(config.vlm, n, n, m, m == 0) for n, m in zip(seq_len_per_layer, mlps)],
        head=steps * _expert_step(config, keys),
    )


def pi0_trace_flops(
    model: Any,
    seq_len_per_layer: list[list[int]] | list[int],
    sample: int = 0,
    kv_len_per_layer: list[list[int]] | list[int] | None = None,
    mlp_len_per_layer: list[list[int]] | list[int] | None = None,
    views: int = 2,
) -> StageFlops:
    """:func:`pi0_analytic_flops` from a query's recorded trace (``model.last_stats``:
    ``[layer][sample]`` or one sample's list); ``views`` = valid camera views (LIBERO: 2)."""
    def one(rows: Any, what: str) -> list[int] | None:
        return per_sample(rows, sample, what) if rows else None

    lengths = one(seq_len_per_layer, "sequence lengths")
    if lengths is None:
        raise ValueError(f"seq_len_per_layer needs {model.config.vlm.depth} entries (one per layer), got 0")
    return pi0_analytic_flops(model.config, views, lengths, one(kv_len_per_layer, "key counts"),
                              one(mlp_len_per_layer, "MLP token counts"), towers=getattr(model, "tower_method", None))


def pi0_counted_flops(
    model: nn.Module, views: int, seq_len_per_layer: list[int], mlp_len_per_layer: list[int] | None = None,
) -> StageFlops:
    """The same stages counted by ``FlopCounterMode`` on ``model`` (built on meta): SigLIP and
    the projector on ``views`` images, each prefix layer's own modules at its length (its K/V
    only where ``mlp_len`` is 0), and ``num_steps`` real ``denoise_step`` calls over a prefix
    cache of those lengths."""
    from team_vla.models.pi0.gemma import PrefixKV, attend, rope_cos_sin
    from team_vla.models.pi0.model import PrefixCache

    cfg = model.config  # type: ignore[attr-defined]
    meta, f32 = torch.device("meta"), torch.float32
    s, g = cfg.vision.image_size, cfg.vlm
    images = torch.empty(views, 3, s, s, device=meta, dtype=f32)
    feats = torch.empty(views, cfg.vision.num_patches, cfg.vision.hidden_size, device=meta, dtype=f32)
    flops = StageFlops(vision=count_flops(model.vision, images) if views else 0.0,  # type: ignore[attr-defined]
                       projector=count_flops(model.projector, feats) if views else 0.0)  # type: ignore[attr-defined]
    mlps = list(mlp_len_per_layer) if mlp_len_per_layer is not None else [*seq_len_per_layer[:-1], 0]
    layer = model.prefix_lm.layers[0]  # type: ignore[attr-defined]

    def prefix_layer(x: torch.Tensor, n_mlp: int) -> None:
        pos = torch.arange(x.shape[1], device=meta)[None]
        cos, sin = rope_cos_sin(pos, g.head_dim, g.rope_theta, f32)
        h, _ = layer.input_layernorm(x)
        k, v = layer.self_attn.kv(h, cos, sin)
        if n_mlp == 0:
            return
        out, _ = attend(layer.self_attn.queries(h, cos, sin), k, v, None)
        y = layer.self_attn.output(out)
        layer.mlp(layer.post_attention_layernorm(y[:, :n_mlp])[0])

    per_shape: dict[tuple[int, int], float] = {}
    for n, m in zip(seq_len_per_layer, mlps):
        if (n, m) not in per_shape:  # every layer has the same shape: count each (length, MLP tokens) once
            per_shape[n, m] = _count(prefix_layer, torch.empty(1, n, g.width, device=meta), m)
        flops.backbone_layers.append(per_shape[n, m])
    kv = [PrefixKV(torch.empty(1, g.num_kv_heads, n, g.head_dim, device=meta),
                   torch.empty(1, g.num_kv_heads, n, g.head_dim, device=meta),
                   torch.ones(1, n, dtype=torch.bool, device=meta)) for n in seq_len_per_layer]
    cache = PrefixCache(kv, torch.zeros(1, dtype=torch.long, device=meta), None, None, None, None)  # type: ignore[arg-type]
    state = torch.empty(1, cfg.action_dim, device=meta)
    x_t = torch.empty(1, cfg.action_horizon, cfg.action_dim, device=meta)
    t = torch.empty(1, device=meta)
    flops.head = cfg.num_steps * _count(model.denoise_step, cache, state, x_t, t)  # type: ignore[attr-defined]
    return flops


def _count(fn: Any, *args: Any) -> float:
    """FLOPs of ``fn(*args)`` (a function, not a module: ``count_flops`` calls modules)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        fn(*args)
    return float(counter.get_total_flops())
