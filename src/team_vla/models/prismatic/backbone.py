"""The Llama-2 backbone of OpenVLA-OFT (bidirectional) and OpenVLA (causal), as an explicit loop.

Why our own decoder layer (about 80 lines) instead of ``transformers``' ``LlamaDecoderLayer``:

* The compressor contract (``team_vla.compress.base``) needs hook points *inside* attention:
  keys/values after RoPE (``transform_kv``) and, for chosen layers only, the explicit
  attention probabilities. transformers' layer exposes neither without monkey-patching its
  attention interface, and its forward signature (position embeddings, cache objects,
  mask conventions) changed several times across 4.x/5.x; we would be chasing it.
* The official model is *bidirectional*, which stock transformers Llama is not: it needs a
  hand-made 4-D mask on every call, and a bool 4-D mask is silently wrong in its eager path.
* The maths is small and fixed: RMSNorm (float32 inside), RoPE with cos/sin computed in
  float32 from the position ids and cast to the activation dtype, SDPA with
  ``attn_mask=None, is_causal=False`` when nothing is padded (the fast kernel, and what the
  official code runs), SwiGLU MLP. Parameter names equal the checkpoint's
  (``layers.N.self_attn.q_proj.weight``, ``mlp.gate_proj.weight``, ``input_layernorm.weight``),
  so the released weights load without renaming.

The loop follows ``team_vla.compress.base`` exactly: ``begin``, ``before_backbone``, then per
layer ``before_layer`` -> (mask and RoPE re-derived from the returned state) -> layer (with
``transform_kv`` / explicit probabilities where asked) -> ``after_attention``; then ``end``
and the final RMSNorm. A ``transform_kv`` that returns an extended key set (KV reuse) gets
its own key-padding mask for that layer; the queries stay the state's tokens. There are no vocabulary logits.

``causal=True`` (the original OpenVLA) masks every key whose original position is after the
query's (:func:`causal_masks`): positions, not slots, so a pruned or merged sequence stays
causal in the model's own order, and an extended key set (numbered by position) too. With
nothing padded and no bias it is SDPA's ``is_causal=True``, what the official model runs.
``kv_cache``: each layer's keys/values as its attention used them (after ``transform_kv``),
for the autoregressive decode steps that attend to the prefill.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from team_vla.compress.base import CompressionStats, Compressor, SequenceState
from team_vla.compress.loop import WhenReplaced, before_mlp, layer_lengths, run_layers
from team_vla.models.prismatic.config import LlamaTextConfig

__all__ = [
    "RMSNorm",
    "rope_cos_sin",
    "apply_rope",
    "LlamaAttention",
    "LlamaMLP",
    "LlamaDecoderLayer",
    "LlamaBackbone",
    "key_padding_masks",
    "causal_masks",
    "span_mask",
    "LayerKV",
]

#: (key, value) -> (key, value) of the same shape, or (key, value, key_valid) over another key set
KVHook = Callable[[Tensor, Tensor], tuple[Tensor, ...]]
#: (SDPA mask, additive mask), each None when nothing is masked
Masks = tuple[Tensor | None, Tensor | None]
#: an extended key set's (B, S_k) validity -> its masks
KeyMasks = Callable[[Tensor], Masks]
#: a hook-free run of layers on plain tensors: (hidden, cos, sin, mask) -> (hidden, per-layer (key, value))
SpanFunction = Callable[[Tensor, Tensor, Tensor, Tensor], "tuple[Tensor, tuple[tuple[Tensor, Tensor], ...]]"]


@dataclass(frozen=True)
class LayerKV:
    """One layer's keys/values (B, H_kv, S_k, hd) after RoPE, as its attention used them,
    their (B, S_k) validity and the per-key bias the layer added (None: no bias)."""

    key: Tensor
    value: Tensor
    valid: Tensor
    bias: Tensor | None = None


class RMSNorm(nn.Module):
    """Llama RMSNorm: normalise in float32, cast back, then scale."""

    def __init__(self, dim: int, eps: float) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        dtype = x.dtype
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * h.to(dtype)


def rope_cos_sin(position_ids: Tensor, head_dim: int, theta: float, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """(B, S) positions -> cos, sin of shape (B, S, head_dim), computed in float32."""
    exponent = torch.arange(0, head_dim, 2, dtype=torch.int64, device=position_ids.device).float() / head_dim
    inv_freq = 1.0 / (theta**exponent)
    freqs = position_ids.float()[:, :, None] * inv_freq[None, None, :]
    emb = torch.cat([freqs, freqs], dim=-1)
    return emb.cos().to(dtype), emb.sin().to(dtype)


def _rotate_half(x: Tensor) -> Tensor:
    half = x.shape[-1] // 2
    return torch.cat([-x[..., half:], x[..., :half]], dim=-1)


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate (B, H, S, hd) queries or keys by (B, S, hd) angles."""
    cos, sin = cos.unsqueeze(1), sin.unsqueeze(1)
    return x * cos + _rotate_half(x) * sin


def key_padding_masks(
    valid: Tensor, dtype: torch.dtype, bias: Tensor | None = None, padded: bool | None = None
) -> tuple[Tensor | None, Tensor | None]:
    """(B, S) real-token mask -> (SDPA mask, additive mask), both (B, 1, 1, S); None if no padding.

    Only padded *keys* are masked (as the official fork does): every query, padded or not,
    attends to all real tokens, so no row is empty and nothing becomes NaN. A per-key
    ``bias`` (B, S) (ToMe's log-size) is added to both masks, so SDPA gets a float mask.
    ``padded``: whether any key is padding, when the caller knows it on the host (the
    layout's counts); None reads it from ``valid`` (one device read).
    """
    if bias is None:
        if not (padded if padded is not None else not bool(valid.all())):
            return None, None
        bool_mask = valid[:, None, None, :]
        additive = torch.zeros(bool_mask.shape, dtype=dtype, device=valid.device)
        additive.masked_fill_(~bool_mask, torch.finfo(dtype).min)
        return bool_mask, additive
    additive = bias.to(dtype)[:, None, None, :].clone()
    additive.masked_fill_(~valid[:, None, None, :], torch.finfo(dtype).min)
    return additive, additive


def span_mask(valid: Tensor, positions: Tensor, dtype: torch.dtype, bias: Tensor | None, causal: bool) -> Tensor:
    """The attention mask of a compiled run of layers, always a tensor (so each width is one
    graph): key padding (bidirectional) or :func:`causal_masks` (causal), with ``bias`` added.
    Where the eager path uses no mask (nothing padded) it admits every key: the same result."""
    if causal:
        return causal_masks(valid, positions, dtype, bias, key_valid=valid)[0]  # type: ignore[return-value]
    return key_padding_masks(valid, dtype, bias, padded=True)[0]  # type: ignore[return-value]


def causal_masks(
    valid: Tensor,
    positions: Tensor,
    dtype: torch.dtype,
    bias: Tensor | None = None,
    key_valid: Tensor | None = None,
    key_positions: Tensor | None = None,
) -> Masks:
    """Causal (B, 1, S, S_k) masks: query i sees real key j when ``pos_k[j] <= pos_q[i]``.

    Keys default to the queries themselves. (None, None) when they are, nothing is padded and
    there is no bias: the caller then runs SDPA with ``is_causal=True`` (the official path).
    A padded query sees every real key (no empty row, so no NaN that a masked key could
    carry into a real row).
    """
    own_keys = key_valid is None
    kv = valid if key_valid is None else key_valid
    kp = positions if key_positions is None else key_positions
    if own_keys and bias is None and bool(valid.all()):
        return None, None
    allowed = kv[:, None, None, :] & ((kp[:, None, None, :] <= positions[:, None, :, None]) | ~valid[:, None, :, None])
    additive = torch.zeros(allowed.shape, dtype=dtype, device=valid.device)
    if bias is not None:
        additive = additive + bias.to(dtype)[:, None, None, :]
    additive.masked_fill_(~allowed, torch.finfo(dtype).min)
    return (allowed if bias is None else additive), additive


def _causal_additive(s: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    return torch.full((s, s), torch.finfo(dtype).min, dtype=dtype, device=device).triu(1)


class LlamaAttention(nn.Module):
    """Multi-head (optionally grouped-query) attention with RoPE; causal on request."""

    def __init__(self, cfg: LlamaTextConfig) -> None:
        super().__init__()
        self.num_heads, self.num_kv_heads, self.head_dim = cfg.num_attention_heads, cfg.num_key_value_heads, cfg.head_dim
        d, bias = cfg.hidden_size, cfg.attention_bias
        self.q_proj = nn.Linear(d, self.num_heads * self.head_dim, bias=bias)
        self.k_proj = nn.Linear(d, self.num_kv_heads * self.head_dim, bias=bias)
        self.v_proj = nn.Linear(d, self.num_kv_heads * self.head_dim, bias=bias)
        self.o_proj = nn.Linear(self.num_heads * self.head_dim, d, bias=bias)

    def forward(
        self,
        x: Tensor,
        cos: Tensor,
        sin: Tensor,
        masks: Masks,
        want_probs: bool = False,
        kv_hook: KVHook | None = None,
        probs_beside: bool = False,
        causal: bool = False,
        key_masks: KeyMasks | None = None,
        kv_out: list[tuple[Tensor, Tensor, Tensor | None]] | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """``probs_beside``: the output comes from SDPA (bit for bit the plain path) and the
        probabilities the method wants are computed on the side (one extra QK^T and softmax).

        ``causal``: with ``masks`` None the attention is SDPA's ``is_causal``; given masks
        already hold the causality (:func:`causal_masks`). ``key_masks``: the masks of an
        extended key set (default: key padding only). ``kv_out``: receives (key, value,
        extended validity or None) as the attention used them."""
        b, s, _ = x.shape
        q = self.q_proj(x).view(b, s, self.num_heads, self.head_dim).transpose(1, 2)
        k = self.k_proj(x).view(b, s, self.num_kv_heads, self.head_dim).transpose(1, 2)
        v = self.v_proj(x).view(b, s, self.num_kv_heads, self.head_dim).transpose(1, 2)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        if kv_hook is not None:
            k, v, extended = _checked_kv(k, v, kv_hook(k, v))
            if extended is not None:  # another key set (KV reuse): its own padding mask
                masks = key_masks(extended) if key_masks is not None else key_padding_masks(extended, q.dtype)
        else:
            extended = None
        if kv_out is not None:
            kv_out.append((k, v, extended))
        is_causal = causal and masks[0] is None
        if self.num_kv_heads != self.num_heads:
            rep = self.num_heads // self.num_kv_heads
            k, v = k.repeat_interleave(rep, dim=1), v.repeat_interleave(rep, dim=1)
        probs = None
        if want_probs:
            scores = torch.matmul(q, k.transpose(2, 3)) / (self.head_dim**0.5)
            if masks[1] is not None:
                scores = scores + masks[1]
            elif is_causal:
                scores = scores + _causal_additive(s, scores.dtype, scores.device)
            probs = F.softmax(scores, dim=-1, dtype=torch.float32).to(q.dtype)
        if want_probs and not probs_beside:
            out = torch.matmul(probs, v)
        else:
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=masks[0], dropout_p=0.0, is_causal=is_causal)
        out = out.transpose(1, 2).reshape(b, s, self.num_heads * self.head_dim)
        return self.o_proj(out), probs


def _checked_kv(k: Tensor, v: Tensor, out: tuple[Tensor, ...]) -> tuple[Tensor, Tensor, Tensor | None]:
    """Validate what ``transform_kv`` returned: same-shape (key, value), or an extended key set
    (key, value, key_valid) with the same batch, heads and head size."""
    if len(out) == 2:
        k2, v2 = out
        if k2.shape != k.shape or v2.shape != v.shape:
            raise ValueError(
                f"transform_kv must keep key/value shapes {tuple(k.shape)}, got {tuple(k2.shape)}/{tuple(v2.shape)} "
                "(return (key, value, key_valid) for another key set)"
            )
        return k2, v2, None
    if len(out) != 3:
        raise ValueError(f"transform_kv must return (key, value) or (key, value, key_valid), got {len(out)} items")
    k2, v2, valid = out
    b, h, _, d = k.shape
    if k2.dim() != 4 or k2.shape != v2.shape or (k2.shape[0], k2.shape[1], k2.shape[3]) != (b, h, d):
        raise ValueError(
            f"transform_kv's extended keys/values must be ({b}, {h}, S_k, {d}), got {tuple(k2.shape)}/{tuple(v2.shape)}"
        )
    if valid.dtype != torch.bool or tuple(valid.shape) != (b, k2.shape[2]):
        raise ValueError(f"key_valid must be a ({b}, {k2.shape[2]}) bool tensor, got {valid.dtype} {tuple(valid.shape)}")
    return k2, v2, valid


class LlamaMLP(nn.Module):
    """SwiGLU: ``down(silu(gate(x)) * up(x))``."""

    def __init__(self, cfg: LlamaTextConfig) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(cfg.hidden_size, cfg.intermediate_size, bias=False)
        self.up_proj = nn.Linear(cfg.hidden_size, cfg.intermediate_size, bias=False)
        self.down_proj = nn.Linear(cfg.intermediate_size, cfg.hidden_size, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class LlamaDecoderLayer(nn.Module):
    """Pre-norm residual block: attention then MLP."""

    def __init__(self, cfg: LlamaTextConfig) -> None:
        super().__init__()
        self.self_attn = LlamaAttention(cfg)
        self.mlp = LlamaMLP(cfg)
        self.input_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.post_attention_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)

    def forward(
        self,
        x: Tensor,
        cos: Tensor,
        sin: Tensor,
        masks: Masks,
        want_probs: bool = False,
        kv_hook: KVHook | None = None,
        probs_beside: bool = False,
    ) -> tuple[Tensor, Tensor | None]:
        x, probs = self.attention_residual(x, cos, sin, masks, want_probs, kv_hook, probs_beside)
        return self.mlp_residual(x), probs

    def attention_residual(
        self,
        x: Tensor,
        cos: Tensor,
        sin: Tensor,
        masks: Masks,
        want_probs: bool = False,
        kv_hook: KVHook | None = None,
        probs_beside: bool = False,
        **attention: object,
    ) -> tuple[Tensor, Tensor | None]:
        """The first half of the block: ``x + attention(norm(x))`` (and the probabilities);
        ``attention``: :class:`LlamaAttention`'s ``causal``, ``key_masks``, ``kv_out``."""
        h, probs = self.self_attn(
            self.input_layernorm(x), cos, sin, masks, want_probs, kv_hook, probs_beside, **attention  # type: ignore[arg-type]
        )
        return x + h, probs

    def mlp_residual(self, x: Tensor) -> Tensor:
        """The second half: ``x + mlp(norm(x))`` (token-wise, so any subset of tokens may enter)."""
        return x + self.mlp(self.post_attention_layernorm(x))


class LlamaBackbone(nn.Module):
    """Token embeddings, decoder layers and the final norm (the checkpoint's ``language_model.model``)."""

    #: set by ``team_vla.compile``: ``(start, end, batch, width, keep_kv) -> graph | None``, the
    #: compiled :meth:`span_function` of a hook-free run of layers (None: run it eagerly)
    span_runner: Callable[[int, int, int, int, bool], "SpanFunction | None"] | None = None

    def __init__(self, cfg: LlamaTextConfig, causal: bool = False) -> None:
        super().__init__()
        self.cfg = cfg
        self.causal = causal
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.hidden_size)
        self.layers = nn.ModuleList([LlamaDecoderLayer(cfg) for _ in range(cfg.num_hidden_layers)])
        self.norm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)

    def forward(
        self,
        state: SequenceState,
        compressor: Compressor,
        layer_stats: CompressionStats | None = None,
        kv_cache: list[LayerKV | None] | None = None,
    ) -> SequenceState:
        """Run the compressor contract over all layers (``compress.loop.run_layers``); returns
        the state after the final norm.

        ``layer_stats``: when given, the wall time of each layer (hook included) is added
        under ``backbone.layerNN`` (for benchmarks; synchronises CUDA per layer).
        ``kv_cache``: when given, receives one :class:`LayerKV` per layer (None for a layer
        the method skips): what the decode steps of an autoregressive model attend to.
        """
        cfg = self.cfg
        dtype = state.hidden.dtype
        causal = self.causal
        rope = WhenReplaced(lambda pos: rope_cos_sin(pos, cfg.head_dim, cfg.rope_theta, dtype))
        if causal:
            masks = WhenReplaced(lambda layout, bias, pos: causal_masks(layout.valid, pos, dtype, bias))
        else:
            masks = WhenReplaced(
                lambda layout, bias, pos: key_padding_masks(layout.valid, dtype, bias, layout.padded)
            )

        def step(i: int, state: SequenceState, want: bool) -> tuple[SequenceState, Tensor | None, bool]:
            stats = compressor.stats
            if i in compressor.skip_layers:  # a removed layer: identity, no compute
                for series in ("seq_len_per_layer", "kv_len_per_layer", "mlp_len_per_layer"):
                    stats.append_layer(series, [0] * state.layout.batch_size)
                if kv_cache is not None:
                    kv_cache.append(None)
                return state, None, False
            seq = layer_lengths(state.layout)
            stats.append_layer("seq_len_per_layer", seq)
            cos, sin = rope(state.position_ids)
            keys_seen: list[Tensor] = []
            hook = _kv_hook(compressor, i, state, keys_seen) if i in compressor.kv_layers else None
            if hook is not None and state.attention_bias is not None:
                hook = _no_bias_with_extended_keys(hook)
            layer = self.layers[i]
            used: list[tuple[Tensor, Tensor, Tensor | None]] = []
            extra = {"causal": True, "key_masks": _extended_causal_masks(state, dtype)} if causal else {}
            hidden, probs = layer.attention_residual(
                state.hidden, cos, sin, masks(state.layout, state.attention_bias, state.position_ids), want_probs=want,
                kv_hook=hook, probs_beside=compressor.probs_beside_sdpa,
                kv_out=used if kv_cache is not None else None, **extra,
            )
            stats.append_layer("kv_len_per_layer", keys_seen[0] if keys_seen else seq)
            if kv_cache is not None:
                k, v, extended = used[0]
                own = extended is None
                kv_cache.append(LayerKV(k, v, state.layout.valid if own else extended, state.attention_bias if own else None))
            state = before_mlp(compressor, i, replace(state, hidden=hidden), seq)
            return replace(state, hidden=layer.mlp_residual(state.hidden)), probs, False

        runner = self.span_runner
        span_masks = WhenReplaced(lambda layout, bias, pos: span_mask(layout.valid, pos, dtype, bias, causal))

        def span(start: int, end: int, state: SequenceState) -> SequenceState | None:
            """Layers start..end-1 through the compiled model's graph, or None (eager)."""
            assert runner is not None
            graph = runner(start, end, state.hidden.shape[0], state.hidden.shape[1], kv_cache is not None)
            if graph is None:
                return None
            cos, sin = rope(state.position_ids)
            hidden, kvs = graph(state.hidden, cos, sin, span_masks(state.layout, state.attention_bias, state.position_ids))
            seq = layer_lengths(state.layout)
            for _ in range(start, end):  # no hook inside: every layer of the run sees the same lengths
                for series in ("seq_len_per_layer", "kv_len_per_layer", "mlp_len_per_layer"):
                    compressor.stats.append_layer(series, seq)
            if kv_cache is not None:
                kv_cache.extend(LayerKV(k, v, state.layout.valid, state.attention_bias) for k, v in kvs)
            return replace(state, hidden=hidden)

        state = run_layers(
            state, compressor, len(self.layers), step, layer_stats, "backbone", span if runner is not None else None
        )
        return replace(state, hidden=self.norm(state.hidden))

    def span_example(self, width: int, batch: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Inputs of :meth:`span_function` at ``width`` (zeros, positions 0..width-1, no padding):
        what ``model.warmup`` compiles each run at."""
        cfg, weight = self.cfg, self.embed_tokens.weight
        hidden = torch.zeros(batch, width, cfg.hidden_size, dtype=weight.dtype, device=weight.device)
        positions = torch.arange(width, device=weight.device).expand(batch, width)
        cos, sin = rope_cos_sin(positions, cfg.head_dim, cfg.rope_theta, weight.dtype)
        valid = torch.ones(batch, width, dtype=torch.bool, device=weight.device)
        return hidden, cos, sin, span_mask(valid, positions, weight.dtype, None, self.causal)

    def span_function(self, start: int, end: int, keep_kv: bool) -> SpanFunction:
        """Layers ``start..end-1`` on plain tensors, what a compiled forward traces as one graph:
        ``(hidden (B, S, D), cos, sin (B, S, hd), mask) -> (hidden, ((key, value) per layer if
        keep_kv))``; ``mask`` is :func:`span_mask`'s (always a tensor: one graph per width)."""
        layers = list(self.layers[start:end])
        causal = self.causal

        def run(hidden: Tensor, cos: Tensor, sin: Tensor, mask: Tensor) -> tuple[Tensor, tuple[tuple[Tensor, Tensor], ...]]:
            used: list[tuple[Tensor, Tensor, Tensor | None]] = []
            for layer in layers:
                hidden, _ = layer.attention_residual(
                    hidden, cos, sin, (mask, None), causal=causal, kv_out=used if keep_kv else None
                )
                hidden = layer.mlp_residual(hidden)
            return hidden, tuple((k, v) for k, v, _ in used)

        return run


def _extended_causal_masks(state: SequenceState, dtype: torch.dtype) -> KeyMasks:
    """Causal masks of an extended key set: its keys are numbered by original position."""

    def masks(key_valid: Tensor) -> Masks:
        key_pos = torch.arange(key_valid.shape[1], device=key_valid.device).expand_as(key_valid)
        return causal_masks(state.layout.valid, state.position_ids, dtype, None, key_valid, key_pos)

    return masks


def _kv_hook(compressor: Compressor, layer: int, state: SequenceState, keys_seen: list[Tensor]) -> KVHook:
    """``transform_kv`` bound to one layer; an extended key set's (B,) per-sample size goes to
    ``keys_seen`` (a device tensor: the stats convert it when read)."""

    def hook(k: Tensor, v: Tensor) -> tuple[Tensor, ...]:
        out = compressor.transform_kv(layer, k, v, state)
        if len(out) == 3:
            keys_seen.append(out[2].sum(dim=1))
        return out

    return hook


def _no_bias_with_extended_keys(hook: KVHook) -> KVHook:
    def checked(k: Tensor, v: Tensor) -> tuple[Tensor, ...]:
        out = hook(k, v)
        if len(out) == 3:
            raise ValueError(
                "a per-key attention_bias (ToMe's proportional attention) cannot be combined with an extended key set "
                "from transform_kv: the bias covers the layer's own tokens only"
            )
        return out

    return checked
