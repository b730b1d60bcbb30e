"""The FLOPs models count the towers at their merged lengths (and the matching's own
matmuls): the closed forms equal FlopCounterMode on the meta device, as tests/test_flops.py
checks for the stock towers."""

from __future__ import annotations

import pytest

import team_vla
from team_vla.flops.oft import oft_analytic_flops, oft_counted_flops, oft_meta_model
from team_vla.flops.pi0 import pi0_counted_flops, pi0_meta_model, pi0_trace_flops
from team_vla.models.openvla_oft import OFTConfig
from team_vla.models.pi0 import Pi0Config

SLOW = pytest.mark.slow  # the default run keeps one schedule of each method
TOWERS = [pytest.param(("tome", {"r": 16}), marks=SLOW, id="tome16"), pytest.param(("tome", {"r": (24, -1.0)}), id="tome_decreasing"),
          pytest.param(("tome", {"r": [40] * 4, "prop_attn": False}), marks=SLOW, id="tome_list"),
          pytest.param(("tomesd", {"ratio": 0.5}), marks=SLOW, id="tomesd"),
          pytest.param(("tomesd", {"ratio": 0.7, "merge_mlp": True}), id="tomesd_mlp")]


@pytest.fixture(scope="module")
def oft_meta():
    return oft_meta_model(OFTConfig.full_size())


@pytest.fixture(scope="module")
def pi0_meta():
    return pi0_meta_model(Pi0Config.pi0())


@pytest.mark.parametrize("towers", TOWERS)
def test_oft_towers_analytic_equals_counted_at_merged_lengths(oft_meta, towers) -> None:
    sched = [606] * 32
    full = oft_analytic_flops(oft_meta, sched).vision
    team_vla.compress_towers(oft_meta, towers)
    try:
        a, c = oft_analytic_flops(oft_meta, sched), oft_counted_flops(oft_meta, sched)
    finally:
        team_vla.compress_towers(oft_meta, None)
    assert a.vision == pytest.approx(c.vision, rel=1e-9)
    assert a.vision < full


@pytest.mark.parametrize("towers", [
    pytest.param(("tome", {"r": 16}), marks=SLOW, id="tome16"), pytest.param(("tome", {"r": (24, -1.0)}), id="tome_decreasing"),
    pytest.param(("tomesd", {"ratio": 0.5}), id="tomesd")])
def test_pi0_towers_analytic_equals_counted_at_merged_lengths(pi0_meta, towers) -> None:
    seq = [816 - 256] * 18  # two valid views: 2 x 256 patches + the prompt
    team_vla.compress_towers(pi0_meta, towers)
    try:
        a = pi0_trace_flops(pi0_meta, seq, views=2)
        c = pi0_counted_flops(pi0_meta, 2, seq)
    finally:
        team_vla.compress_towers(pi0_meta, None)
    assert a.vision == pytest.approx(c.vision, rel=1e-9)
    assert a.vision < pi0_trace_flops(pi0_meta, seq, views=2).vision


def test_smolvla_towers_analytic_equals_counted_at_merged_lengths() -> None:
    from team_vla.flops.smolvla import smolvla_counted_flops, smolvla_meta_model, smolvla_trace_flops

    model = smolvla_meta_model()
    seq = [2 * 64 + 48] * model.config.num_vlm_layers
    full = smolvla_trace_flops(model, seq, views=2).vision
    team_vla.compress_towers(model, ("tome", {"r": 32}))
    try:
        a, c = smolvla_trace_flops(model, seq, views=2), smolvla_counted_flops(model, 2, seq)
    finally:
        team_vla.compress_towers(model, None)
    assert a.vision == pytest.approx(c.vision, rel=1e-9)
    assert a.vision < full
