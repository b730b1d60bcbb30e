"""Which visual tokens any method keeps at each of its pruning points, for one query.

:class:`KeptSetRecorder` wraps a compressor and hands every hook through unchanged; after
``before_backbone`` and each ``before_layer`` it notes the visual tokens (view, patch)
left in the sequence whenever they changed. So it needs nothing from the method itself
(FastV, SparseVLM, ToMe, ... record no kept set of their own) and cannot change what the
method does: the wrapped compressor computes, the recorder only reads layouts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from torch import Tensor

from team_vla.compress.api import compressed
from team_vla.compress.base import CompressionStats, Compressor, SequenceState
from team_vla.compress.layout import TokenLayout

__all__ = ["KeptSet", "KeptSetRecorder", "trace_kept"]


@dataclass(frozen=True)
class KeptSet:
    """The visual tokens entering decoder layer ``layer`` after a method changed them.

    Attributes:
        layer: 0-based layer whose input this is (0: the method cut before the backbone).
        kept: (V, p, p) bool, the patches still in the sequence (ToMe: the merge
            destinations, which carry their own patch's place).
        unplaced: (V,) visual tokens with no patch of their own (SparseVLM's recycled
            cluster means), by the view they were placed in.
    """

    layer: int
    kept: np.ndarray
    unplaced: np.ndarray

    @property
    def count(self) -> int:
        return int(self.kept.sum() + self.unplaced.sum())


def _kept_grid(layout: TokenLayout, sample: int = 0) -> tuple[np.ndarray, np.ndarray]:
    g, v = layout.grid, layout.num_views
    vis = layout.visual[sample]
    views = layout.views[sample][vis].cpu().numpy()
    patches = layout.patches[sample][vis].cpu().numpy()
    kept = np.zeros((v, g * g), dtype=bool)
    placed = patches >= 0
    kept[views[placed], patches[placed]] = True
    unplaced = np.bincount(views[~placed], minlength=v).astype(np.int64)
    return kept.reshape(v, g, g), unplaced


class KeptSetRecorder(Compressor):
    """``inner`` with its kept visual set noted at every pruning point (sample 0)."""

    def __init__(self, inner: Compressor) -> None:  # no super().__init__(): stats live in inner
        if not isinstance(inner, Compressor):
            raise ValueError(f"inner must be a team_vla Compressor, got {type(inner).__name__}")
        self.inner = inner
        self.points: list[KeptSet] = []
        self.visual_in: KeptSet | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    # the loop reads these on the compressor it holds: all of them are the method's own
    @property
    def name(self) -> str:  # type: ignore[override]
        return self.inner.name

    @property
    def stats(self) -> CompressionStats:  # type: ignore[override]
        return self.inner.stats

    @stats.setter
    def stats(self, value: CompressionStats) -> None:
        self.inner.stats = value

    @property
    def attention_layers(self) -> frozenset[int]:  # type: ignore[override]
        return self.inner.attention_layers

    @property
    def kv_layers(self) -> frozenset[int]:  # type: ignore[override]
        return self.inner.kv_layers

    @property
    def skip_layers(self) -> frozenset[int]:  # type: ignore[override]
        return self.inner.skip_layers

    @property
    def needs_instruction_roles(self) -> bool:  # type: ignore[override]
        return self.inner.needs_instruction_roles

    @property
    def needs_frames(self) -> bool:  # type: ignore[override]
        return self.inner.needs_frames

    @property
    def before_layers(self) -> frozenset[int] | None:  # type: ignore[override]
        return self.inner.before_layers

    @property
    def mlp_layers(self) -> frozenset[int]:  # type: ignore[override]
        return self.inner.mlp_layers

    def check_model(self, num_layers: int) -> None:
        self.inner.check_model(num_layers)

    def reset(self) -> None:
        self.inner.reset()

    def begin(self, state: SequenceState) -> None:
        self.inner.begin(state)
        kept, unplaced = _kept_grid(state.layout)
        self.visual_in = KeptSet(0, kept, unplaced)
        self.points = []
        self._last = (kept, unplaced)

    def _note(self, layer: int, state: SequenceState) -> None:
        kept, unplaced = _kept_grid(state.layout)
        assert self._last is not None, "begin() runs before the hooks"
        if not (np.array_equal(kept, self._last[0]) and np.array_equal(unplaced, self._last[1])):
            self.points.append(KeptSet(layer, kept, unplaced))
            self._last = (kept, unplaced)

    def before_backbone(self, state: SequenceState) -> SequenceState:
        out = self.inner.before_backbone(state)
        self._note(0, out)
        return out

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        out = self.inner.before_layer(layer, state)
        if out.layout is not state.layout:
            self._note(layer, out)
        return out

    def before_mlp(self, layer: int, state: SequenceState) -> SequenceState:
        out = self.inner.before_mlp(layer, state)
        if out.layout is not state.layout:  # a cut inside layer l: what enters layer l + 1
            self._note(layer + 1, out)
        return out

    def after_attention(self, layer: int, probs: Tensor, state: SequenceState) -> None:
        self.inner.after_attention(layer, probs, state)

    def transform_kv(self, layer: int, key: Tensor, value: Tensor, state: SequenceState) -> tuple[Tensor, Tensor]:
        return self.inner.transform_kv(layer, key, value, state)

    def end(self, state: SequenceState) -> None:
        self.inner.end(state)


def trace_kept(model: object, compressor: Compressor, forward: Callable[[], object]) -> tuple[KeptSet, list[KeptSet]]:
    """(the visual input, the kept set after each pruning point) of ``compressor`` on the
    one query ``forward()`` runs through ``model``; the model's own method is restored."""
    recorder = KeptSetRecorder(compressor)
    with compressed(model, recorder):  # type: ignore[arg-type]
        forward()
    if recorder.visual_in is None:
        raise ValueError("forward() ran no forward pass through the model")
    return recorder.visual_in, list(recorder.points)
