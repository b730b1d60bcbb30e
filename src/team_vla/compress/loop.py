"""The layer loop every model family runs: the compressor contract, written once.

OpenVLA-OFT's Llama backbone and pi0's PaliGemma prefix call a method's hooks in the same
order: ``begin``, ``before_backbone``, then for each layer ``before_layer``, the layer, and
``after_attention`` where the method asked for probabilities, then ``end``; at
``mlp_layers`` each layer calls :func:`before_mlp` between its attention residual and its
MLP. Only what one layer computes differs between the families (OFT's layer returns
hidden states, pi0's also hands its keys/values to the action expert); each model passes
that as a ``LayerStep``. So a method written against one model runs on the other with the
same hook order.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, Generic, Sequence, TypeVar

from torch import Tensor

from team_vla.compress.base import CompressionStats, Compressor, SequenceState, Timer
from team_vla.compress.layout import TokenLayout
from team_vla.compress.segments import plan_layers

#: (layer index, state after ``before_layer``, whether the method wants this layer's
#: attention probabilities) -> (state after the layer, the (B, H, S, S_k) probabilities or
#: None for a layer that ran no attention, True to stop after this layer)
LayerStep = Callable[[int, SequenceState, bool], "tuple[SequenceState, Tensor | None, bool]"]

#: (first layer, end layer, state after the first layer's ``before_layer``) -> the state after
#: layers first..end-1 run as one graph (no hook acts inside), or None to run them eagerly
SpanStep = Callable[[int, int, SequenceState], "SequenceState | None"]

T = TypeVar("T")


def run_layers(
    state: SequenceState,
    compressor: Compressor,
    num_layers: int,
    step: LayerStep,
    layer_stats: CompressionStats | None = None,
    label: str = "backbone",
    span: SpanStep | None = None,
) -> SequenceState:
    """Run ``num_layers`` layers under ``compressor``'s hooks; the state after the last one.

    ``layer_stats``: when given, the wall time of each layer (hooks included) is added under
    ``<label>.layerNN`` (benchmarks; synchronises CUDA per layer).
    ``span``: a compiled model's runner of a hook-free run of layers (:class:`SpanStep`);
    each run of the method's plan (:func:`~team_vla.compress.segments.plan_layers`, made
    after ``before_backbone``, which may set the layers a method acts at) goes through it,
    the hook layers through ``step``. Not used with ``layer_stats`` (no per-layer time).
    """
    compressor.begin(state)
    state = compressor.before_backbone(state)
    plan = plan_layers(compressor, num_layers) if span is not None and layer_stats is None else None
    i = 0
    while i < num_layers:
        end = plan.run_from(i) if plan is not None else None
        if end is not None:
            assert span is not None
            state = compressor.before_layer(i, state)
            out = span(i, end, state)
            if out is not None:
                state, i = out, end
                continue
            # the runner declined (a width it does not compile): this layer eagerly, and so on
        state, stop = _step_layer(i, state, compressor, step, layer_stats, label, before=end is None)
        i += 1
        if stop:
            break
    compressor.end(state)
    return state


def _step_layer(
    i: int, state: SequenceState, compressor: Compressor, step: LayerStep, layer_stats: CompressionStats | None,
    label: str, before: bool = True,
) -> tuple[SequenceState, bool]:
    """One layer the eager way: ``before_layer`` (unless already run), the layer, ``after_attention``."""
    timer = (
        Timer(layer_stats, f"{label}.layer{i:02d}", state.hidden.device)
        if layer_stats is not None
        else contextlib.nullcontext()
    )
    with timer:
        if before:
            state = compressor.before_layer(i, state)
        want = i in compressor.attention_layers
        if want and i in compressor.mlp_layers:
            raise ValueError(
                f"method {compressor.name!r} asks for layer {i}'s attention probabilities and changes its tokens "
                "before the MLP (mlp_layers): the probabilities would not match the state it receives"
            )
        state, probs, stop = step(i, state, want)
        if want and probs is not None:
            compressor.after_attention(i, probs, state)
    return state, stop


def layer_lengths(layout: TokenLayout) -> Sequence[int] | Tensor:
    """Per-sample real lengths for a per-layer series: the layout's host counts when it
    carries them, else its (B,) device lengths (converted when the stats are read)."""
    return layout.host.lengths() if layout.host is not None else layout.lengths()


def before_mlp(
    compressor: Compressor, layer: int, state: SequenceState, seq_len: Sequence[int] | Tensor
) -> SequenceState:
    """The tokens ``layer``'s MLP runs on: ``compressor.before_mlp`` at its ``mlp_layers``, the
    state as it is elsewhere; records ``mlp_len_per_layer`` (``seq_len``, the layer's input
    lengths, when nothing changed). Reads nothing from the device."""
    out = compressor.before_mlp(layer, state) if layer in compressor.mlp_layers else state
    compressor.stats.append_layer("mlp_len_per_layer", layer_lengths(out.layout) if out is not state else seq_len)
    return out


class WhenReplaced(Generic[T]):
    """A value derived from some objects, recomputed only when one of them is replaced by
    another object: RoPE tables when a hook changed the positions, key masks when it changed
    the layout. Identity, not equality: comparing tensors would cost what it saves."""

    def __init__(self, derive: Callable[..., T]) -> None:
        self._derive = derive
        self._inputs: tuple[Any, ...] | None = None
        self._value: T | None = None

    def __call__(self, *inputs: Any) -> T:
        if self._inputs is None or len(inputs) != len(self._inputs) or any(
            a is not b for a, b in zip(inputs, self._inputs)
        ):
            self._value = self._derive(*inputs)
            self._inputs = inputs
        return self._value  # type: ignore[return-value]
