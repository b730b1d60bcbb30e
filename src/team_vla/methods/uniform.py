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
from team_vla.compress.base import Compressor, SequenceState, Timer
from team_vla.methods.common import evenly_spaced, keep_visual, visual_in_view_order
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
        with Timer(self.stats, "method.select", state.hidden.device):
            vis_pos, valid = visual_in_view_order(state.layout)
            n = vis_pos.shape[1]
            if self.keep >= n:
                out = state
            else:
                slots = torch.zeros_like(valid)
                slots[:, evenly_spaced(n, self.keep).to(slots.device)] = True
                out = keep_visual(state, vis_pos, slots & valid)
        self.stats.defer("visual_after_stage1", out.layout.visual_per_view())
        return out


register_method("uniform", UniformOptions, UniformCompressor, "keep `keep` evenly spaced visual tokens before layer 0")
