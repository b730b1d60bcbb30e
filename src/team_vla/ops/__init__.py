"""Pure tensor operators of TEAM (no model imports): anchors, expansion, context, merge."""

from team_vla.ops.anchors import find_anchors
from team_vla.ops.context import context_count, context_indices
from team_vla.ops.expand import density, dilate, expand_mask
from team_vla.ops.merge import merge_weights, rank_by_guidance, soft_bipartite_merge

__all__ = [
    "find_anchors",
    "density",
    "dilate",
    "expand_mask",
    "context_count",
    "context_indices",
    "rank_by_guidance",
    "merge_weights",
    "soft_bipartite_merge",
]
