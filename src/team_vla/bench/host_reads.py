"""Counting a forward's device reads: the Tensor methods that wait for the device.

A read is any call of ``Tensor.item``, ``tolist``, ``__bool__``, ``nonzero`` or ``cpu``; on
CUDA each one stalls the stream, and none can sit inside a captured graph. The host-read
tests (tests/test_host_reads.py) and the compiled check (benchmarks/compiled_check.py) count
them with :func:`counting_reads`.
"""

from __future__ import annotations

import collections
import contextlib
from typing import Any, Iterator

import torch

READERS = ("item", "tolist", "__bool__", "nonzero", "cpu")


@contextlib.contextmanager
def counting_reads() -> Iterator[collections.Counter]:
    """Count the calls of each device-reading Tensor method inside the block."""
    counts: collections.Counter = collections.Counter()
    originals = {name: getattr(torch.Tensor, name) for name in READERS}

    def counted(name: str, original: Any) -> Any:
        def call(self: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
            counts[name] += 1
            return original(self, *args, **kwargs)

        return call

    for name, original in originals.items():
        setattr(torch.Tensor, name, counted(name, original))
    try:
        yield counts
    finally:
        for name, original in originals.items():
            setattr(torch.Tensor, name, original)
