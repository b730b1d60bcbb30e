"""Token layout, the compressor interface a backbone loop calls, and TEAM on top of it."""

from team_vla.compress.api import compress, compressed, make_compressor
from team_vla.compress.base import CompressionStats, Compressor, SequenceState
from team_vla.compress.layout import Role, Segment, TokenLayout
from team_vla.compress.team import TeamCompressor
from team_vla.compress.towers import TowerMethod, compress_towers

__all__ = [
    "compress",
    "compressed",
    "make_compressor",
    "Compressor",
    "CompressionStats",
    "SequenceState",
    "Role",
    "Segment",
    "TokenLayout",
    "TeamCompressor",
    "TowerMethod",
    "compress_towers",
]
