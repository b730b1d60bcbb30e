"""The one interface between a model's backbone loop and a token-compression method.

A model that supports compression runs its decoder layers as an explicit loop and calls,
for each forward pass::

    state = compressor.before_backbone(state)          # once, on the layer-0 input
    for i, layer in enumerate(layers):
        state = compressor.before_layer(i, state)      # every layer, usually a no-op
        state = layer(state, want_attention=i in compressor.attention_layers,
                      kv_hook=compressor if i in compressor.kv_layers else None)
        if i in compressor.attention_layers:
            compressor.after_attention(i, attention_probs, state)

so that every method (TEAM, FastV, ToMe, VLA-Cache, ...) plugs into every model without the
model knowing the method, and no method knows a model's token offsets: roles come from the
:class:`~team_vla.compress.layout.TokenLayout` carried in the state.

Hooks that a method needs, and what the model promises in return:

* ``before_backbone`` / ``before_layer`` may return a state with fewer positions (pruning,
  merging). The model re-derives the attention mask from ``state.layout.valid``, and the
  RoPE angles from ``state.position_ids`` (original positions are kept, so RoPE sees gaps).
* ``attention_layers``: layers whose attention probabilities (B, H, S, S) the method needs
  (FastV, SparseVLM). Only those layers leave SDPA for an explicit softmax; with
  ``probs_beside_sdpa`` they keep SDPA's output and compute the probabilities beside it.
* ``kv_layers`` + ``transform_kv``: a method may replace keys/values of a layer (after RoPE)
  without the model changing. It returns either ``(key, value)`` of the same shape, or
  ``(key, value, key_valid)`` with a *different* key set of S_k positions and its (B, S_k)
  validity: KV reuse (VLA-Cache) hands back the full sequence's keys/values, the computed
  tokens' fresh ones scattered into a cache that holds the tokens not computed at this layer.
  The layer's queries (its S tokens) then attend to those S_k keys; attention probabilities
  of that layer are (B, H, S, S_k). The loop records the keys each layer attended to in
  ``CompressionStats.kv_len_per_layer`` (the FLOPs of attention follow it).
* ``skip_layers``: layers the method removes (EfficientVLA's layer skipping); the loop treats
  them as the identity on the residual stream and records 0 tokens for them.
* ``SequenceState.attention_bias``: an additive per-key bias (ToMe's proportional attention,
  log of each merged token's size) that the model adds to every later layer's attention.
* ``reset``: the model's owner calls it at an episode boundary, for methods that keep state
  across frames (VLA-Cache, SpecPrune-VLA); ``model.reset()`` and the LIBERO policy's
  ``reset()`` call it. Such methods report the bytes they hold between queries in
  ``CompressionStats.state_bytes``.
* ``observe_actions``: the policy hands over the actions it is about to execute (env units),
  for methods whose next query depends on the robot's motion (SpecPrune-VLA's velocity switch).
  It may return how many of them to execute before the next query (SpecPrune-VLA's re-plan on
  entering precise mode); None (every method but that one) executes them all, as before.
* ``needs_step_frames`` + ``observe_step_frames``: a method that compares a query's frames
  with those of an earlier *env step* (SpecPrune-VLA's per-step buffer, 1-5 steps back) gets
  the frames of every executed step at which no query ran, from the LIBERO rollout and, over
  ``POST /observe``, from an ``eval --server`` client; other methods are never called.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence, Union

import torch
from torch import Tensor

from team_vla.compress.layout import HostCounts, Role, TokenLayout, gather_tokens


@dataclass
class SequenceState:
    """What flows through the backbone loop.

    Attributes:
        hidden: (B, S, D) hidden states entering the next layer.
        position_ids: (B, S) long, the original position of each token (RoPE input).
        layout: roles of the S positions.
        extras: model inputs a method may read (e.g. ``pixel_values`` for frame-difference
            methods). Never modified by the model after the call starts.
        attention_bias: optional (B, S) float, added to the attention logits of every query
            for key s (ToMe's log-size bias); None = no bias (the plain SDPA path).
    """

    hidden: Tensor
    position_ids: Tensor
    layout: TokenLayout
    extras: dict[str, Any] = field(default_factory=dict)
    attention_bias: Tensor | None = None

    def __post_init__(self) -> None:
        b, s = self.hidden.shape[:2]
        if self.position_ids.shape != (b, s):
            raise ValueError(
                f"position_ids has shape {tuple(self.position_ids.shape)}, expected {(b, s)}"
            )
        if self.layout.roles.shape != (b, s):
            raise ValueError(
                f"layout covers {tuple(self.layout.roles.shape)}, hidden states are {(b, s)}"
            )
        if self.attention_bias is not None and self.attention_bias.shape != (b, s):
            raise ValueError(
                f"attention_bias has shape {tuple(self.attention_bias.shape)}, expected {(b, s)}"
            )

    @property
    def valid(self) -> Tensor:
        return self.layout.valid

    def padded_to(self, width: int) -> "SequenceState":
        """This state with padding positions appended up to ``width`` (zero hidden states,
        position 0, PAD roles): attention masks them as keys, so the real tokens' results
        do not change."""
        extra = width - self.hidden.shape[1]
        if extra <= 0:
            return self
        b, _, d = self.hidden.shape
        hidden = torch.cat([self.hidden, self.hidden.new_zeros(b, extra, d)], dim=1)
        position_ids = torch.cat([self.position_ids, self.position_ids.new_zeros(b, extra)], dim=1)
        bias = self.attention_bias
        if bias is not None:
            bias = torch.cat([bias, bias.new_zeros(b, extra)], dim=1)
        return replace(self, hidden=hidden, position_ids=position_ids, layout=self.layout.padded_to(width), attention_bias=bias)

    def select(self, keep: Tensor, host: HostCounts | None = None) -> "SequenceState":
        """Keep the positions where ``keep`` (B, S) is True; rows are packed and padded.

        ``host``: the per-row role counts of the kept positions when the caller knows them
        (no device read); otherwise they are read once here (which also fixes the new width).
        """
        layout = self.layout
        if host is None:
            host = HostCounts.of(layout.roles, layout.readout, keep & layout.valid)
        if host == layout.known_host() and not layout.padded and layout.bucket_width(layout.seq_len) == layout.seq_len:
            # nothing removed and no padding to pack away (pi0's masked camera slots are
            # padding inside the row): keep the very same tensors (bit-identical path)
            return self
        index, valid = layout.pack_index(keep, host.lengths(), layout.bucket_width(max(host.lengths(), default=0)))
        return self.take(index, valid, host)

    def take(self, index: Tensor, valid: Tensor, host: HostCounts | None = None) -> "SequenceState":
        """The sequence ``old[:, index]`` (B, S') with ``~valid`` slots as padding: any order
        (ToMe's code order puts the unmerged tokens before the merged ones). ``host``: the
        kept positions' role counts when the caller knows them. The result is padded up to
        the layout's next bucket width."""
        layout = self.layout
        width = layout.bucket_width(index.shape[1])
        if width > index.shape[1]:
            pad = width - index.shape[1]
            index = torch.cat([index, index.new_zeros(index.shape[0], pad)], dim=1)
            valid = torch.cat([valid, valid.new_zeros(valid.shape[0], pad)], dim=1)
        hidden = gather_tokens(self.hidden, index)
        hidden = torch.where(valid.unsqueeze(-1), hidden, torch.zeros_like(hidden))
        position_ids = torch.where(valid, gather_tokens(self.position_ids, index), 0)
        bias = self.attention_bias
        if bias is not None:
            bias = torch.where(valid, gather_tokens(bias, index), torch.zeros((), dtype=bias.dtype, device=bias.device))
        return replace(
            self, hidden=hidden, position_ids=position_ids, layout=layout.gather(index, valid, host).with_host(),
            attention_bias=bias,
        )


#: a value recorded during the forward and converted when first read: a device tensor
#: (``.tolist()``) or a function of device tensors (called then)
Deferred = Union[Tensor, Callable[[], Any]]


@dataclass
class CompressionStats:
    """Accounting of the last forward pass (per sample where it varies).

    Nothing here reads the device during the forward: the loop and the methods record device
    tensors (:meth:`defer`, :meth:`append_layer`) and CUDA events (:meth:`add_events`), and
    :meth:`resolve` converts every pending value at once, in one transfer, after the forward
    (``model.last_stats`` resolves when read; the eval store and the server read that after
    the actions). Until then a deferred field holds None (a per-layer series, None entries).
    """

    visual_in: list[int] = field(default_factory=list)
    visual_after_stage1: list[list[int]] = field(default_factory=list)  # [sample][view]
    visual_after_stage2: list[int] = field(default_factory=list)
    seq_len_per_layer: list[list[int]] = field(default_factory=list)  # [layer][sample]
    timings_ms: dict[str, float] = field(default_factory=dict)
    kept_patches: list[list[list[int]]] = field(default_factory=list)  # [sample][view] -> patch ids
    #: [layer][sample] keys each layer's queries attended to (= seq_len_per_layer unless a
    #: method extended the key set through transform_kv; 0 for a skipped layer)
    kv_len_per_layer: list[list[int]] = field(default_factory=list)
    #: [layer][sample] tokens whose keys/values came from an earlier query (KV reuse)
    kv_reused_per_layer: list[list[int]] = field(default_factory=list)
    #: [layer][sample] tokens each layer's MLP ran on (= seq_len_per_layer unless the method
    #: changed the sequence between the layer's attention and its MLP; 0 for a skipped layer)
    mlp_len_per_layer: list[list[int]] = field(default_factory=list)
    #: [layer][sample] prefill keys each autoregressive decode step reads from that layer's
    #: KV cache (the original OpenVLA; 0 for a skipped layer, empty for one-pass models)
    decode_kv_len_per_layer: list[list[int]] = field(default_factory=list)
    #: [sample] bytes the method holds between queries of an episode (frames, caches, maps)
    state_bytes: list[int] = field(default_factory=list)
    #: method-specific per-forward facts, JSON-friendly (e.g. a temporal method's mode)
    info: dict[str, Any] = field(default_factory=dict)
    #: (field, slot in its series or None for the whole field, value) converted by resolve()
    _pending: list[tuple[str, int | None, Deferred]] = field(default_factory=list, repr=False, compare=False)
    #: (stage, start event, end event) added to ``timings_ms`` by resolve()
    _events: list[tuple[str, Any, Any]] = field(default_factory=list, repr=False, compare=False)

    def add_time(self, key: str, ms: float) -> None:
        """Add ``ms`` to stage ``key`` (a host-timed stage: nothing to wait for)."""
        self.timings_ms[key] = self.timings_ms.get(key, 0.0) + ms

    def add_events(self, key: str, start: Any, end: Any) -> None:
        """Add the time between two recorded CUDA events to stage ``key`` at :meth:`resolve`
        (after the forward: recording an event does not wait for the device)."""
        self._events.append((key, start, end))

    def take_timings(self, other: "CompressionStats") -> None:
        """Add ``other``'s stage times to these, its pending events still pending (no wait)."""
        for key, ms in other.timings_ms.items():
            self.add_time(key, ms)
        self._events.extend(other._events)
        other._events = []

    def defer(self, name: str, value: Deferred) -> None:
        """Set field ``name`` to ``value`` (a device tensor, or a function of some) at :meth:`resolve`."""
        self._pending.append((name, None, value))
        setattr(self, name, None)

    def append_layer(self, name: str, value: Sequence[int] | Tensor) -> None:
        """Append one layer's per-sample entry to the per-layer series ``name`` (host ints, or a
        (B,) device tensor converted at :meth:`resolve`)."""
        series = getattr(self, name)
        if isinstance(value, Tensor):
            self._pending.append((name, len(series), value))
            series.append(None)
        else:
            series.append(list(value))

    @property
    def pending(self) -> bool:
        """Whether some value still waits for :meth:`resolve`."""
        return bool(self._pending or self._events)

    def resolve(self) -> "CompressionStats":
        """Convert every pending value (the tensors in one device-to-host transfer, then the
        CUDA events' times); returns these stats. Nothing pending: no device read."""
        pending, self._pending = self._pending, []
        tensors = [v for _, _, v in pending if isinstance(v, Tensor)]
        flat = torch.cat([t.reshape(-1).to(torch.long) for t in tensors]).tolist() if tensors else []
        at = 0
        for name, slot, value in pending:
            if isinstance(value, Tensor):
                n = value.numel()
                chunk = flat[at : at + n]
                at += n
                host: Any = _unflatten(chunk, tuple(value.shape))
            else:
                host = value()
            if slot is None:
                setattr(self, name, host)
            else:
                getattr(self, name)[slot] = host
        events, self._events = self._events, []
        if events:
            events[-1][2].synchronize()  # the last recorded: every earlier one has completed too
        for key, start, end in events:
            self.add_time(key, float(start.elapsed_time(end)))
        return self

    def as_dict(self) -> dict[str, Any]:
        """Every field as plain JSON-friendly values (resolved first)."""
        self.resolve()
        return {
            "visual_in": self.visual_in,
            "visual_after_stage1": self.visual_after_stage1,
            "visual_after_stage2": self.visual_after_stage2,
            "seq_len_per_layer": self.seq_len_per_layer,
            "kv_len_per_layer": self.kv_len_per_layer,
            "kv_reused_per_layer": self.kv_reused_per_layer,
            "mlp_len_per_layer": self.mlp_len_per_layer,
            "decode_kv_len_per_layer": self.decode_kv_len_per_layer,
            "state_bytes": self.state_bytes,
            "info": dict(self.info),
            "timings_ms": dict(self.timings_ms),
        }


def _unflatten(flat: list[int], shape: tuple[int, ...]) -> Any:
    if not shape:
        return flat[0]
    if len(shape) == 1:
        return flat
    step = len(flat) // shape[0] if shape[0] else 0
    return [_unflatten(flat[i * step : (i + 1) * step], shape[1:]) for i in range(shape[0])]



class Compressor:
    """Base class: the identity method. Subclasses override the hooks they need."""

    name: str = "none"
    #: layers whose attention probabilities the method needs (the model computes them only there)
    attention_layers: frozenset[int] = frozenset()
    #: layers whose keys/values the method may rewrite through :meth:`transform_kv`
    kv_layers: frozenset[int] = frozenset()
    #: True if the method reads INSTRUCTION (vs TEMPLATE) roles: the model then refuses a
    #: prompt whose roles it can only guess (see ``default_prompt_roles``)
    needs_instruction_roles: bool = False
    #: layers the method removes: the loop skips them (identity on the residual stream)
    skip_layers: frozenset[int] = frozenset()
    #: layers at which the loop calls :meth:`before_mlp`, between the attention residual and
    #: the MLP (ToMe merges there); disjoint from ``attention_layers``
    mlp_layers: frozenset[int] = frozenset()
    #: True: at ``attention_layers`` the output still comes from SDPA (bit for bit the plain
    #: path) and the probabilities are computed beside it (one extra QK^T + softmax); False:
    #: the output is ``probs @ V`` from the explicit softmax (the FastV-style eager path)
    probs_beside_sdpa: bool = False
    #: True if the method reads the 0-255 camera frames of the forward (``extras["frames"]``):
    #: the model recovers them from its pixel values only then, and a model that cannot
    #: (``CompressorHost.passes_frames`` False) refuses the method when it is attached
    needs_frames: bool = False
    #: True if the method also reads the frames of the env steps between its queries
    #: (:meth:`observe_step_frames`); the rollout then processes every step's observation
    needs_step_frames: bool = False
    #: False for a method that indexes its own state by the unpadded sequence (VLA-Cache's
    #: KV cache): the model then pads nothing to buckets while it is attached
    pads_to_buckets: bool = True

    def __init__(self) -> None:
        self.stats = CompressionStats()

    # -- where the hooks act (what a compiled forward plans its graphs around) -------
    @property
    def before_layers(self) -> frozenset[int] | None:
        """Layers at which :meth:`before_layer` may change the state; None: any layer (a
        method that overrides ``before_layer`` without saying where). A compiled forward
        (``team_vla.compile``) runs the layers between two of them as one graph and calls
        ``before_layer`` only there, so a method must list every layer it acts at."""
        return None if type(self).before_layer is not Compressor.before_layer else frozenset()

    @property
    def hook_layers(self) -> frozenset[int] | None:
        """Every layer where a hook of this method acts (probabilities, keys/values, MLP input,
        removed layers, ``before_layer``); None: any layer. What the compiled forward's
        segment plan (:func:`team_vla.compress.segments.plan_layers`) splits at."""
        before = self.before_layers
        if before is None:
            return None
        return frozenset(self.attention_layers | self.kv_layers | self.mlp_layers | self.skip_layers | before)

    # -- lifecycle -------------------------------------------------------------------
    def check_model(self, num_layers: int) -> None:
        """Raise ``ValueError`` if this method cannot run on a backbone of ``num_layers``."""

    def reset(self) -> None:
        """Forget per-episode state (called between episodes)."""

    def begin(self, state: SequenceState) -> None:
        """Start accounting a new forward pass."""
        self.stats = CompressionStats()
        if state.layout.host is not None:
            self.stats.visual_in = list(state.layout.host.count(Role.VISUAL))
        else:
            self.stats.defer("visual_in", state.layout.count(Role.VISUAL))

    # -- hooks -------------------------------------------------------------------------
    def before_backbone(self, state: SequenceState) -> SequenceState:
        return state

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        return state

    def before_mlp(self, layer: int, state: SequenceState) -> SequenceState:
        """At ``mlp_layers``: the state after ``layer``'s attention residual -> the tokens its
        MLP runs on (it may remove or merge tokens, as ``before_layer`` may)."""
        return state

    def after_attention(self, layer: int, probs: Tensor, state: SequenceState) -> None:
        """Receive (B, H, S, S) attention probabilities of ``layer`` (rows: queries)."""

    def transform_kv(
        self, layer: int, key: Tensor, value: Tensor, state: SequenceState
    ) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
        """(B, H_kv, S, hd) keys/values after RoPE -> the same shape, or ``(key, value,
        key_valid)`` over another key set of S_k positions with its (B, S_k) bool validity."""
        return key, value

    def observe_actions(self, actions: Any) -> int | None:
        """The (K, action_dim) actions, env units, the policy will execute before its next query;
        returns how many of them to execute (the rest are dropped and the policy re-queries),
        None for all of them."""
        return None

    def observe_step_frames(self, frames: Tensor) -> None:
        """(V, 3, H, W) 0-255 frames of an env step executed without a query (the frames a query
        at that step would have seen), for a method with ``needs_step_frames``."""

    def end(self, state: SequenceState) -> None:
        """Called after the last layer (before the final norm)."""


class Timer:
    """Time one stage of a forward (vision, backbone, head, a method's own work) into
    ``stats.timings_ms[key]`` (ms, summed over repeats of the key).

    On CUDA it records a pair of CUDA events on the current stream and never waits: the
    elapsed times are read at the first read of ``timings_ms``, after the forward, with one
    wait for the last event. (Synchronising around every stage drained the queue 8-12 times a
    forward, which slowed the short compressed and compiled forwards most.) The time is the
    device's, from the stage's first queued kernel to its last, so host work inside a stage
    that the device does not wait for is not in it. On the CPU it is wall-clock
    (``perf_counter``), the work being done when the call returns.
    """

    def __init__(self, stats: CompressionStats, key: str, device: torch.device) -> None:
        self.stats, self.key, self.device = stats, key, device

    def __enter__(self) -> "Timer":
        if self.device.type == "cuda":
            self.start = torch.cuda.Event(enable_timing=True)
            self.start.record()
        else:
            self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.device.type == "cuda":
            end = torch.cuda.Event(enable_timing=True)
            end.record()
            self.stats.add_events(self.key, self.start, end)
        else:
            self.stats.add_time(self.key, (time.perf_counter() - self.t0) * 1e3)
