"""Clean-room OpenVLA-OFT (LIBERO): loads official checkpoints, reproduces official outputs."""

from team_vla.models.prismatic.config import LLAMA_4_40_1_DEFAULTS, LlamaTextConfig, OFTConfig
from team_vla.models.openvla_oft.model import OFTOutput, OpenVLAOFT
from team_vla.models.prismatic.recipe import recipe_state_dict, recipe_tensor, write_official_checkpoint

__all__ = [
    "LLAMA_4_40_1_DEFAULTS",
    "LlamaTextConfig",
    "OFTConfig",
    "OFTOutput",
    "OpenVLAOFT",
    "recipe_state_dict",
    "recipe_tensor",
    "write_official_checkpoint",
]
