"""``team-vla bench --compile`` end to end on the tiny model, from a saved query file (three
queries of a still scene; the real run renders a LIBERO episode's): eager and compiled rows
side by side, compile time apart, recompiles within the graphs met, none in the steady state."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from team_vla import cli

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]


def test_bench_compile_times_eager_and_compiled_side_by_side(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(0)
    still = np.kron(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), np.ones((16, 16, 1), np.uint8))
    n, steps = 3, 3 * 8  # the per-step layout of bench.consecutive: one query every 8 env steps
    frames = tmp_path / "steps.npz"
    np.savez(frames, agent=np.stack([still] * steps), wrist=np.stack([still] * steps), proprio=np.zeros((steps, 8)),
             actions=np.zeros((steps, 7)), instruction=np.array("open the top drawer"))
    out = tmp_path / "out"
    assert cli.main(["bench", "--config", "tiny", "--compile", "--queries", str(n), "--frames", str(frames),
                     "--no-ladder-warmup", "--warmup", "0", "--out", str(out)]) == 0
    result = json.loads((out / "compile_bench.json").read_text())
    assert result["mode"] == "default" and result["queries"] == n and not result["ladder_warmup"]
    assert "--compile default --queries 3" in result["command"] and "--repeats" not in result["command"]
    rows = {(r["config"], r["variant"]): r for r in result["rows"]}
    assert list(rows) == [("full", "eager"), ("full", "compiled"), ("paper_budget_196_M80", "eager"),
                          ("paper_budget_196_M80", "compiled")]
    assert rows[("full", "eager")]["speedup_vs_eager_full"] == 1.0
    for (name, variant), r in rows.items():
        assert len(r["predict_action_ms"]["samples"]) == n and r["speedup_vs_eager_same_config"] > 0
        if variant == "eager":
            assert "cold_episode" not in r
            continue
        cold = r["cold_episode"]
        assert len(cold["query_ms"]) == n and cold["buckets_met"] >= 1 and cold["counters"]["frames"] >= 1
        assert cold["counters"]["recompiles"] <= cold["buckets_met"] and r["recompiles_within_buckets_met"]
        assert set(cold["widths_met"]) <= set(r["buckets"]) and r["warmup"] is None
    assert result["steady_counters"]["recompiles"] == 0 and result["steady_counters"]["frames"] == 0
    table = capsys.readouterr().out
    assert "| paper_budget_196_M80 | compiled |" in table and "x eager same config" in table
