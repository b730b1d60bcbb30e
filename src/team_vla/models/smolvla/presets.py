"""TEAM's LIBERO presets on SmolVLA (``docs/method.md``, "TEAM on SmolVLA").

The paper's presets are written for OpenVLA-OFT: two cameras of 16 x 16 = 512 visual tokens,
a 32-layer backbone merged at layer 16. SmolVLA's LIBERO prefix has two cameras of 8 x 8 =
128 visual tokens after the pixel shuffle and 16 kept text layers. So the merge goes to the
middle prefix layer (16 // 2 = 8: expert layers 8-15 then read the merged keys, 0-7 the
stage-1 ones), the context share u and tau carry over unchanged (they are ratios), and the
merge budget M scales with the visual tokens (M x 128 / 512, rounded half up: spatial 50 ->
13, object 130 -> 33, goal / 10 80 -> 20). The density window stays k = 3, the smallest
odd window that sees a neighbour.
"""

from __future__ import annotations

from typing import Any

from team_vla.config import TeamConfig

__all__ = ["SMOLVLA_MERGE_LAYER", "team_preset"]

#: the middle of the 16 kept text layers
SMOLVLA_MERGE_LAYER = 8
#: visual tokens the paper's budgets were set for (OpenVLA-OFT: 2 x 256)
PAPER_VISUAL_TOKENS = 512


def team_preset(name: str, depth: int = 16, visual_tokens: int = 128, **overrides: Any) -> TeamConfig:
    """The paper's preset ``name`` at the middle layer, its budget scaled to ``visual_tokens``."""
    for field, value in (("depth", depth), ("visual_tokens", visual_tokens)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{field} must be an integer >= 1, got {value!r}")
    paper = TeamConfig.preset(name)
    budget = None if paper.merge_budget is None else max(1, int(paper.merge_budget * visual_tokens / PAPER_VISUAL_TOKENS + 0.5))
    return TeamConfig.preset(name, **{"merge_layer": depth // 2, "merge_budget": budget, **overrides})
