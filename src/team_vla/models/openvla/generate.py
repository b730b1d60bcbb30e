"""Greedy decoding with a KV cache: the official ``generate(do_sample=False)`` of OpenVLA.

The prefill (``LlamaBackbone`` with ``kv_cache``) leaves each layer's keys/values as its
attention used them: after any compression, so a pruned token is gone from the cache and a
merged token's K/V is what the merge produced. Each decode step feeds one token per sample
(the previous greedy id) at position ``L + j - 1``, where L is the *uncompressed* prefill
length (the official numbering: the 256 patches count), through every layer with OFT's own
decoder layer; its query attends to the cached keys (with their validity and any per-key
bias) plus its own and the earlier decoded ones, then its K/V join the cache. No compressor
hook runs in a decode step. Layers a method skipped in the prefill stay skipped.

The argmax runs over all ``vocab_size`` logits (the 64 padding rows included) in float32,
as the official greedy search does.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from team_vla.models.prismatic.backbone import LayerKV, LlamaBackbone, Masks, key_padding_masks, rope_cos_sin

__all__ = ["Generation", "decode_step", "greedy_generate"]


@dataclass
class Generation:
    """What the greedy loop produced (B samples, n steps)."""

    ids: Tensor  # (B, n) long: the greedy id of each step (pad id after a sample's EOS)
    logits: Tensor  # (B, n, vocab) float32: the logits each id was chosen from
    hidden: Tensor  # (B, n, D): the final-normed hidden state that produced each logits row
    finished_at: list[int | None]  # per sample: the step that produced EOS, None if none did
    cache_lengths: list[list[int]]  # [layer][sample] prefill keys each decode step reads (0: skipped)


def decode_step(lm: LlamaBackbone, cache: list[LayerKV | None], x: Tensor, positions: Tensor) -> Tensor:
    """(B, 1, D) embeddings at (B, 1) positions through every layer; returns the final-normed
    (B, 1, D) hidden state and extends ``cache`` in place by this token's keys/values."""
    cfg = lm.cfg
    cos, sin = rope_cos_sin(positions, cfg.head_dim, cfg.rope_theta, x.dtype)
    one = torch.ones(x.shape[0], 1, dtype=torch.bool, device=x.device)
    for i, layer in enumerate(lm.layers):
        entry = cache[i]
        if entry is None:  # a layer the method removed: the identity, as in the prefill
            continue
        valid = torch.cat([entry.valid, one], dim=1)
        bias = None if entry.bias is None else torch.cat([entry.bias, torch.zeros_like(entry.bias[:, :1])], dim=1)

        def with_cache(k: Tensor, v: Tensor, entry: LayerKV = entry, valid: Tensor = valid) -> tuple[Tensor, ...]:
            return torch.cat([entry.key, k], dim=2), torch.cat([entry.value, v], dim=2), valid

        def masks(key_valid: Tensor, bias: Tensor | None = bias) -> Masks:
            return key_padding_masks(key_valid, x.dtype, bias)

        used: list[tuple[Tensor, Tensor, Tensor | None]] = []
        x, _ = layer.attention_residual(x, cos, sin, (None, None), kv_hook=with_cache, key_masks=masks, kv_out=used)
        x = layer.mlp_residual(x)
        cache[i] = LayerKV(used[0][0], used[0][1], valid, bias)
    return lm.norm(x)


def greedy_generate(
    lm: LlamaBackbone,
    lm_head: nn.Linear,
    cache: list[LayerKV | None],
    last_hidden: Tensor,
    prefill_lengths: Tensor,
    steps: int,
    eos_token_id: int,
    pad_token_id: int,
) -> Generation:
    """``steps`` greedy ids: the first from the prefill's last hidden state (B, D), then
    ``steps - 1`` decode steps; ``prefill_lengths`` (B,) are the uncompressed lengths L."""
    b = last_hidden.shape[0]
    cache_lengths = [e.valid.sum(dim=1).tolist() if e is not None else [0] * b for e in cache]
    hidden = last_hidden[:, None]
    ids, logits_rows, hidden_rows = [], [], []
    finished: list[int | None] = [None] * b
    for j in range(steps):
        if j > 0:
            x = lm.embed_tokens(ids[-1][:, None])
            hidden = decode_step(lm, cache, x, (prefill_lengths + j - 1)[:, None])
        logits = lm_head(hidden[:, 0]).float()
        next_ids = logits.argmax(dim=-1)
        done = torch.tensor([f is not None for f in finished], device=next_ids.device)
        next_ids = torch.where(done, torch.full_like(next_ids, pad_token_id), next_ids)
        for r in range(b):
            if finished[r] is None and int(next_ids[r]) == eos_token_id:
                finished[r] = j
        ids.append(next_ids)
        logits_rows.append(logits)
        hidden_rows.append(hidden[:, 0])
        if all(f is not None for f in finished):
            break
    return Generation(
        ids=torch.stack(ids, dim=1),
        logits=torch.stack(logits_rows, dim=1),
        hidden=torch.stack(hidden_rows, dim=1),
        finished_at=finished,
        cache_lengths=cache_lengths,
    )
