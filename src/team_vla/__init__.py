"""team-vla: training-free visual-token compression for Vision-Language-Action policies.

>>> import team_vla
>>> model = team_vla.OpenVLAOFT.from_pretrained("/path/to/openvla-oft-libero")  # doctest: +SKIP
>>> team_vla.compress(model, "libero_spatial")  # doctest: +SKIP
"""

from __future__ import annotations

from typing import Any

from team_vla.compress import TeamCompressor, compress, compress_towers, compressed
from team_vla.config import TeamConfig

__version__ = "0.1.0"

__all__ = ["TeamConfig", "TeamCompressor", "compile", "compress", "compress_towers", "compressed", "OpenVLA", "OpenVLAConfig", "OpenVLAOFT", "Pi0", "SmolVLA", "SmolVLAConfig", "methods", "__version__"]


def __getattr__(name: str) -> Any:
    # The model pulls in timm; import it only when asked for.
    if name == "OpenVLAOFT":
        from team_vla.models.openvla_oft import OpenVLAOFT

        return OpenVLAOFT
    if name in ("OpenVLA", "OpenVLAConfig"):
        from team_vla.models import openvla

        return getattr(openvla, name)
    if name == "methods":  # the method registry: team_vla.methods.available()
        import importlib

        return importlib.import_module("team_vla.methods")
    if name == "compile":  # torch.compile of a model's forward (team_vla.graphs; pulls in torch._dynamo)
        from team_vla.graphs import compile

        return compile
    if name == "Pi0":
        from team_vla.models.pi0 import Pi0

        return Pi0
    if name in ("SmolVLA", "SmolVLAConfig"):
        from team_vla.models import smolvla

        return getattr(smolvla, name)
    raise AttributeError(f"module 'team_vla' has no attribute {name!r}")
