"""Ctrl-C / SIGTERM that stop an evaluation at a safe point, not wherever they land.

A KeyboardInterrupt raised at an arbitrary bytecode is lost when it lands in a
``__del__`` (MuJoCo's render contexts free themselves there) or inside LIBERO's reset loop
(which swallows every exception). So, while :func:`deferred_interrupts` is active, the first
SIGINT/SIGTERM only records a request; the rollout calls :func:`checkpoint` after each env
call and raises KeyboardInterrupt there. A second signal raises at once.
"""

from __future__ import annotations

import contextlib
import signal
from typing import Any, Iterator

_pending: list[int] = []


def _handler(signum: int, frame: Any) -> None:
    if _pending:
        raise KeyboardInterrupt(f"signal {signum} (second)")
    _pending.append(signum)


def checkpoint() -> None:
    """Raise KeyboardInterrupt if a stop was requested (a no-op otherwise)."""
    if _pending:
        raise KeyboardInterrupt(f"signal {_pending[0]}")


def requested() -> bool:
    return bool(_pending)


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Route SIGINT and SIGTERM to a stop request for the duration (main thread only).

    SIGINT is handled even if the parent process started us with it ignored (as
    non-interactive shells do for background jobs).
    """
    _pending.clear()
    previous = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        _pending.clear()
