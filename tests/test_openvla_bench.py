"""``team-vla bench --model openvla``'s harness on the tiny config (correctness, not speed)."""

from __future__ import annotations

import pytest

from team_vla import OpenVLAConfig
from team_vla.bench.openvla_bench import run_openvla_bench

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.slow  # ~45 s on the shared machine (it builds the 7B meta model for the FLOPs)
def test_openvla_bench_times_prefill_and_decode_apart() -> None:
    partials: list[dict] = []
    result = run_openvla_bench(layers=2, repeats=2, warmup=0, methods=("team", "fastv"), base=OpenVLAConfig.tiny(),
                               progress=partials.append)
    # written as it goes: one partial per timed round, the samples so far
    assert [p["rounds_done"] for p in partials] == [1, 2]
    assert [len(p["samples_ms"]["full"]["query"]) for p in partials] == [1, 2]
    rows = result["rows"]
    assert list(rows) == ["full", "team_libero_goal", "fastv_default"]
    full = rows["full"]
    assert full["prefill_speedup"] == full["decode_speedup"] == full["query_speedup"] == 1.0
    assert full["flops_percent_7b"] == 100.0
    for name, row in rows.items():
        assert row["prefill_ms_median"] > 0 and row["decode_ms_median"] > 0
        assert row["query_ms_median"] >= row["prefill_ms_median"] + row["decode_ms_median"] - 1e-6
        assert len(row["decode_keys_per_layer"]) == len(row["prefill_len_per_layer"]) == 2
    team = rows["team_libero_goal"]
    assert team["decode_keys_per_layer"][-1] < full["decode_keys_per_layer"][-1]  # the cache is compressed
    assert team["flops_percent_7b"] < 100.0
    assert "[TRUNCATED]" in result["shape"]
