"""``team_vla.compile(model, ...)``: the compiled forward of a model, in place."""

from __future__ import annotations

import contextlib
from typing import Any, Iterator, Sequence

from team_vla.graphs.graphs import ModelGraphs, check_mode


def default_ladder(model: Any) -> tuple[int, ...]:
    """The bucket ladder when none is given: ``team_vla.compress.buckets.default_buckets``
    where it exists, else the model's own ``buckets``, else multiples of 32 up to the visual
    tokens plus 256 (a provisional ladder)."""
    try:
        from team_vla.compress.buckets import default_buckets  # type: ignore[import-not-found]
    except ImportError:
        default_buckets = None
    if default_buckets is not None:
        return tuple(default_buckets(model))
    if model.buckets:
        return tuple(model.buckets)
    config = model.config
    visual = getattr(config, "num_images", 1) * model.vision_backbone.grid ** 2
    return tuple(range(32, visual + 256 + 1, 32))


def compile(  # noqa: A001 (team_vla.compile is the public name)
    model: Any,
    mode: str = "default",
    buckets: Sequence[int] | None = None,
    dynamic: bool = False,
    *,
    backend: str = "inductor",
) -> Any:
    """Compile ``model`` in place (``torch.compile(fullgraph=True)`` of its vision towers,
    projector, head and each hook-free run of backbone layers of the attached method) and
    return it. The graphs compile at their first call (or :meth:`warmup`).

    ``mode``: "default", "max-autotune" or "reduce-overhead" (CUDA graphs on a GPU);
    ``buckets``: the sequence widths the layer runs compile at (sets ``model.buckets``;
    None: :func:`default_ladder`); ``dynamic``: torch.compile's ``dynamic``; ``backend``:
    "inductor", or a dynamo test backend ("eager", "aot_eager": tracing only, for tests).
    """
    check_mode(mode)
    model.buckets = default_ladder(model) if buckets is None else buckets
    if getattr(model, "_graphs", None) is not None:
        model._graphs.detach()
    model._graphs = ModelGraphs(model, model.graph_backbone, mode, dynamic, backend)
    return model


def decompile(model: Any) -> Any:
    """Back to the eager forward (``model.buckets`` stays as it is)."""
    if getattr(model, "_graphs", None) is not None:
        model._graphs.detach()
        model._graphs = None
    return model


@contextlib.contextmanager
def eager_forward(model: Any) -> Iterator[Any]:
    """Inside the block a compiled model runs eagerly, its graphs kept for after (side-by-side
    comparisons and benchmarks on one model)."""
    graphs = getattr(model, "_graphs", None)
    if graphs is None:
        yield model
        return
    model._graphs, graphs.backbone.span_runner = None, None
    try:
        yield model
    finally:
        model._graphs, graphs.backbone.span_runner = graphs, graphs.span
