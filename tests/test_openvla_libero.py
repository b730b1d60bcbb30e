"""Real capped LIBERO episodes through ``team-vla eval`` with the random tiny original OpenVLA
(``--random-model openvla-tiny``): TEAM and two peers (FastV; SpecPrune, which also gets every
executed step's agent-view frame), one action per query."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from libero_cli import run_cli_episodes
from store_rows import episode_rows

pytestmark = pytest.mark.libero

CASES = {"team": [], "fastv": ["--option", "keep=100", "--option", "query=last"], "specprune": []}


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int], str]:
    return run_cli_episodes(tmp_path_factory.mktemp("openvla_episodes"), CASES, max_steps=3, one_thread=True,
                            random_model="openvla-tiny")


@pytest.mark.parametrize("method", list(CASES))
def test_openvla_cli_runs_a_real_capped_episode(episodes, method: str) -> None:
    folder, codes, log = episodes
    assert codes.get(method) == 0, log
    db = folder / f"{method}.sqlite"
    (row,) = episode_rows(db)
    # one action per query (no chunk): 3 policy steps are 3 queries
    assert row["status"] == "finished" and row["steps"] == 3 and row["num_queries"] == 3
    assert row["method"] == method
    with sqlite3.connect(db) as con:
        (model_id,) = con.execute("SELECT model_id FROM runs").fetchone()
    assert model_id == "random:openvla-tiny:seed=0[openvla]"  # the run key records the family
    config = json.loads(row["config_json"])
    if method == "team":  # OpenVLA.team_preset: M of one view, read-out guides, the middle of 2 layers
        assert (config["merge_budget"], config["merge_guides"], config["merge_layer"]) == (25, "readout", 1)
        assert row["kept_stage2_mean"] == 25
    elif method == "fastv":
        assert row["kept_stage2_mean"] == 100
    else:
        assert 0 < row["kept_stage2_mean"] <= 256
    assert row["latency_mean_ms"] > 0
    # the report prices the query at OpenVLA-7B's shape (prefill + 6 decode steps + 7 LM-head rows)
    from team_vla.eval.report import open_results, summarize

    (run,) = summarize(open_results([db]))["runs"]
    assert run["layer_lengths"]["visual_in"] == 256
    assert 0 < run["flops_percent_7b"] < 100
