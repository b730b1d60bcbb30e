"""The two Gemma stacks of pi0: the PaliGemma prefix (a compressor loop) and the action expert.

Why our own layers (as for OpenVLA-OFT's Llama): the compressor contract needs hook points
inside attention (keys/values after RoPE, explicit probabilities on chosen layers), the expert
must attend over *another* model's per-layer K/V, and pi0.5 needs adaRMS norms with gated
residuals; stock transformers Gemma has none of these without openpi's patched files.

The maths, as openpi's patched ``modeling_gemma`` runs it (golden README):

* RMSNorm: ``x * rsqrt(mean(x^2) + eps)`` in float32, times ``(1 + w)`` in float32, cast back.
  adaRMS (pi0.5 expert): ``dense(cond) -> (scale, shift, gate)``, ``norm(x) * (1 + scale) +
  shift``, and the residual becomes ``x + y * gate``.
* RoPE (base 10000) on queries and keys from float32 angles cast to the activation dtype;
  positions are the *original* ones (``cumsum(pad) - 1``), kept whatever a compressor removes.
* Attention: multi-query (1 K/V head), scale ``head_dim ** -0.5``, float32 softmax; the
  prefix is bidirectional over valid keys; tanh-GELU gated MLP.
* No ``sqrt(width)`` normaliser inside the model (openpi comments it out): the caller scales
  text embeddings, and neither image nor suffix tokens are scaled.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable, Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from team_vla.compress.base import CompressionStats, Compressor, SequenceState
from team_vla.compress.loop import WhenReplaced, before_mlp, layer_lengths, run_layers
from team_vla.models.pi0.config import GemmaConfig

__all__ = [
    "GemmaRMSNorm",
    "rope_cos_sin",
    "apply_rope",
    "GemmaAttention",
    "GemmaMLP",
    "GemmaLayer",
    "PrefixGemma",
    "ExpertGemma",
    "PrefixKV",
    "key_mask",
]


class GemmaRMSNorm(nn.Module):
    """Gemma RMSNorm (``1 + weight``), or adaRMS when ``cond_dim`` is set (weight -> ``dense``)."""

    def __init__(self, dim: int, eps: float, cond_dim: int | None = None) -> None:
        super().__init__()
        self.eps = eps
        if cond_dim is None:
            self.weight = nn.Parameter(torch.zeros(dim))
            self.dense = None
        else:
            self.dense = nn.Linear(cond_dim, 3 * dim)

    def forward(self, x: Tensor, cond: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        dtype = x.dtype
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        if self.dense is None:
            return (h * (1.0 + self.weight.float())).to(dtype), None
        if cond is None:
            raise ValueError("an adaRMS norm needs its condition (the time embedding)")
        mod = self.dense(cond.to(self.dense.weight.dtype))
        if x.dim() == 3:
            mod = mod.unsqueeze(1)
        scale, shift, gate = mod.chunk(3, dim=-1)
        return (h * (1.0 + scale.float()) + shift.float()).to(dtype), gate.to(dtype)


def _residual(x: Tensor, y: Tensor, gate: Tensor | None) -> Tensor:
    return x + y if gate is None else x + y * gate


def rope_cos_sin(position_ids: Tensor, head_dim: int, theta: float, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """(B, S) positions -> cos, sin (B, S, head_dim), angles in float32 (HF Gemma rotary)."""
    exponent = torch.arange(0, head_dim, 2, dtype=torch.int64, device=position_ids.device).float() / head_dim
    inv_freq = 1.0 / (theta**exponent)
    freqs = position_ids.float()[:, :, None] * inv_freq[None, None, :]
    emb = torch.cat([freqs, freqs], dim=-1)
    return emb.cos().to(dtype), emb.sin().to(dtype)


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate (B, H, S, hd) by (B, S, hd) angles (rotate-half convention)."""
    cos, sin = cos.unsqueeze(1), sin.unsqueeze(1)
    half = x.shape[-1] // 2
    rotated = torch.cat([-x[..., half:], x[..., :half]], dim=-1)
    return x * cos + rotated * sin


def attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None, want_probs: bool = False) -> tuple[Tensor, Tensor | None]:
    """(B, H, Sq, hd) queries over (B, Hkv, Sk, hd) keys; ``mask`` broadcast to (B, 1, Sq, Sk):
    bool (True = may attend) or additive float (a per-key bias with the dtype's min on masked keys).

    Every row must have at least one visible key (callers mask keys only, so it does).
    """
    heads = q.shape[1]
    if k.shape[1] != heads:
        k = k.expand(-1, heads, -1, -1) if k.shape[1] == 1 else k.repeat_interleave(heads // k.shape[1], dim=1)
        v = v.expand(-1, heads, -1, -1) if v.shape[1] == 1 else v.repeat_interleave(heads // v.shape[1], dim=1)
    if not want_probs:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask), None
    scores = torch.matmul(q, k.transpose(2, 3)) * (q.shape[-1] ** -0.5)
    if mask is not None and mask.dtype == torch.bool:
        scores = scores.masked_fill(~mask, torch.finfo(scores.dtype).min)
    elif mask is not None:
        scores = scores + mask
    probs = F.softmax(scores, dim=-1, dtype=torch.float32).to(q.dtype)
    return torch.matmul(probs, v), probs


class GemmaAttention(nn.Module):
    def __init__(self, cfg: GemmaConfig) -> None:
        super().__init__()
        self.num_heads, self.num_kv_heads, self.head_dim = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        d, inner = cfg.width, cfg.num_heads * cfg.head_dim
        self.q_proj = nn.Linear(d, inner, bias=False)
        self.k_proj = nn.Linear(d, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.v_proj = nn.Linear(d, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.o_proj = nn.Linear(inner, d, bias=False)

    def kv(self, x: Tensor, cos: Tensor, sin: Tensor) -> tuple[Tensor, Tensor]:
        """Keys (after RoPE) and values, (B, Hkv, S, hd)."""
        b, s, _ = x.shape
        k = self.k_proj(x).view(b, s, self.num_kv_heads, self.head_dim).transpose(1, 2)
        v = self.v_proj(x).view(b, s, self.num_kv_heads, self.head_dim).transpose(1, 2)
        return apply_rope(k, cos, sin), v

    def queries(self, x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        b, s, _ = x.shape
        q = self.q_proj(x).view(b, s, self.num_heads, self.head_dim).transpose(1, 2)
        return apply_rope(q, cos, sin)

    def output(self, attn: Tensor) -> Tensor:
        b, _, s, _ = attn.shape
        return self.o_proj(attn.transpose(1, 2).reshape(b, s, self.num_heads * self.head_dim))


class GemmaMLP(nn.Module):
    """``down(gelu_tanh(gate(x)) * up(x))``."""

    def __init__(self, cfg: GemmaConfig) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(cfg.width, cfg.mlp_dim, bias=False)
        self.up_proj = nn.Linear(cfg.width, cfg.mlp_dim, bias=False)
        self.down_proj = nn.Linear(cfg.mlp_dim, cfg.width, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        x = x.to(self.up_proj.weight.dtype)
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


class GemmaLayer(nn.Module):
    """Pre-norm block; ``cond_dim`` turns both norms into adaRMS (pi0.5 expert)."""

    def __init__(self, cfg: GemmaConfig, cond_dim: int | None = None) -> None:
        super().__init__()
        self.self_attn = GemmaAttention(cfg)
        self.mlp = GemmaMLP(cfg)
        self.input_layernorm = GemmaRMSNorm(cfg.width, cfg.rms_norm_eps, cond_dim)
        self.post_attention_layernorm = GemmaRMSNorm(cfg.width, cfg.rms_norm_eps, cond_dim)


@dataclass
class PrefixKV:
    """What the expert reads from one prefix layer: keys (after RoPE), values, valid keys."""

    key: Tensor  # (B, Hkv, S_l, hd)
    value: Tensor  # (B, Hkv, S_l, hd)
    valid: Tensor  # (B, S_l) bool
    bias: Tensor | None = None  # (B, S_l) additive per-key bias (ToMe's log-size), or None


def key_mask(valid: Tensor, bias: Tensor | None, dtype: torch.dtype, padded: bool | None = None) -> Tensor | None:
    """(B, 1, 1, S) mask over keys: None (nothing masked), bool, or additive float with ``bias``.
    ``padded``: whether any key is padding when known on the host; None reads ``valid``."""
    if bias is None:
        padded = padded if padded is not None else not bool(valid.all())
        return valid[:, None, None, :] if padded else None
    additive = bias.to(dtype)[:, None, None, :].clone()
    return additive.masked_fill_(~valid[:, None, None, :], torch.finfo(dtype).min)


#: a hook-free run of prefix layers on plain tensors: (hidden, cos, sin, key mask) -> (hidden,
#: per-layer (key, value)); the last layer of the prefix computes its K/V only
SpanFunction = Callable[[Tensor, Tensor, Tensor, Tensor], "tuple[Tensor, tuple[tuple[Tensor, Tensor], ...]]"]


def span_mask(valid: Tensor, bias: Tensor | None, dtype: torch.dtype) -> Tensor:
    """:func:`key_mask` as a compiled run takes it: always a tensor (one graph per width),
    admitting every key where the eager path passes no mask (the same result)."""
    return key_mask(valid, bias, dtype, padded=True)  # type: ignore[return-value]


def record_prefix_lengths(compressor: Compressor, lengths: Sequence[int] | Tensor, mlp: Sequence[int] | Tensor | None) -> None:
    """A prefix layer's lengths: its tokens are its keys (a prefix never extends its key set);
    ``mlp``: the tokens its MLP ran on when known here (None: ``before_mlp`` records them)."""
    compressor.stats.append_layer("seq_len_per_layer", lengths)
    compressor.stats.append_layer("kv_len_per_layer", lengths)
    if mlp is not None:
        compressor.stats.append_layer("mlp_len_per_layer", mlp)


def prefix_span(
    runner: Callable[[int, int, int, int, bool], "SpanFunction | None"], need_hidden: bool, last: int,
    compressor: Compressor, rope: Callable[[Tensor], tuple[Tensor, Tensor]], mask: Callable[[Any, Any], Tensor],
    valid: Callable[[Any], Tensor], kv: list["PrefixKV"],
) -> Callable[[int, int, SequenceState], SequenceState | None]:
    """The ``run_layers`` span step of a prefix whose every layer's K/V leave it (pi0, SmolVLA):
    layers start..end-1 through the compiled model's graph (None: run them eagerly), each
    layer's lengths recorded and its K/V appended to ``kv`` (the last layer computes K/V only)."""

    def span(start: int, end: int, state: SequenceState) -> SequenceState | None:
        graph = None if need_hidden else runner(start, end, state.hidden.shape[0], state.hidden.shape[1], True)
        if graph is None:
            return None
        cos, sin = rope(state.position_ids)
        bias = state.attention_bias
        hidden, kvs = graph(state.hidden, cos, sin, mask(state.layout, bias))
        lengths = layer_lengths(state.layout)
        for i, (k, v) in zip(range(start, end), kvs):  # no hook inside: every layer sees the same lengths
            record_prefix_lengths(compressor, lengths, [0] * state.layout.batch_size if i == last else lengths)
            kv.append(PrefixKV(k, v, valid(state.layout), bias))
        return replace(state, hidden=hidden)

    return span


class PrefixGemma(nn.Module):
    """PaliGemma's ``language_model``: embeddings, layers, final norm (names as in openpi)."""

    #: set by ``team_vla.compile``: ``(start, end, batch, width, keep_kv) -> graph | None``, the
    #: compiled :meth:`span_function` of a hook-free run of layers (None: run it eagerly)
    span_runner: Callable[[int, int, int, int, bool], "SpanFunction | None"] | None = None
    #: every prefix layer's K/V leave the prefix (the action expert reads them)
    keeps_kv = True

    def __init__(self, cfg: GemmaConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.width)
        self.layers = nn.ModuleList([GemmaLayer(cfg) for _ in range(cfg.depth)])
        self.norm = GemmaRMSNorm(cfg.width, cfg.rms_norm_eps)

    def forward(
        self,
        state: SequenceState,
        compressor: Compressor,
        need_hidden: bool = False,
        layer_stats: CompressionStats | None = None,
    ) -> tuple[SequenceState, list[PrefixKV]]:
        """Run the compressor contract over all layers; return the final state and each layer's K/V.

        Keys are masked, never queries: a padded query attends to the valid keys like any other,
        so no row is empty, and nobody reads it. Only the K/V leave the prefix; unless
        ``need_hidden`` (or the method wants the last layer's attention), the last layer
        computes its K/V only and the final norm is skipped: exact, since pi0 never reads the
        prefix's hidden states (golden README).
        """
        cfg = self.cfg
        dtype = state.hidden.dtype
        rope = WhenReplaced(lambda pos: rope_cos_sin(pos, cfg.head_dim, cfg.rope_theta, dtype))
        masks = WhenReplaced(lambda layout, bias: key_mask(layout.valid, bias, dtype, layout.padded))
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
            h, _ = layer.input_layernorm(x)
            k, v = layer.self_attn.kv(h, cos, sin)
            if i in compressor.kv_layers:
                k, v = _checked_kv(compressor, compressor.transform_kv(i, k, v, state), k, v)
            kv.append(PrefixKV(k, v, valid(state.layout), bias))
            if i in compressor.skip_layers:  # identity on the residual stream; the expert still reads its K/V
                return state, None, False
            if i == last and not (need_hidden or want):
                return state, None, True
            out, probs = attend(layer.self_attn.queries(h, cos, sin), k, v, masks(state.layout, bias), want)
            state = before_mlp(compressor, i, replace(state, hidden=_residual(x, layer.self_attn.output(out), None)),
                               lengths)
            x = state.hidden
            h, _ = layer.post_attention_layernorm(x)
            x = _residual(x, layer.mlp(h), None)
            return replace(state, hidden=x), probs, False

        runner = self.span_runner
        span_masks = WhenReplaced(lambda layout, bias: span_mask(layout.valid, bias, dtype))
        span = None if runner is None else prefix_span(runner, need_hidden, last, compressor, rope, span_masks, valid, kv)
        state = run_layers(state, compressor, len(self.layers), step, layer_stats, "prefix", span)
        if need_hidden:
            state = replace(state, hidden=self.norm(state.hidden)[0])
        return state, kv

    def span_example(self, width: int, batch: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Inputs of :meth:`span_function` at ``width`` (zeros, positions 0..width-1, no padding):
        what ``model.warmup`` compiles each run at."""
        cfg, weight = self.cfg, self.embed_tokens.weight
        hidden = torch.zeros(batch, width, cfg.width, dtype=weight.dtype, device=weight.device)
        positions = torch.arange(width, device=weight.device).expand(batch, width)
        cos, sin = rope_cos_sin(positions, cfg.head_dim, cfg.rope_theta, weight.dtype)
        valid = torch.ones(batch, width, dtype=torch.bool, device=weight.device)
        return hidden, cos, sin, span_mask(valid, None, weight.dtype)

    def span_function(self, start: int, end: int, keep_kv: bool = True) -> SpanFunction:
        """Layers ``start..end-1`` on plain tensors, what a compiled forward traces as one graph:
        ``(hidden (B, S, D), cos, sin, mask) -> (hidden, ((key, value) per layer))``; the
        prefix's last layer computes its K/V only (as the eager loop without ``need_hidden``).
        ``keep_kv`` is accepted for the common signature: the prefix always keeps them."""
        layers = list(self.layers[start:end])
        last = len(self.layers) - 1

        def run(hidden: Tensor, cos: Tensor, sin: Tensor, mask: Tensor) -> tuple[Tensor, tuple[tuple[Tensor, Tensor], ...]]:
            kvs: list[tuple[Tensor, Tensor]] = []
            for i, layer in zip(range(start, end), layers):
                h, _ = layer.input_layernorm(hidden)
                k, v = layer.self_attn.kv(h, cos, sin)
                kvs.append((k, v))
                if i == last:
                    break
                out, _ = attend(layer.self_attn.queries(h, cos, sin), k, v, mask)
                hidden = _residual(hidden, layer.self_attn.output(out), None)
                h, _ = layer.post_attention_layernorm(hidden)
                hidden = _residual(hidden, layer.mlp(h), None)
            return hidden, tuple(kvs)

        return run


def _checked_kv(compressor: Compressor, out: tuple[Tensor, ...], k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
    """A method's ``transform_kv`` result for the prefix: same shapes, never an extended key set."""
    if len(out) != 2:
        raise ValueError(
            f"method {compressor.name!r} returns an extended key set from transform_kv (KV reuse), "
            "which pi0's prefix does not support (the action expert reads each layer's K/V)"
        )
    k2, v2 = out
    if k2.shape != k.shape or v2.shape != v.shape:
        raise ValueError(
            f"transform_kv must keep key/value shapes {tuple(k.shape)}, got {tuple(k2.shape)}/{tuple(v2.shape)}"
        )
    return k2, v2


class ExpertGemma(nn.Module):
    """The action expert's ``model``: layers and final norm (no embeddings, as in openpi)."""

    def __init__(self, cfg: GemmaConfig, cond_dim: int | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.layers = nn.ModuleList([GemmaLayer(cfg, cond_dim) for _ in range(cfg.depth)])
        self.norm = GemmaRMSNorm(cfg.width, cfg.rms_norm_eps, cond_dim)

    def forward(
        self,
        x: Tensor,
        position_ids: Tensor,
        suffix_mask: Tensor,
        prefix: list[PrefixKV],
        cond: Tensor | None = None,
    ) -> Tensor:
        """Suffix (B, Ls, width) through every layer, attending over ``[prefix K/V ; own K/V]``.

        ``suffix_mask``: (B, Ls, Ls) bool, which suffix keys each suffix query may see. The
        prefix K/V are read, never extended (openpi's cached path).
        """
        cfg = self.cfg
        if len(prefix) != len(self.layers):
            raise ValueError(f"the expert has {len(self.layers)} layers but got K/V of {len(prefix)} prefix layers")
        dtype = self.layers[0].self_attn.q_proj.weight.dtype
        x = x.to(dtype)
        cos, sin = rope_cos_sin(position_ids, cfg.head_dim, cfg.rope_theta, dtype)
        b, ls = x.shape[:2]
        mask, seen = None, None
        for layer, pkv in zip(self.layers, prefix):
            sp = pkv.key.shape[2]
            # consecutive layers with the same key set share a mask; compared by identity, not
            # id() (a compiled denoising step would guard on the ids and recompile every call)
            if seen is None or pkv.valid is not seen[0] or pkv.bias is not seen[1]:
                mask = torch.cat([pkv.valid[:, None, :].expand(b, ls, sp), suffix_mask], dim=2)[:, None]
                if pkv.bias is not None:
                    bias = torch.cat([pkv.bias, torch.zeros(b, ls, dtype=pkv.bias.dtype, device=x.device)], dim=1)
                    mask = torch.zeros(mask.shape, dtype=dtype, device=x.device).masked_fill_(
                        ~mask, torch.finfo(dtype).min
                    ) + bias.to(dtype)[:, None, None, :]
                seen = (pkv.valid, pkv.bias)
            h, gate = layer.input_layernorm(x, cond)
            q = layer.self_attn.queries(h, cos, sin)
            k, v = layer.self_attn.kv(h, cos, sin)
            k = torch.cat([pkv.key.to(k.dtype), k], dim=2)
            v = torch.cat([pkv.value.to(v.dtype), v], dim=2)
            out, _ = attend(q, k, v, mask)
            x = _residual(x, layer.self_attn.output(out), gate)
            h, gate = layer.post_attention_layernorm(x, cond)
            x = _residual(x, layer.mlp(h), gate)
        return self.norm(x, cond)[0]
