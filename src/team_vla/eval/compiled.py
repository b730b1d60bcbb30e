"""``--compile MODE`` for a policy's model: compile in place, then warm the graphs up.

One call for the three commands that take the flag (``eval``, ``serve``, ``bench``): the
model is compiled with the method already attached (re-attaching re-plans the graphs), and
``model.warmup`` compiles every bucket's graphs before the first real query, so no query a
client or a rollout times pays for a compilation. The mode is part of the model id
(:func:`compile_tag`), hence of an eval's run key: compiled and eager episodes never mix on
resume, and a server's ``/info`` names it.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence


def compile_tag(mode: str | None) -> str:
    """What a compiled policy's model id carries (``"[compile=default]"``); "" when eager."""
    return "" if mode is None else f"[compile={mode}]"


def compile_and_warm_up(model: Any, mode: str | None, say: Callable[[str], None] | None = None,
                        buckets: Sequence[int] | None = None) -> dict[str, Any] | None:
    """Compile ``model`` in place (``team_vla.compile`` at ``buckets``, None: the default
    ladder) and warm it up (:func:`warm_up`); the warm-up's report, or None when ``mode`` is
    None (eager: nothing happens)."""
    if mode is None:
        return None
    import team_vla

    t0 = time.perf_counter()
    team_vla.compile(model, mode, buckets=buckets)
    return warm_up(model, say, started=t0)


def warm_up(model: Any, say: Callable[[str], None] | None = None, started: float | None = None) -> dict[str, Any]:
    """``model.warmup`` of a compiled model, each graph and the time it took told to ``say``;
    its report plus ``mode``, ``buckets`` and ``total_s`` (from ``started``, default now)."""
    tell = say or (lambda _msg: None)
    t0 = time.perf_counter() if started is None else started
    mode = model.compile_mode
    buckets = list(model.buckets) if getattr(model, "buckets", None) else None
    tell(f"compile {mode}: warming up the graphs of the sequence buckets {buckets}")
    report = dict(model.warmup(progress=lambda msg: tell(f"compile {mode}: {msg}")))
    total = time.perf_counter() - t0
    tell(f"compile {mode}: warmed up {report.get('graphs')} graph(s) in {float(report.get('seconds', total)):.1f} s "
         f"({total:.1f} s with the set-up)")
    return {"mode": mode, **report, "buckets": buckets, "total_s": total}
