"""The original OpenVLA's FLOPs per query (prefill + decode steps + LM-head rows): the closed
form equals FlopCounterMode at the 7B shape on the meta device."""

from __future__ import annotations

import pytest

from team_vla import OpenVLAConfig
from team_vla.bench.openvla_flops import openvla_analytic_flops, openvla_counted_flops, openvla_meta_model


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
