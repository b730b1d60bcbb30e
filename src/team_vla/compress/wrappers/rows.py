"""One batched forward, one compressor per row: per-episode state survives batching.

A method may keep state between the frames of an episode (TEAM: the expansion's random
generator, re-seeded at every episode start; VLA-Cache-like methods: a frame cache). When
requests of different episodes share one forward, each row must run its own episode's
compressor, or one robot's draws would depend on another's traffic.
:class:`RowwiseCompressor` does that: every hook is called once per row, on that row
trimmed to its real tokens (exactly what a single-sample call sees), and the rows it
returns are packed back into a right-padded batch. The vision towers, the decoder layers
and the head stay batched; only the (cheap) method hooks run per row.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable, Sequence

import torch
from torch import Tensor

from team_vla.compress.base import CompressionStats, Compressor, SequenceState
from team_vla.compress.layout import Role, TokenLayout


def is_stateless(compressor: Compressor) -> bool:
    """True for the identity method, whose rows can share one instance."""
    return type(compressor) is Compressor


def split_rows(state: SequenceState) -> list[SequenceState]:
    """The batch as B one-row states, each trimmed to its real (non-padding) tokens."""
    b = state.hidden.shape[0]
    lengths = state.layout.lengths().tolist()
    rows = []
    for i, n in enumerate(lengths):
        lay = state.layout
        layout = replace(
            lay,
            roles=lay.roles[i : i + 1, :n],
            views=lay.views[i : i + 1, :n],
            patches=lay.patches[i : i + 1, :n],
            readout=lay.readout[i : i + 1, :n],
        )
        extras = {
            k: (v[i : i + 1] if isinstance(v, Tensor) and v.dim() > 0 and v.shape[0] == b else v)
            for k, v in state.extras.items()
        }
        bias = None if state.attention_bias is None else state.attention_bias[i : i + 1, :n]
        rows.append(SequenceState(state.hidden[i : i + 1, :n], state.position_ids[i : i + 1, :n], layout, extras, bias))
    return rows


def _pad(t: Tensor, width: int, fill: float | int | bool) -> Tensor:
    extra = width - t.shape[1]
    if extra == 0:
        return t
    pad = torch.full((t.shape[0], extra, *t.shape[2:]), fill, dtype=t.dtype, device=t.device)
    return torch.cat([t, pad], dim=1)


def join_rows(rows: Sequence[SequenceState], like: SequenceState) -> SequenceState:
    """Pack one-row states back into a right-padded batch (the inverse of :func:`split_rows`)."""
    width = max(r.hidden.shape[1] for r in rows)
    first = rows[0].layout
    layout = TokenLayout(
        roles=torch.cat([_pad(r.layout.roles, width, int(Role.PAD)) for r in rows]),
        views=torch.cat([_pad(r.layout.views, width, -1) for r in rows]),
        patches=torch.cat([_pad(r.layout.patches, width, -1) for r in rows]),
        readout=torch.cat([_pad(r.layout.readout, width, False) for r in rows]),
        num_views=first.num_views,
        grid=first.grid,
    )
    hidden = torch.cat([_pad(r.hidden, width, 0.0) for r in rows])
    position_ids = torch.cat([_pad(r.position_ids, width, 0) for r in rows])
    bias = None
    if any(r.attention_bias is not None for r in rows):  # a row without one adds 0 to its logits
        bias = torch.cat([
            _pad(r.attention_bias if r.attention_bias is not None else torch.zeros_like(r.position_ids, dtype=torch.float32),
                 width, 0.0)
            for r in rows
        ])
    return SequenceState(hidden, position_ids, layout, like.extras, bias)


class RowwiseCompressor(Compressor):
    """A batch whose row ``i`` is compressed by ``compressors[i]`` (one per episode)."""

    def __init__(self, compressors: Sequence[Compressor]) -> None:
        super().__init__()
        if not compressors:
            raise ValueError("RowwiseCompressor needs at least one compressor, got 0")
        if len({id(c) for c in compressors}) != len(compressors):
            raise ValueError("each row needs its own compressor instance (one per episode)")
        self.rows = list(compressors)
        self.name = self.rows[0].name
        self.attention_layers = frozenset().union(*(c.attention_layers for c in self.rows))
        self.kv_layers = frozenset().union(*(c.kv_layers for c in self.rows))
        self.probs_beside_sdpa = any(c.probs_beside_sdpa for c in self.rows)
        self.needs_frames = any(c.needs_frames for c in self.rows)
        self.mlp_layers = frozenset().union(*(c.mlp_layers for c in self.rows))

    def check_model(self, num_layers: int) -> None:
        for c in self.rows:
            c.check_model(num_layers)

    def reset(self) -> None:
        for c in self.rows:
            c.reset()

    def _map(self, state: SequenceState, hook: Callable[[Compressor, SequenceState], SequenceState]) -> SequenceState:
        if state.hidden.shape[0] != len(self.rows):
            raise ValueError(f"batch has {state.hidden.shape[0]} rows, RowwiseCompressor holds {len(self.rows)}")
        rows = split_rows(state)
        out = [hook(c, r) for c, r in zip(self.rows, rows)]
        if all(o is r for o, r in zip(out, rows)):
            return state  # nobody changed anything: keep the very same tensors
        return join_rows(out, state)

    def begin(self, state: SequenceState) -> None:
        super().begin(state)
        for c, r in zip(self.rows, split_rows(state)):
            c.begin(r)
        # a method may choose its layers per forward (FastV, VLA-Cache): take them after begin
        self.attention_layers = frozenset().union(*(c.attention_layers for c in self.rows))
        self.kv_layers = frozenset().union(*(c.kv_layers for c in self.rows))
        self.mlp_layers = frozenset().union(*(c.mlp_layers for c in self.rows))
        self._key_widths: dict[int, list[int]] = {}

    def observe_actions(self, actions: object) -> None:
        """(B, K, action_dim) actions: row ``i``'s go to row ``i``'s compressor."""
        if len(actions) != len(self.rows):  # type: ignore[arg-type]
            raise ValueError(f"observe_actions got {len(actions)} rows, RowwiseCompressor holds {len(self.rows)}")  # type: ignore[arg-type]
        for c, a in zip(self.rows, actions):  # type: ignore[call-overload]
            c.observe_actions(a)

    def before_backbone(self, state: SequenceState) -> SequenceState:
        return self._map(state, lambda c, r: c.before_backbone(r))

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        return self._map(state, lambda c, r: c.before_layer(layer, r))

    def before_mlp(self, layer: int, state: SequenceState) -> SequenceState:
        return self._map(state, lambda c, r: c.before_mlp(layer, r) if layer in c.mlp_layers else r)

    def after_attention(self, layer: int, probs: Tensor, state: SequenceState) -> None:
        widths = getattr(self, "_key_widths", {}).get(layer)
        for i, (c, r) in enumerate(zip(self.rows, split_rows(state))):
            if layer in c.attention_layers:
                n = r.hidden.shape[1]
                n_keys = widths[i] if widths is not None else n
                c.after_attention(layer, probs[i : i + 1, :, :n, :n_keys], r)

    def transform_kv(
        self, layer: int, key: Tensor, value: Tensor, state: SequenceState
    ) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
        """Each row's own keys/values; if any row returns an extended key set (KV reuse), every
        row's key set is packed to the left of a common width with a (B, S_k) validity mask."""
        outs: list[tuple[Tensor, Tensor, Tensor]] = []
        extended = False
        for i, (c, r) in enumerate(zip(self.rows, split_rows(state))):
            n = r.hidden.shape[1]
            k, v = key[i : i + 1, :, :n], value[i : i + 1, :, :n]
            ok = r.layout.valid
            if layer in c.kv_layers:
                out = c.transform_kv(layer, k, v, r)
                if len(out) == 3:
                    k, v, ok = out
                    extended = True
                else:
                    k, v = out
            outs.append((k, v, ok))
        if not extended:
            width = key.shape[2]
            keys = [torch.cat([k, key[i : i + 1, :, k.shape[2] : width]], dim=2) for i, (k, _, _) in enumerate(outs)]
            values = [torch.cat([v, value[i : i + 1, :, v.shape[2] : width]], dim=2) for i, (_, v, _) in enumerate(outs)]
            return torch.cat(keys), torch.cat(values)
        widths = [k.shape[2] for k, _, _ in outs]
        self._key_widths[layer] = widths
        width = max(widths)
        keys = torch.cat([_pad(k.transpose(1, 2), width, 0.0).transpose(1, 2) for k, _, _ in outs])
        values = torch.cat([_pad(v.transpose(1, 2), width, 0.0).transpose(1, 2) for _, v, _ in outs])
        valid = torch.cat([_pad(ok, width, False) for _, _, ok in outs])
        return keys, values, valid

    def end(self, state: SequenceState) -> None:
        for c, r in zip(self.rows, split_rows(state)):
            c.end(r)
        own = self.stats.resolve()  # the rows' counts are merged on the host
        merged = CompressionStats(
            visual_in=own.visual_in,
            seq_len_per_layer=own.seq_len_per_layer,
            kv_len_per_layer=own.kv_len_per_layer,
            mlp_len_per_layer=own.mlp_len_per_layer,
        )
        merged.timings_ms = dict(own.timings_ms)
        reused = [c.stats.resolve().kv_reused_per_layer for c in self.rows]
        if any(reused):  # [layer][sample]: each row's own count (0 where a row reuses nothing)
            depth = max(len(r) for r in reused)
            merged.kv_reused_per_layer = [
                [r[layer][0] if layer < len(r) else 0 for r in reused] for layer in range(depth)
            ]
        for c in self.rows:
            s = c.stats
            merged.visual_after_stage1 += s.visual_after_stage1
            merged.visual_after_stage2 += s.visual_after_stage2
            merged.kept_patches += s.kept_patches
            merged.state_bytes += s.state_bytes or [0]
            for k, v in s.timings_ms.items():
                merged.timings_ms[k] = merged.timings_ms.get(k, 0.0) + v
        self.stats = merged
