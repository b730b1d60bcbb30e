"""Clean-room SmolVLA (LeRobot 0.6.1's inference pipeline as reference), on the compressor interface."""

from team_vla.models.smolvla.config import DecoderConfig, SmolVLAConfig
from team_vla.models.smolvla.model import SmolPrefixCache, SmolVLA

__all__ = ["DecoderConfig", "SmolPrefixCache", "SmolVLA", "SmolVLAConfig"]
