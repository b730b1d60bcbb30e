"""The ladder of sequence widths a compiled forward pads to (``model.buckets``).

A compiled graph is specialised to its sequence width, and after a method shortens the
sequence the width varies from frame to frame (kept tokens, instruction length). Padding
every width up to the next rung of a small ladder bounds the graphs a suite meets; each
padded slot costs the FLOPs of a real token for nothing. The ladder is fine where widths
are small and geometric above (each rung at most ``ratio`` times the last, rounded up to a
multiple of ``align``), so the padding is at most ``ratio - 1`` of a layer's tokens, and it
tops out at the model's full sequence width (:meth:`sequence_width`; wider inputs run at
their own width: the compiled model's eager fallback).

The default ratio and alignment were chosen by ``benchmarks/bucket_ladder.py`` over the
widths TEAM and the plain model meet on LIBERO (docs/history.md, "The default bucket
ladder"; docs/bucket_ladder.json): of the candidates whose padding costs under 5 % of the
FLOPs for every model family, with and without TEAM, the one that meets the fewest graphs.
An eager model pads nothing by default (``model.buckets`` None): there the padding would
cost its 3-5 % of the FLOPs for nothing; ``team_vla.compile`` sets this ladder.
"""

from __future__ import annotations

import math
from typing import Protocol

__all__ = ["DEFAULT_ALIGN", "DEFAULT_RATIO", "SequenceShape", "default_buckets", "ladder"]

#: rungs are multiples of this (below ``align / (ratio - 1)`` the ladder steps by it)
DEFAULT_ALIGN = 8
#: each rung at most this times the one below it (above the fine part)
DEFAULT_RATIO = 1.1


class SequenceShape(Protocol):
    """What a model tells the ladder: its backbone's sequence width at its widest prompt."""

    def sequence_width(self, prompt_tokens: int | None = None) -> int: ...


def ladder(top: int, ratio: float = DEFAULT_RATIO, align: int = DEFAULT_ALIGN) -> tuple[int, ...]:
    """Increasing widths ``align, 2 align, ...`` then geometric by ``ratio`` (each rung rounded
    up to a multiple of ``align``), ending with ``top`` itself (the full width, unpadded).

    ``ratio`` 1 gives the plain multiples of ``align``."""
    if isinstance(top, bool) or not isinstance(top, int) or top < 1:
        raise ValueError(f"top must be an integer >= 1, got {top!r}")
    if isinstance(align, bool) or not isinstance(align, int) or align < 1:
        raise ValueError(f"align must be an integer >= 1, got {align!r}")
    if not isinstance(ratio, (int, float)) or isinstance(ratio, bool) or not 1.0 <= ratio <= 4.0:
        raise ValueError(f"ratio must be a number in [1, 4], got {ratio!r}")
    rungs: list[int] = []
    width = align
    while width < top:
        rungs.append(width)
        width = max(width + align, math.ceil(width * ratio / align) * align)
    rungs.append(top)
    return tuple(rungs)


def default_buckets(model: SequenceShape, ratio: float = DEFAULT_RATIO, align: int = DEFAULT_ALIGN) -> tuple[int, ...]:
    """The default ladder for ``model`` (OpenVLA-OFT, OpenVLA, pi0 / pi0.5): :func:`ladder` up to
    the model's full sequence width (``model.sequence_width()``)."""
    width = getattr(model, "sequence_width", None)
    if width is None:
        raise ValueError(f"{type(model).__name__} has no sequence_width(): cannot derive its bucket ladder")
    return ladder(int(width()), ratio, align)
