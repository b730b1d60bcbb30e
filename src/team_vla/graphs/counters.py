"""How many graphs torch.compile made, read from ``torch._dynamo``'s own counters.

``recompiles`` counts, over every graph function ``team_vla.compile`` created in this
process, the cache entries beyond each function's first: a new width, batch size or dtype
met by a graph that already had one (what the bucket ladder is there to bound).
"""

from __future__ import annotations

from types import CodeType

#: the code objects of the graph functions made so far (dynamo keeps its cache per code object)
_ALL: list[CodeType] = []


def register_graph_code(code: CodeType) -> None:
    """Count ``code``'s compiled entries in :func:`compile_counters`."""
    _ALL.append(code)


def cache_entries(code: CodeType) -> int:
    """Compiled entries dynamo holds for ``code`` (one per guard set it met)."""
    from torch._C._dynamo.eval_frame import _debug_get_cache_entry_list

    return len(_debug_get_cache_entry_list(code))


def compile_counters() -> dict[str, int]:
    """``{"graphs", "graph_breaks", "frames", "recompiles", "functions"}`` so far in this process.

    ``graphs``: FX graphs dynamo captured (``stats.unique_graphs``); ``graph_breaks``: the
    breaks it recorded (always 0 under ``fullgraph=True``, which raises instead);
    ``frames``: compiled entries of team-vla's graph functions; ``recompiles``: those beyond
    each function's first; ``functions``: graph functions that compiled at least once."""
    from torch._dynamo.utils import counters

    entries = [cache_entries(code) for code in _ALL]
    return {
        "graphs": int(counters["stats"]["unique_graphs"]),
        "graph_breaks": int(sum(counters["graph_break"].values())),
        "frames": sum(entries),
        "recompiles": sum(max(0, n - 1) for n in entries),
        "functions": sum(1 for n in entries if n),
    }
