"""Stage-1 context sampling: evenly spaced tokens over all views (team-spec 8)."""

from __future__ import annotations

import torch
from torch import Tensor

from team_vla.ops._checks import check_ratio


def context_count(num_tokens: int, ratio: float) -> int:
    """``round(ratio * num_tokens)``, rounding halves up (0.1 x 512 -> 51, 0.3 x 512 -> 154)."""
    if isinstance(num_tokens, bool) or not isinstance(num_tokens, int) or num_tokens < 0:
        raise ValueError(f"num_tokens must be an integer >= 0, got {num_tokens!r}")
    r = check_ratio("ratio", ratio)
    # The small epsilon absorbs binary error such as 0.35 * 20 = 6.999999999999999.
    return min(num_tokens, int(r * num_tokens + 0.5 + 1e-9))


def context_indices(num_tokens: int, ratio: float, device: torch.device | str | None = None) -> Tensor:
    """Sorted, distinct indices ``round(linspace(0, N - 1, n))`` with ``n = round(ratio * N)``."""
    n = context_count(num_tokens, ratio)
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=device)
    grid = torch.linspace(0, num_tokens - 1, n, dtype=torch.float64, device=device)
    return torch.floor(grid + 0.5).to(torch.long)
