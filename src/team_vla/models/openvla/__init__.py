"""Clean-room original OpenVLA (7 autoregressive action tokens), sharing OpenVLA-OFT's parts."""

from team_vla.models.openvla.config import OpenVLAConfig
from team_vla.models.openvla.model import OpenVLA, OpenVLAOutput

__all__ = ["OpenVLA", "OpenVLAConfig", "OpenVLAOutput"]
