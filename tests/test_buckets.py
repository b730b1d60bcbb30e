"""The default bucket ladder (team_vla.compress.buckets): its shape and each family's top."""

from __future__ import annotations

import math

import pytest
import torch

from team_vla.compress.buckets import DEFAULT_ALIGN, DEFAULT_RATIO, default_buckets, ladder
from team_vla.compress.layout import bucket_width, check_buckets
from team_vla.models.openvla.config import OpenVLAConfig
from team_vla.models.openvla.model import OpenVLA
from team_vla.models.openvla_oft import OpenVLAOFT
from team_vla.models.prismatic.config import OFTConfig
from team_vla.models.pi0.config import Pi0Config
from team_vla.models.pi0.model import Pi0


@pytest.mark.parametrize("ratio, align", [(1.0, 16), (1.1, 16), (1.2, 8), (1.05, 32)])
def test_ladder_rungs_are_aligned_and_no_rung_pads_more_than_the_ratio(ratio: float, align: int) -> None:
    top = 634
    rungs = ladder(top, ratio, align)
    assert check_buckets(rungs) == rungs and rungs[-1] == top
    assert all(b % align == 0 for b in rungs[:-1])
    for lo, hi in zip(rungs, rungs[1:]):
        # a width just above a rung is padded by at most max(align, (ratio - 1) of it), rounded to align
        assert hi - lo <= max(align, math.ceil(lo * ratio / align) * align - lo)
    for n in range(1, top + 1):
        w = bucket_width(n, rungs)
        assert n <= w <= max(n + align, math.ceil(n * ratio / align) * align + align)


def test_ladder_with_ratio_one_is_the_multiples_of_align() -> None:
    assert ladder(100, 1.0, 32) == (32, 64, 96, 100)
    assert ladder(96, 1.0, 32) == (32, 64, 96)


@pytest.mark.parametrize("bad", [dict(top=0), dict(align=0), dict(ratio=0.9), dict(ratio=True)])
def test_ladder_rejects_bad_arguments_by_name(bad: dict) -> None:
    args = {"top": 10, "ratio": 1.1, "align": 16, **bad}
    name = next(iter(bad))
    with pytest.raises(ValueError, match=name):
        ladder(**args)


def test_default_buckets_top_out_at_each_familys_full_width() -> None:
    with torch.device("meta"):
        oft, vla, pi0 = OpenVLAOFT(OFTConfig.tiny()), OpenVLA(OpenVLAConfig.tiny()), Pi0(Pi0Config.tiny())
    # OFT: BOS + 512 patches + proprio + the rest of a 64-token prompt + 56 read-out slots + stop
    assert oft.sequence_width() == 64 + 512 + 2 + 56 == default_buckets(oft)[-1]
    assert oft.sequence_width(30) == 30 + 512 + 2 + 56
    assert vla.sequence_width() == 64 + 256 == default_buckets(vla)[-1]  # prefill: BOS, patches, prompt
    assert pi0.sequence_width() == 3 * 256 + 48 == default_buckets(pi0)[-1]  # every slot live
    for model in (oft, vla, pi0):
        assert default_buckets(model) == ladder(model.sequence_width(), DEFAULT_RATIO, DEFAULT_ALIGN)
    with pytest.raises(ValueError, match="prompt_tokens"):
        pi0.sequence_width(49)
    with pytest.raises(ValueError, match="sequence_width"):
        default_buckets(object())  # type: ignore[arg-type]


def test_the_default_is_the_measured_choice() -> None:
    """docs/bucket_ladder.json (benchmarks/bucket_ladder.py) chose the default ratio and alignment."""
    import json
    from pathlib import Path

    result = json.loads((Path(__file__).resolve().parents[1] / "docs" / "bucket_ladder.json").read_text())
    assert (result["choice"]["ratio"], result["choice"]["align"]) == (DEFAULT_RATIO, DEFAULT_ALIGN)
    row = next(r for r in result["rows"] if r["candidate"] == result["choice"]["candidate"])
    for family in row["families"].values():
        assert family["none"]["flops_overhead_pct"] < 5 and family["team"]["flops_overhead_pct"] < 5
