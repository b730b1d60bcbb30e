"""``bench --towers``: the configurations pair with a tower method, the command line parses
and refuses clearly, and the table carries the towers' lengths and the ideal ratio."""

from __future__ import annotations

from pathlib import Path

import pytest

from team_vla.bench.harness import WithTowers, keep_configs, select_specs, tower_label
from team_vla.cli.common import CliError
from team_vla.cli.towers_arg import parse_towers


def test_parse_towers() -> None:
    assert parse_towers("tome") == ("tome", {})
    assert parse_towers("tome:r=14:prop_attn=false") == ("tome", {"r": 14, "prop_attn": False})
    assert parse_towers("tome:r=10,-1") == ("tome", {"r": (10, -1)})  # ToMe's (r, inflection)
    assert parse_towers("tomesd:ratio=0.4:merge_mlp=true") == ("tomesd", {"ratio": 0.4, "merge_mlp": True})
    with pytest.raises(ValueError, match="unknown tower method 'tom'"):
        parse_towers("tom")
    with pytest.raises(ValueError, match="r must be an integer >= 0"):
        parse_towers("tome:r=-3")
    with pytest.raises(CliError, match="'r' is not KEY=VALUE"):
        parse_towers("tome:r")


def test_select_specs_pairs_every_configuration_with_the_towers() -> None:
    towers = ("tome", {"r": (10, -1.0)})
    specs = select_specs(["fastv"], towers)
    assert list(specs) == ["full", "full+tome_r10_-1.0", "fastv_default", "fastv_default+tome_r10_-1.0"]
    paired = specs["fastv_default+tome_r10_-1.0"]
    assert isinstance(paired, WithTowers) and paired.language == specs["fastv_default"]
    assert paired.to_dict()["towers"] == {"method": "tome", "r": [10, -1.0]}
    assert tower_label(("tomesd", {})) == "tomesd"
    assert list(keep_configs(specs, ["fastv_default+tome_r10_-1.0"])) == ["full", "fastv_default+tome_r10_-1.0"]
    with pytest.raises(ValueError, match="--configs: unknown configuration 'x'"):
        keep_configs(specs, ["x"])
    with pytest.raises(ValueError, match="unknown tower method"):
        select_specs(["fastv"], ("nope", {}))


@pytest.mark.slow
def test_tiny_bench_with_towers_reports_tower_lengths_and_ideal_ratios() -> None:
    from team_vla.bench.command import markdown, run_bench

    towers = ("tome", {"r": 16})
    result = run_bench(config="tiny", methods=["team"], repeats=1, warmup=0, towers=towers,
                       configs=["paper_budget_196_M80", "paper_budget_196_M80+tome_r16"])
    rows = {r["config"]: r for r in result["rows"]}
    assert list(rows) == ["full", "paper_budget_196_M80", "paper_budget_196_M80+tome_r16"]
    with_towers = rows["paper_budget_196_M80+tome_r16"]
    assert with_towers["towers"] == {"featurizer": [261, 245], "fused_featurizer": [256, 240]}  # the tiny towers: 2 blocks run
    assert with_towers["flops_percent_7b"] < rows["paper_budget_196_M80"]["flops_percent_7b"]
    assert with_towers["ideal_speedup_7b"] == pytest.approx(100 / with_towers["flops_percent_7b"])
    assert "tower tokens per block" in markdown(result, "cmd")


@pytest.mark.slow
@pytest.mark.parametrize("script, extra", [
    ("towers_speedup.py", ["--towers", "tome:r=10,-1", "--towers", "tomesd"]),
    ("pi0_speedup.py", ["--towers", "tome:r=8,-1"]),
])
def test_tower_benchmark_scripts_run_tiny(tmp_path, script: str, extra: list[str]) -> None:
    """The benchmark scripts with a tower method, on the tiny configs: they run and write their JSON."""
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "out.json"
    proc = subprocess.run([sys.executable, str(root / "benchmarks" / script), "--config", "tiny", "--repeats", "1",
                           *extra, "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    result = json.loads(out.read_text())
    if script == "towers_speedup.py":
        rows = result["results"]["oft"]
        assert set(rows) == {"stock", "tome:r=10,-1", "tomesd"}
        assert rows["tome:r=10,-1"]["ideal_speedup"] > 1 and rows["stock"]["ideal_speedup"] == 1
        assert rows["tome:r=10,-1"]["lengths"]["featurizer"]["attn"][0] == 261
    else:
        rows = result["results"]
        assert "team_paper_budget_196_M80+towers" in rows and rows["team_paper_budget_196_M80"]["towers"] is None
        towered = rows["team_paper_budget_196_M80+towers"]
        assert towered["towers"]["siglip_tokens_per_layer"][0][0] == 256
        assert towered["flops"]["siglip"] < rows["team_paper_budget_196_M80"]["flops"]["siglip"]
