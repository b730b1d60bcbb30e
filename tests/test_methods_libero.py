"""A real capped LIBERO episode through the CLI for every registered method (tiny random
model, one 8-step episode = one query each). All episodes run in one child process, which
is cheap (one import) and keeps MuJoCo's EGL contexts out of the test process: after many
environments in one process, creating another one fails in ``eglChooseConfig``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import team_vla
from team_vla import cli
from team_vla.compress.api import make_options
from team_vla.eval.policy import fit_to_depth

from libero_cli import run_cli_episodes
from store_rows import episode_rows

pytestmark = pytest.mark.libero

#: method -> (CLI options, visual tokens after the method on the 2-layer tiny model);
#: "none" runs real episodes in test_eval_libero_run.py (kill and resume)
CASES = {
    "team": (["--option", "tau=2"], 50),
    "random": (["--option", "keep=150", "--option", "seed=3"], 150),
    "uniform": ([], 196),
    "fastv": (["--option", "keep=100", "--option", "query=last"], 100),
    "sparsevlm": ([], None),  # 105 kept + recycled tokens
    "efficientvla": (["--option", "alpha=0.25"], 112),
    "tome": (["--option", "r=20"], 472),  # both layers merge 20 before their MLP
}


#: methods with per-episode state: two-query episodes in test_temporal_libero.py
TEMPORAL = ["vla_cache", "specprune"]


def test_every_registered_method_has_a_case() -> None:
    assert sorted([*CASES, "none", *TEMPORAL]) == sorted(team_vla.methods.available())


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int], str]:
    cases = {m: c[0] for m, c in CASES.items()}
    return run_cli_episodes(tmp_path_factory.mktemp("method_episodes"), cases, max_steps=8)


@pytest.mark.parametrize("method", list(CASES))
def test_cli_runs_a_real_episode_with_each_method(episodes, method: str) -> None:
    folder, codes, log = episodes
    db = folder / f"{method}.sqlite"
    options, visual_after = CASES[method]
    assert codes.get(method) == 0, log
    section = log.split(f"=== {method}", 1)[1].split("===", 1)[0]
    assert "libero_spatial: 0/1 successful" in section
    (row,) = episode_rows(db)
    assert row["status"] == "finished" and row["steps"] == 8 and row["num_queries"] == 1
    assert row["method"] == method
    parsed = cli.parse_options(options[1::2])
    if method == "team":
        parsed["preset"] = "libero_spatial"
    expected = make_options(method, **parsed)
    expected_dict = {} if expected is None else json.loads(json.dumps(fit_to_depth(expected, 2).to_dict()))
    assert json.loads(row["config_json"]) == expected_dict  # the full options, fitted to the 2-layer model
    if visual_after is not None:
        assert row["kept_stage2_mean"] == visual_after
    else:
        assert 105 < row["kept_stage2_mean"] < 512
    assert row["latency_mean_ms"] > 0
