"""What a model needs to carry a compressor: one checked attachment point and an episode reset.

Both model families mix this in, so attaching a method (``team_vla.compress``) checks it
against the model's depth the same way everywhere, and ``model.reset()`` (called by the
rollout at every episode start) clears per-episode compressor state (the frames and caches
of the temporal methods) the same way everywhere.
"""

from __future__ import annotations

from typing import Any, Callable

from team_vla.compress.base import CompressionStats, Compressor
from team_vla.compress.layout import check_buckets


class CompressorHost:
    """Mixin for a model whose backbone loop calls ``self.compressor``'s hooks.

    The model sets ``self._compressor = Compressor()`` (no compression) in its constructor
    and defines ``num_backbone_layers``: the layers a method's layer options refer to.
    """

    _compressor: Compressor
    num_backbone_layers: int  # a property of each model
    #: True if the forward can hand a method its 0-255 camera frames (``extras["frames"]``)
    passes_frames: bool = False

    _last_stats: CompressionStats | None = None

    @property
    def last_stats(self) -> CompressionStats:
        """The accounting of the last forward, resolved (its device values read, in one
        transfer) here, when first read after the forward: the forward itself reads nothing."""
        if self._last_stats is None:
            self._last_stats = CompressionStats()
        return self._last_stats.resolve()

    @last_stats.setter
    def last_stats(self, value: CompressionStats) -> None:
        self._last_stats = value

    #: sequence widths the layer loop pads to (the prompt, and every sequence a method
    #: shortens), so that a compiled forward meets few shapes; None: no padding
    _buckets: tuple[int, ...] | None = None

    @property
    def buckets(self) -> tuple[int, ...] | None:
        return self._buckets

    @buckets.setter
    def buckets(self, value: object) -> None:
        self._buckets = check_buckets(value)

    #: the compiled graphs ``team_vla.compile`` attached (``team_vla.graphs.ModelGraphs``);
    #: None: the eager forward
    _graphs: Any = None

    @property
    def compile_mode(self) -> str | None:
        """The ``team_vla.compile`` mode, or None when the model runs eagerly."""
        return None if self._graphs is None else self._graphs.mode

    def warmup(
        self, example: Any = None, *, progress: Callable[[str], None] | None = None, every_bucket: bool = True
    ) -> dict[str, Any]:
        """Compile the graphs the buckets need (a compiled model only): a forward on ``example``
        (a dict of ``forward_tokens`` inputs or a list of them; None: a synthetic query), then,
        with ``every_bucket``, every layer run of the attached method at every bucket width
        (False: only what the examples met). Resets the method's episode state afterwards.
        ``progress(msg)`` is called per graph; returns ``{"graphs": int, "seconds": float,
        "widths": [int, ...]}`` (the widths compiled)."""
        if self._graphs is None:
            raise RuntimeError(f"{type(self).__name__}.warmup needs a compiled model: call team_vla.compile(model) first")
        return self._graphs.warmup(example, progress, every_bucket)

    def begin_graphs(self) -> None:
        """Called at the start of every forward: a compiled model starts a new graph step."""
        if self._graphs is not None:
            self._graphs.begin_forward()

    def run_graph(self, name: str, module: Callable[..., Any], *args: Any) -> Any:
        """``module(*args)``: through its compiled graph ``name`` when the model is compiled."""
        return module(*args) if self._graphs is None else self._graphs.run(name, module, *args)

    @property
    def compressor(self) -> Compressor:
        return self._compressor

    @compressor.setter
    def compressor(self, value: Compressor) -> None:
        if not isinstance(value, Compressor):
            raise ValueError(f"compressor must be a team_vla Compressor, got {type(value).__name__}")
        value.check_model(self.num_backbone_layers)
        if value.needs_frames and not self.passes_frames:
            raise ValueError(
                f"method {value.name!r} compares the frames of consecutive queries, but {type(self).__name__} "
                "does not pass its camera frames to a compressor (OpenVLA-OFT does; pi0 does not)"
            )
        self._compressor = value
        if self._graphs is not None:
            self._graphs.replan()  # the new method's hook layers split the layer runs

    def reset(self) -> None:
        """Episode boundary: forget per-episode compressor state (frames, caches of temporal methods)."""
        self._compressor.reset()
