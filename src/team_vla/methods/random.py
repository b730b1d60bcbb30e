"""Random selection: keep a uniformly random subset of the visual tokens before layer 0.

The floor every method must beat (peers.md). No published setting exists for OpenVLA-OFT;
``keep=None`` keeps 196 of 512, TEAM's paper-average stage-1 count, so the floor is drawn
at TEAM's own budget. The subset is drawn jointly over all views from a generator owned
by the compressor and seeded from the options: each sample of a batch takes the next draw,
so a batch equals the same samples called one by one after a ``reset``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from team_vla.compress.api import register_method
from team_vla.compress.base import Compressor, SequenceState
from team_vla.compress.layout import Role
from team_vla.methods.common import keep_before_layer0
from team_vla.methods.options import MethodOptions, check_int

#: TEAM's paper-average stage-1 count (196 of 512), the default floor budget
FLOOR_KEEP = 196


@dataclass(frozen=True)
class RandomOptions(MethodOptions):
    """Attributes:
    keep: visual tokens kept over all views (>= the number of visual tokens keeps all);
        None = 196.
    seed: seed of the compressor's generator.
    """

    keep: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        check_int("keep", self.keep, 1, allow_none=True)
        check_int("seed", self.seed, 0, 2**63 - 1)


class RandomCompressor(Compressor):
    name = "random"

    def __init__(self, options: RandomOptions) -> None:
        super().__init__()
        if not isinstance(options, RandomOptions):
            raise ValueError(f"options must be RandomOptions, got {type(options).__name__}")
        self.options = options
        self.keep = options.keep if options.keep is not None else FLOOR_KEEP
        self._generator: torch.Generator | None = None

    def reset(self) -> None:
        self._generator = None

    def before_backbone(self, state: SequenceState) -> SequenceState:
        def choose(valid: torch.Tensor, n: int) -> torch.Tensor:
            if self._generator is None:
                self._generator = torch.Generator().manual_seed(self.options.seed)
            slots = torch.zeros_like(valid)
            counts = state.layout.known_host().count(Role.VISUAL)
            for b in range(slots.shape[0]):  # one draw per sample, in order
                chosen = torch.randperm(counts[b], generator=self._generator)[: self.keep]
                slots[b, chosen.to(slots.device)] = True
            return slots

        return keep_before_layer0(self, state, self.keep, choose)


register_method("random", RandomOptions, RandomCompressor, "keep a random subset of `keep` visual tokens before layer 0")
