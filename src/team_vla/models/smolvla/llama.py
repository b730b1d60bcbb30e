"""SmolVLA's two Llama stacks: the SmolVLM2 text prefix (a compressor loop) and the action
expert that reads it, cross- and self-attention interleaved.

The maths as LeRobot 0.6.1 runs it (``smolvlm_with_expert.py``, ``smolvla.md`` section 2):

* Llama RMSNorm ``w * x / rms(x)`` (float32 inside, eps 1e-5), SiLU-gated MLP, grouped-query
  attention (15 query / 5 K/V heads of 64 in both stacks), ``head_dim ** -0.5``, float32
  softmax; RoPE with base 10000 (LeRobot's own ``apply_rope``, angles ``pos / 10000^(2i/d)``
  in float32, half-split rotation), not the text config's 100000.
* Prefix: image and text tokens attend to each other (valid keys), not to the state token;
  the state token attends to everything (``make_att_2d_masks`` with ar mask ``0...0 1``).
  Here that rule is read from the layout (the state token is ``Role.PROPRIO``), so it holds
  whatever a method removed or merged.
* Expert layer i reads prefix layer i. Even i: self-attention, keys/values
  ``[prefix K/V ; own K/V]``, RoPE at ``valid prefix count + 0..49``, causal among actions.
  Odd i: cross-attention, keys/values = the expert's ``k_proj``/``v_proj`` (320 -> 320) of
  the prefix layer's post-RoPE keys and values, queries RoPE'd at ``0..49``. Those
  projections do not depend on the denoising step: computed once per chunk
  (:meth:`ExpertLlama.cross_kv`) where LeRobot recomputes them at each of the 10 steps
  (same values: one linear map of the same tensors).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from team_vla.compress.base import CompressionStats, Compressor, SequenceState
from team_vla.compress.layout import Role, TokenLayout
from team_vla.compress.loop import WhenReplaced, before_mlp, layer_lengths, run_layers
from team_vla.models.pi0.gemma import PrefixKV, apply_rope, attend, prefix_span, record_prefix_lengths
from team_vla.models.prismatic.backbone import RMSNorm as LlamaRMSNorm  # w * x / rms(x), float32 inside
from team_vla.models.smolvla.config import DecoderConfig

__all__ = ["LlamaRMSNorm", "LlamaLayer", "PrefixLlama", "ExpertLlama", "CrossKV", "rope_cos_sin", "prefix_mask"]


def rope_cos_sin(position_ids: Tensor, head_dim: int, theta: float, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """(B, S) positions -> cos, sin (B, S, head_dim) as LeRobot's ``apply_rope`` computes the
    angles: ``pos / theta ** (2 i / head_dim)`` in float32 (a division, not pi0's product)."""
    half = head_dim // 2
    exponents = (2.0 / head_dim) * torch.arange(half, dtype=torch.float32, device=position_ids.device)
    timescale = theta**exponents
    radians = position_ids[..., None].to(torch.float32) / timescale[None, None, :]
    emb = torch.cat([radians, radians], dim=-1)
    return emb.cos().to(dtype), emb.sin().to(dtype)


class LlamaAttention(nn.Module):
    """q/k/v/o projections; ``kv_in`` is the K/V projections' input width (the expert's
    cross-attention layers project the prefix's K/V, 320 wide, not its own hidden state)."""

    def __init__(self, width: int, num_heads: int, num_kv_heads: int, head_dim: int, kv_in: int | None = None) -> None:
        super().__init__()
        self.num_heads, self.num_kv_heads, self.head_dim = num_heads, num_kv_heads, head_dim
        self.q_proj = nn.Linear(width, num_heads * head_dim, bias=False)
        self.k_proj = nn.Linear(kv_in or width, num_kv_heads * head_dim, bias=False)
        self.v_proj = nn.Linear(kv_in or width, num_kv_heads * head_dim, bias=False)
        self.o_proj = nn.Linear(num_heads * head_dim, width, bias=False)

    def _heads(self, x: Tensor, heads: int) -> Tensor:
        b, s, _ = x.shape
        return x.view(b, s, heads, self.head_dim).transpose(1, 2)

    def queries(self, x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        return apply_rope(self._heads(self.q_proj(x), self.num_heads), cos, sin)

    def kv(self, x: Tensor, cos: Tensor, sin: Tensor) -> tuple[Tensor, Tensor]:
        """Keys (after RoPE) and values (B, Hkv, S, hd) of this stack's own tokens."""
        k = self._heads(self.k_proj(x), self.num_kv_heads)
        return apply_rope(k, cos, sin), self._heads(self.v_proj(x), self.num_kv_heads)

    def project_kv(self, key: Tensor, value: Tensor) -> tuple[Tensor, Tensor]:
        """Cross-attention K/V: ``k_proj``/``v_proj`` of another stack's (B, Hkv', S, hd') K/V,
        heads flattened head-major as LeRobot's ``reshape(B, S, -1)``; no second RoPE."""

        def flat(t: Tensor) -> Tensor:
            b, h, s, d = t.shape
            return t.transpose(1, 2).reshape(b, s, h * d).to(self.k_proj.weight.dtype)

        return self._heads(self.k_proj(flat(key)), self.num_kv_heads), self._heads(self.v_proj(flat(value)), self.num_kv_heads)

    def output(self, attn: Tensor) -> Tensor:
        b, _, s, _ = attn.shape
        return self.o_proj(attn.transpose(1, 2).reshape(b, s, self.num_heads * self.head_dim))


class LlamaMLP(nn.Module):
    """``down(silu(gate(x)) * up(x))``."""

    def __init__(self, width: int, mlp_dim: int) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(width, mlp_dim, bias=False)
        self.up_proj = nn.Linear(width, mlp_dim, bias=False)
        self.down_proj = nn.Linear(mlp_dim, width, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class LlamaLayer(nn.Module):
    """Pre-norm decoder layer. The expert keeps the VLM's heads, so its q/o projections map
    its ``width`` (720) to ``num_heads * head_dim`` (960) and back."""

    def __init__(self, cfg: DecoderConfig, kv_in: int | None = None) -> None:
        super().__init__()
        self.self_attn = LlamaAttention(cfg.width, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim, kv_in)
        self.mlp = LlamaMLP(cfg.width, cfg.mlp_dim)
        self.input_layernorm = LlamaRMSNorm(cfg.width, cfg.rms_norm_eps)
        self.post_attention_layernorm = LlamaRMSNorm(cfg.width, cfg.rms_norm_eps)


def prefix_mask(layout: TokenLayout, bias: Tensor | None, dtype: torch.dtype) -> Tensor:
    """(B, 1, S, S) attention mask of the prefix: valid keys, and the state token (``PROPRIO``)
    visible only to itself (LeRobot's ar mask ``0...0 1``). Bool, or additive float when the
    state carries a per-key bias (ToMe's log-size)."""
    state_key = layout.mask(Role.PROPRIO)
    sees = layout.valid[:, None, :] & ~(state_key[:, None, :] & ~state_key[:, :, None])
    sees = sees[:, None]
    if bias is None:
        return sees
    additive = bias.to(dtype)[:, None, None, :].expand(sees.shape).clone()
    return additive.masked_fill_(~sees, torch.finfo(dtype).min)


#: a hook-free run of prefix layers on plain tensors: (hidden, cos, sin, mask) -> (hidden,
#: per-layer (key, value)); the prefix's last layer computes its K/V only
SpanFunction = Callable[[Tensor, Tensor, Tensor, Tensor], "tuple[Tensor, tuple[tuple[Tensor, Tensor], ...]]"]


class PrefixLlama(nn.Module):
    """SmolVLM2's ``text_model``: embeddings, the kept layers, final norm (LeRobot's names)."""

    #: every prefix layer's K/V leave the prefix (the action expert reads them)
    keeps_kv = True
    #: set by ``team_vla.compile``: ``(start, end, batch, width, keep_kv) -> graph | None``
    span_runner: Callable[[int, int, int, int, bool], "SpanFunction | None"] | None = None

    def __init__(self, cfg: DecoderConfig, num_layers: int, rope_theta: float) -> None:
        super().__init__()
        self.cfg, self.rope_theta = cfg, rope_theta
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.width)
        self.layers = nn.ModuleList([LlamaLayer(cfg) for _ in range(num_layers)])
        self.norm = LlamaRMSNorm(cfg.width, cfg.rms_norm_eps)

    def forward(
        self, state: SequenceState, compressor: Compressor, need_hidden: bool = False,
        layer_stats: CompressionStats | None = None,
    ) -> tuple[SequenceState, list[PrefixKV]]:
        """Every layer under the compressor's hooks; the final state and each layer's K/V.

        The last layer computes its K/V only unless ``need_hidden`` (or the method wants its
        attention): its MLP, ``o_proj`` and the final norm feed nothing SmolVLA reads.
        """
        cfg = self.cfg
        dtype = state.hidden.dtype
        rope = WhenReplaced(lambda pos: rope_cos_sin(pos, cfg.head_dim, self.rope_theta, dtype))
        masks = WhenReplaced(lambda layout, bias: prefix_mask(layout, bias, dtype))
        valid = WhenReplaced(lambda layout: layout.valid)
        kv: list[PrefixKV] = []
        last = len(self.layers) - 1

        def step(i: int, state: SequenceState, want: bool) -> tuple[SequenceState, Tensor | None, bool]:
            layer = self.layers[i]
            lengths = layer_lengths(state.layout)
            no_mlp = i in compressor.skip_layers or (i == last and not (need_hidden or want))
            record_prefix_lengths(compressor, lengths, [0] * state.layout.batch_size if no_mlp else None)
            cos, sin = rope(state.position_ids)
            bias = state.attention_bias
            x = state.hidden
            h = layer.input_layernorm(x)
            k, v = layer.self_attn.kv(h, cos, sin)
            if i in compressor.kv_layers:
                k, v = _checked_kv(compressor, compressor.transform_kv(i, k, v, state), k, v)
            kv.append(PrefixKV(k, v, valid(state.layout), bias))
            if i in compressor.skip_layers:
                return state, None, False
            if i == last and not (need_hidden or want):
                return state, None, True
            out, probs = attend(layer.self_attn.queries(h, cos, sin), k, v, masks(state.layout, bias), want)
            state = before_mlp(compressor, i, replace(state, hidden=x + layer.self_attn.output(out)), lengths)
            x = state.hidden
            x = x + layer.mlp(layer.post_attention_layernorm(x))
            return replace(state, hidden=x), probs, False

        runner = self.span_runner
        span = None if runner is None else prefix_span(runner, need_hidden, last, compressor, rope, masks, valid, kv)
        state = run_layers(state, compressor, len(self.layers), step, layer_stats, "prefix", span)
        if need_hidden:
            state = replace(state, hidden=self.norm(state.hidden))
        return state, kv

    def span_example(self, width: int, batch: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Inputs of :meth:`span_function` at ``width`` (zeros, positions 0..width-1, the last
        token the state): what ``model.warmup`` compiles each run at."""
        cfg, weight = self.cfg, self.embed_tokens.weight
        hidden = torch.zeros(batch, width, cfg.width, dtype=weight.dtype, device=weight.device)
        positions = torch.arange(width, device=weight.device).expand(batch, width)
        cos, sin = rope_cos_sin(positions, cfg.head_dim, self.rope_theta, weight.dtype)
        roles = torch.full((batch, width), int(Role.INSTRUCTION), dtype=torch.long, device=weight.device)
        roles[:, -1] = int(Role.PROPRIO)
        state_key = roles == int(Role.PROPRIO)
        mask = ~(state_key[:, None, :] & ~state_key[:, :, None])
        return hidden, cos, sin, mask[:, None]

    def span_function(self, start: int, end: int, keep_kv: bool = True) -> SpanFunction:
        """Layers ``start..end-1`` on plain tensors, what a compiled forward traces as one graph;
        the prefix's last layer computes its K/V only (as the eager loop). ``keep_kv`` is the
        common signature's: the prefix always keeps them."""
        layers = list(self.layers[start:end])
        last = len(self.layers) - 1

        def run(hidden: Tensor, cos: Tensor, sin: Tensor, mask: Tensor) -> tuple[Tensor, tuple[tuple[Tensor, Tensor], ...]]:
            kvs: list[tuple[Tensor, Tensor]] = []
            for i, layer in zip(range(start, end), layers):
                h = layer.input_layernorm(hidden)
                k, v = layer.self_attn.kv(h, cos, sin)
                kvs.append((k, v))
                if i == last:
                    break
                out, _ = attend(layer.self_attn.queries(h, cos, sin), k, v, mask)
                hidden = hidden + layer.self_attn.output(out)
                hidden = hidden + layer.mlp(layer.post_attention_layernorm(hidden))
            return hidden, tuple(kvs)

        return run


def _checked_kv(compressor: Compressor, out: tuple[Tensor, ...], k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
    """A method's ``transform_kv`` result: same shapes, never an extended key set."""
    if len(out) != 2:
        raise ValueError(
            f"method {compressor.name!r} returns an extended key set from transform_kv (KV reuse), which SmolVLA's "
            "prefix does not support (the action expert reads each layer's K/V)"
        )
    k2, v2 = out
    if k2.shape != k.shape or v2.shape != v.shape:
        raise ValueError(f"transform_kv must keep key/value shapes {tuple(k.shape)}, got {tuple(k2.shape)}/{tuple(v2.shape)}")
    return k2, v2


@dataclass
class CrossKV:
    """Expert keys/values of one cross-attention layer (the prefix K/V projected), once a chunk."""

    key: Tensor  # (B, Hkv, S_l, hd)
    value: Tensor


def _key_bias_mask(valid: Tensor, bias: Tensor | None, rows: int, extra: Tensor | None, dtype: torch.dtype) -> Tensor:
    """(B, 1, rows, S_l [+ extra]) mask over ``[prefix keys | extra (rows x n) bool]``."""
    b, s = valid.shape
    mask = valid[:, None, :].expand(b, rows, s)
    if extra is not None:
        mask = torch.cat([mask, extra.expand(b, -1, -1)], dim=2)
    mask = mask[:, None]
    if bias is None:
        return mask
    full = bias if extra is None else torch.cat([bias, bias.new_zeros(b, extra.shape[-1])], dim=1)
    additive = full.to(dtype)[:, None, None, :].expand(mask.shape).clone()
    return additive.masked_fill_(~mask, torch.finfo(dtype).min)


class ExpertLlama(nn.Module):
    """The action expert (``lm_expert``): layers and final norm, no embeddings."""

    def __init__(self, cfg: DecoderConfig, vlm: DecoderConfig, every_n: int, rope_theta: float) -> None:
        super().__init__()
        self.cfg, self.every_n, self.rope_theta = cfg, every_n, rope_theta
        vlm_kv = vlm.num_kv_heads * vlm.head_dim
        self.layers = nn.ModuleList(
            [LlamaLayer(cfg, kv_in=vlm_kv if i % every_n else None) for i in range(cfg.depth)]
        )
        self.norm = LlamaRMSNorm(cfg.width, cfg.rms_norm_eps)

    def is_cross(self, layer: int) -> bool:
        return layer % self.every_n != 0

    def cross_kv(self, prefix: list[PrefixKV]) -> list[CrossKV | None]:
        """The cross-attention layers' K/V from their prefix layers' K/V (None at self layers)."""
        if len(prefix) != len(self.layers):
            raise ValueError(f"the expert has {len(self.layers)} layers but got K/V of {len(prefix)} prefix layers")
        out: list[CrossKV | None] = []
        for i, (layer, pkv) in enumerate(zip(self.layers, prefix)):
            out.append(CrossKV(*layer.self_attn.project_kv(pkv.key, pkv.value)) if self.is_cross(i) else None)
        return out

    def forward(self, x: Tensor, position_ids: Tensor, prefix: list[PrefixKV], cross: list[CrossKV | None]) -> Tensor:
        """Action tokens (B, L, width) through every layer; the final-norm output."""
        cfg = self.cfg
        dtype = self.layers[0].self_attn.q_proj.weight.dtype
        x = x.to(dtype)
        b, n = x.shape[:2]
        cos, sin = rope_cos_sin(position_ids, cfg.head_dim, self.rope_theta, dtype)
        local = torch.arange(n, device=x.device).expand(b, n)
        cos0, sin0 = rope_cos_sin(local, cfg.head_dim, self.rope_theta, dtype)
        causal = torch.ones(n, n, dtype=torch.bool, device=x.device).tril()[None]
        # layers whose prefix keys are the same tensors share their masks; compared by
        # identity, not id() (a compiled step would guard on the ids and recompile every call)
        seen: tuple[Tensor, Tensor | None] | None = None
        masks: dict[bool, Tensor] = {}
        for layer, pkv, ckv in zip(self.layers, prefix, cross):
            attn = layer.self_attn
            h = layer.input_layernorm(x)
            if seen is None or pkv.valid is not seen[0] or pkv.bias is not seen[1]:
                masks, seen = {}, (pkv.valid, pkv.bias)
            key = ckv is None
            if key not in masks:
                masks[key] = _key_bias_mask(pkv.valid, pkv.bias, n, causal if key else None, dtype)
            if ckv is None:
                q = attn.queries(h, cos, sin)
                k, v = attn.kv(h, cos, sin)
                k = torch.cat([pkv.key.to(k.dtype), k], dim=2)
                v = torch.cat([pkv.value.to(v.dtype), v], dim=2)
            else:
                q = attn.queries(h, cos0, sin0)
                k, v = ckv.key, ckv.value
            out, _ = attend(q, k, v, masks[key])
            x = x + attn.output(out)
            x = x + layer.mlp(layer.post_attention_layernorm(x))
        return self.norm(x)
