"""Per-stage FLOPs of one forward pass and FlopCounterMode counting: shared by every model's
FLOPs model (:mod:`team_vla.flops.oft` for OpenVLA-OFT, :mod:`team_vla.flops.pi0`)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

__all__ = ["StageFlops", "count_flops", "per_sample"]


@dataclass
class StageFlops:
    """FLOPs per stage of one forward pass (batch 1)."""

    vision: float = 0.0
    projector: float = 0.0
    proprio: float = 0.0
    backbone_layers: list[float] = field(default_factory=list)
    head: float = 0.0
    method: float = 0.0  # the compression method's own matmuls (see team_method_flops)
    #: an autoregressive model's decode steps after the prefill (the original OpenVLA's 6;
    #: their LM-head rows are in ``head``); 0 for one-pass models
    decode: float = 0.0

    @property
    def backbone(self) -> float:
        return float(sum(self.backbone_layers))

    @property
    def total(self) -> float:
        return self.vision + self.projector + self.proprio + self.backbone + self.head + self.method + self.decode

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["backbone"] = self.backbone
        out["total"] = self.total
        return out


def count_flops(module: nn.Module, *inputs: Any, **kwargs: Any) -> float:
    """FLOPs of ``module(*inputs, **kwargs)`` as counted by FlopCounterMode."""
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        module(*inputs, **kwargs)
    return float(counter.get_total_flops())


def per_sample(rows: list[list[int]] | list[int], sample: int, name: str) -> list[int]:
    """One sample's values from a per-layer series (``[layer][sample]``, or already one sample's list)."""
    lengths: list[int] = []
    for row in rows:
        if isinstance(row, (list, tuple)):
            if not 0 <= sample < len(row):
                raise ValueError(f"sample must be in [0, {len(row) - 1}], got {sample}")
            lengths.append(int(row[sample]))
        else:
            lengths.append(int(row))
    if any(n < 0 for n in lengths):
        raise ValueError(f"{name} must be >= 0, got {lengths}")
    return lengths
