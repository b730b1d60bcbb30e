"""Uniform selection: keep evenly spaced visual tokens before layer 0.

Indices ``round(linspace(0, N - 1, keep))`` over the concatenation of all views (agent
view then wrist view, row-major patches), the same spacing TEAM's context sampling uses.
No published setting exists; ``keep=None`` keeps 196 of 512 (TEAM's paper-average
stage-1 count), as for ``random``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from team_vla.compress.api import register_method
from team_vla.compress.base import Compressor, SequenceState
from team_vla.methods.common import evenly_spaced, keep_before_layer0
from team_vla.methods.options import MethodOptions, check_int
from team_vla.methods.random import FLOOR_KEEP


@dataclass(frozen=True)
class UniformOptions(MethodOptions):
    """Attributes:
    keep: visual tokens kept over all views (>= the number of visual tokens keeps all);
        None = 196.
    """

    keep: int | None = None

    def __post_init__(self) -> None:
        check_int("keep", self.keep, 1, allow_none=True)


class UniformCompressor(Compressor):
    name = "uniform"

    def __init__(self, options: UniformOptions) -> None:
        super().__init__()
        if not isinstance(options, UniformOptions):
            raise ValueError(f"options must be UniformOptions, got {type(options).__name__}")
        self.options = options
        self.keep = options.keep if options.keep is not None else FLOOR_KEEP

    def before_backbone(self, state: SequenceState) -> SequenceState:
        def choose(valid: torch.Tensor, n: int) -> torch.Tensor:
            slots = torch.zeros_like(valid)
            slots[:, evenly_spaced(n, self.keep).to(slots.device)] = True
            return slots

        return keep_before_layer0(self, state, self.keep, choose)


register_method("uniform", UniformOptions, UniformCompressor, "keep `keep` evenly spaced visual tokens before layer 0")
