"""Analytic FLOPs equal FlopCounterMode's count on the meta device, per stage."""

from __future__ import annotations

import pytest

from team_vla.flops.oft import (
    llama_layer_flops,
    oft_analytic_flops,
    oft_counted_flops,
    oft_meta_model,
    team_method_flops,
    token_counts,
)
from team_vla.models.prismatic.config import OFTConfig


@pytest.fixture(scope="module")
def full_meta():
    return oft_meta_model(OFTConfig.full_size())


def test_llama_7b_layer_formula() -> None:
    # machine-notes: FlopCounterMode counts the 7B backbone at 606 tokens as 8.04 TFLOP.
    assert 32 * llama_layer_flops(606, 4096, 11008, 32, 32) == pytest.approx(8.04e12, rel=1e-3)


def test_token_schedule() -> None:
    sched = token_counts(606, 512, 196, 80, 16, 32)
    assert sched[:16] == [290] * 16 and sched[16:] == [174] * 16
    assert token_counts(606, 512, 196, None, 16, 32) == [290] * 32
    assert token_counts(606, 512, 60, 80, 16, 32)[-1] == 94 + 60


@pytest.mark.parametrize("schedule_kind", ["full", "team"])
def test_analytic_equals_counted_full_size(full_meta, schedule_kind: str) -> None:
    sched = [606] * 32 if schedule_kind == "full" else token_counts(606, 512, 196, 80, 16, 32)
    a = oft_analytic_flops(full_meta, sched)
    c = oft_counted_flops(full_meta, sched)
    for stage in ("vision", "projector", "proprio", "head", "backbone"):
        assert getattr(a, stage) == pytest.approx(getattr(c, stage), rel=1e-9), stage
    assert a.backbone_layers == pytest.approx(c.backbone_layers, rel=1e-9)


def test_paper_table4_ratio_is_near_39_percent(full_meta) -> None:
    full = oft_counted_flops(full_meta, [606] * 32).total
    team = oft_counted_flops(full_meta, token_counts(606, 512, 196, 80, 16, 32))
    team.method = team_method_flops(26, 512, 196, 80, 26 + 56, 4096)
    ratio = team.total / full
    assert 0.35 < ratio < 0.46  # 43.5 % with vision included; the paper reports 39 %
    assert team.method / team.total < 1e-3  # counted FLOPs (no rounding): TEAM's similarity work vs a 7B forward


def test_analytic_equals_counted_tiny() -> None:
    model = oft_meta_model(OFTConfig.tiny())
    n_layers = model.config.text.num_hidden_layers
    sched = [200] * (n_layers // 2) + [120] * (n_layers - n_layers // 2)
    a, c = oft_analytic_flops(model, sched), oft_counted_flops(model, sched)
    assert a.total == pytest.approx(c.total, rel=1e-9)


def test_counted_needs_one_length_per_layer(full_meta) -> None:
    with pytest.raises(ValueError, match="one per layer"):
        oft_counted_flops(full_meta, [606] * 3)
