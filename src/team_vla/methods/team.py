"""TEAM and the identity in the registry (TEAM's code lives in ``team_vla.compress.team``)."""

from __future__ import annotations

from team_vla.compress.api import register_method
from team_vla.compress.base import Compressor
from team_vla.compress.team import TeamCompressor
from team_vla.config import TeamConfig

register_method(
    "team",
    TeamConfig,
    TeamCompressor,
    "TEAM: text-anchored expansion + context before layer 0, soft bipartite merge to M at merge_layer "
    "(options: TeamConfig fields, or preset=<suite> plus overrides)",
    preset=TeamConfig.preset,
    preset_names=tuple(TeamConfig.preset_names()),
    cut_layer=("merge_layer", 0),
)
register_method("none", None, lambda _options: Compressor(), "no compression (the plain model)")
