"""The methods benchmark script end to end on the tiny model (two configs, one round)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "methods_speedup.py"


@pytest.mark.slow  # runs the benchmark script end to end; CI's slow pass runs it
def test_methods_benchmark_tiny_writes_rows(tmp_path: Path, capsys) -> None:
    spec = importlib.util.spec_from_file_location("methods_speedup", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "m.json"
    module.main(["--config", "tiny", "--layers", "4", "--dtype", "float32", "--repeats", "1", "--warmup", "0",
                 "--only", "uniform_matched", "tome_default", "--json", str(out)])
    saved = json.loads(out.read_text())
    rows = {r["config"]: r for r in saved["rows"]}
    assert list(rows) == ["full", "uniform_matched", "tome_default"]
    assert saved["layers"] == 4 and saved["truncated"] is True and saved["repeats"] == 1
    assert rows["full"]["flops_percent"] == 100.0 and rows["full"]["visual_tokens_per_layer"] == [512] * 4
    # the matched budget really matches TEAM's paper-budget FLOPs (within one token's worth)
    target = 100 * saved["team_paper_flops_fraction"]
    assert abs(rows["uniform_matched"]["flops_percent"] - target) < 0.5
    assert saved["matched"]["uniform"]["keep"] == rows["uniform_matched"]["visual_tokens_per_layer"][0]
    assert rows["tome_default"]["visual_tokens_per_layer"] == [512, 499, 486, 473]
    assert rows["tome_default"]["options"] == {"r": 13, "prop_attn": True, "rope_theta": 10000.0, "order": "position"}
    for r in rows.values():
        assert r["speedup_backbone"] > 0 and r["own_percent_of_full_forward"] >= 0
    assert "visual tokens per layer" in capsys.readouterr().out
