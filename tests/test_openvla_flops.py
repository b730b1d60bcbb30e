"""The original OpenVLA's FLOPs per query (prefill + decode steps + LM-head rows): the closed
form equals FlopCounterMode at the 7B shape on the meta device."""

from __future__ import annotations

import pytest

from team_vla import OpenVLAConfig
from team_vla.flops.openvla import openvla_analytic_flops, openvla_counted_flops, openvla_meta_model


@pytest.fixture(scope="module")
def seven_b():
    return openvla_meta_model(OpenVLAConfig.full_size())


def test_openvla_analytic_flops_equal_flop_counter_at_7b(seven_b) -> None:
    full = 1 + 256 + 34  # the golden prompt's prefill
    pruned = [full] * 4 + [full - 200] * 28  # a method that drops 200 visual tokens after layer 3
    a, c = openvla_analytic_flops(seven_b, pruned), openvla_counted_flops(seven_b, pruned)  # both lengths
    for stage in ("vision", "projector", "backbone", "head", "decode", "total"):
        assert a.as_dict()[stage] == c.as_dict()[stage], stage
    a = openvla_analytic_flops(seven_b, [full] * 32)
    assert a.proprio == 0.0 and a.head == 7 * 2 * 4096 * 32064
    # 6 decode steps over the cache; a pruned prefill makes them cheaper too
    assert openvla_analytic_flops(seven_b, pruned).decode < a.decode
    print(f"\nOpenVLA-7B query at L={full}: {a.total / 1e12:.3f} TFLOP (prefill backbone {a.backbone / 1e12:.3f}, "
          f"6 decode steps {a.decode / 1e9:.1f} GFLOP, 7 LM-head rows {a.head / 1e9:.2f} GFLOP)")


def test_openvla_report_pricing_of_stored_lengths() -> None:
    """A stored run's mean lengths (here a 2-layer run) priced at the 7B: the full model is 100 %."""
    from team_vla.flops.openvla import at_depth, openvla_flops_percent_7b

    assert at_depth([291, 100], 32) == [291] * 16 + [100] * 16
    full = {"seq": [291.0, 291.0], "kv": [291.0, 291.0], "mlp": [291.0, 291.0], "visual_in": 256.0}
    assert openvla_flops_percent_7b(full, kept_stage1=256.0) == pytest.approx(100.0, abs=1e-9)
    pruned = {"seq": [131.0, 91.0], "kv": [131.0, 91.0], "mlp": [131.0, 91.0], "visual_in": 256.0}
    assert 30 < openvla_flops_percent_7b(pruned, kept_stage1=96.0) < 100
