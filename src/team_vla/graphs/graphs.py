"""The compiled graphs of one model: its modules (towers, projector, head) and its layer runs.

Each graph is its own function object with its own code object (dynamo keeps one compile
cache per code object, so two graphs never share, or evict from, one cache), compiled
lazily at its first call with ``torch.compile(fullgraph=True)``. A layer run is compiled
only at a width of the model's bucket ladder; any other width runs eagerly (a method that
pads nothing, VLA-Cache, or a rebuilt layout, SparseVLM), and a width above the largest
bucket warns once per model.
"""

from __future__ import annotations

import time
import types
import warnings
from typing import Any, Callable

import torch

from team_vla.compress.segments import LayerPlan, plan_layers
from team_vla.graphs.counters import cache_entries, register_graph_code

#: entries (shapes) one graph function may compile: a ladder's rungs times a few batch sizes
RECOMPILE_LIMIT = 256
MODES = ("default", "max-autotune", "reduce-overhead")


def mode_uses_cudagraphs(mode: str) -> bool:
    """True if inductor's ``mode`` captures CUDA graphs (``torch._inductor.list_mode_options``)."""
    import torch._inductor

    return bool(torch._inductor.list_mode_options(mode).get("triton.cudagraphs", False))


def check_mode(mode: object) -> str:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    return mode  # type: ignore[return-value]


def graph_function(
    fn: Callable[..., Any], name: str, mode: str, dynamic: bool, backend: str = "inductor"
) -> tuple[Callable[..., Any], types.CodeType]:
    """``torch.compile(fullgraph=True)`` of a copy of ``fn`` under its own code object
    ``name``; returns the compiled function and that code object (its dynamo cache)."""
    code = fn.__code__.replace(co_name=name, co_qualname=name)
    register_graph_code(code)
    # dynamo keeps 8 entries per code object by default, and with fullgraph=True the 9th shape
    # is a hard error: a layer run meets one entry per bucket width and batch size, pi0's
    # denoising step one per combination of its prefix layers' widths
    dynamo_config = torch._dynamo.config
    dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, RECOMPILE_LIMIT)
    dynamo_config.accumulated_recompile_limit = max(dynamo_config.accumulated_recompile_limit, 4 * RECOMPILE_LIMIT)
    fresh = types.FunctionType(code, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    if backend == "inductor":
        return torch.compile(fresh, fullgraph=True, mode=mode, dynamic=dynamic), code
    return torch.compile(fresh, fullgraph=True, dynamic=dynamic, backend=backend), code


class ModelGraphs:
    """What ``team_vla.compile`` attaches to a model (``model._graphs``).

    ``backbone``: the layer stack, with ``span_function(start, end, keep_kv)`` (plain
    tensors in and out) and a ``span_runner`` slot this object fills; ``backend``: "inductor"
    (what ``mode`` applies to) or a dynamo test backend ("eager", "aot_eager").
    """

    def __init__(self, model: Any, backbone: Any, mode: str, dynamic: bool, backend: str = "inductor") -> None:
        self.model, self.backbone = model, backbone
        self.mode, self.dynamic, self.backend = check_mode(mode), bool(dynamic), backend
        self._modules: dict[str, Callable[..., Any]] = {}
        self._spans: dict[tuple[int, int, bool], Callable[..., Any]] = {}
        self._codes: list[Any] = []  # the code objects of both, for counting their entries
        self._warned = False
        #: (start, end, width, batch) of every layer run that went through a graph since the
        #: attached method was attached (what ``team-vla bench`` counts the buckets met from)
        self.met: set[tuple[int, int, int, int]] = set()
        backbone.span_runner = self.span

    @property
    def plan(self) -> LayerPlan:
        """The attached method's segment plan now (the loop makes it again at every forward,
        after the method's ``begin``, which may set the layers it acts at)."""
        return plan_layers(self.model.compressor, self.model.num_backbone_layers)

    def detach(self) -> None:
        """Back to the eager forward (the compiled functions are dropped)."""
        self.backbone.span_runner = None
        self._modules.clear()
        self._spans.clear()
        self._codes.clear()

    def replan(self) -> None:
        """A method was (re-)attached: its plan holds from the next forward (its runs compile
        at their first call; a run two methods share keeps its graphs); the runs met restart."""
        self.met = set()

    # ------------------------------------------------------------------ calls
    @property
    def uses_cudagraphs(self) -> bool:
        """Whether the mode captures CUDA graphs: inductor's own options for it say so
        (``reduce-overhead`` and ``max-autotune`` both set ``triton.cudagraphs``)."""
        return self.backend == "inductor" and mode_uses_cudagraphs(self.mode)

    def begin_forward(self) -> None:
        """A new forward starts: under a CUDA-graph mode the outputs of the last one may be
        overwritten from here on (what cudagraph trees call a new step)."""
        if self.uses_cudagraphs:
            torch.compiler.cudagraph_mark_step_begin()

    def run(self, name: str, module: Callable[..., Any], *args: Any) -> Any:
        """``module(*args)`` through its graph."""
        graph = self._modules.get(name)
        if graph is None:
            graph, code = graph_function(lambda *a: module(*a), name, self.mode, self.dynamic, self.backend)
            self._modules[name] = graph
            self._codes.append(code)
        return graph(*args)

    def span(self, start: int, end: int, batch: int, width: int, keep_kv: bool) -> Callable[..., Any] | None:
        """The graph of layers ``start..end-1`` for ``batch`` rows of ``width`` tokens, or None:
        run them eagerly."""
        buckets = self.model.buckets
        if not buckets or width not in buckets:
            if buckets and width > buckets[-1] and not self._warned:
                self._warned = True
                warnings.warn(
                    f"sequence width {width} is above the largest bucket {buckets[-1]} of {type(self.model).__name__}: "
                    "those layers run eagerly (pass a longer ladder to team_vla.compile(buckets=...))",
                    RuntimeWarning,
                    stacklevel=2,
                )
            return None
        key = (start, end, keep_kv)
        graph = self._spans.get(key)
        if graph is None:
            fn = self.backbone.span_function(start, end, keep_kv)
            name = f"layers_{start:02d}_{end:02d}" + ("_kv" if keep_kv else "")
            graph, code = graph_function(fn, name, self.mode, self.dynamic, self.backend)
            self._spans[key] = graph
            self._codes.append(code)
        self.met.add((start, end, width, batch))
        return graph

    # ------------------------------------------------------------------ warm-up
    def warmup(
        self, example: Any = None, progress: Callable[[str], None] | None = None, every_bucket: bool = True
    ) -> dict[str, Any]:
        """Compile what a suite meets: a forward on ``example`` (a dict of the model's forward
        inputs, or a list of them, e.g. a suite's first frames; None: the model's synthetic
        example) for the modules and the runs they meet, then, with ``every_bucket``, every
        run of the plan at every bucket width (batch of the first example). The method's
        episode state is reset afterwards (the warm-up queries are no episode)."""
        say = progress or (lambda msg: None)
        t0 = time.perf_counter()
        before = self._entries()
        examples = [self.model.warmup_example()] if example is None else [example] if isinstance(example, dict) else list(example)
        for n, inputs in enumerate(examples):
            say(f"forward {n + 1}/{len(examples)} (towers, projector, head, the runs it meets)")
            self.model.forward_tokens(**inputs)  # also sets the layers a method acts at (FastV's activity)
        batch = next(v for v in examples[0].values() if isinstance(v, torch.Tensor)).shape[0]
        # the prefill of an autoregressive model keeps its K/V, and so does pi0's prefix (keeps_kv)
        keep_kv = bool(getattr(self.backbone, "keeps_kv", getattr(self.backbone, "causal", False)))
        widths = list(self.model.buckets or ()) if every_bucket else sorted({w for _, _, w, _ in self.met})
        with torch.inference_mode():
            for start, end in self.plan.runs if every_bucket else ():
                for width in widths:
                    graph = self.span(start, end, batch, width, keep_kv)
                    if graph is None:
                        continue
                    say(f"layers {start}..{end - 1} at width {width}")
                    graph(*self.backbone.span_example(width, batch))
        self.model.reset()
        return {"graphs": self._entries() - before, "seconds": time.perf_counter() - t0, "widths": widths}

    def _entries(self) -> int:
        return sum(cache_entries(code) for code in self._codes)
