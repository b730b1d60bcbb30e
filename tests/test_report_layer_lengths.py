"""The report prices any method's FLOPs at the 7B shape from what its queries really ran: each
episode stores its queries' per-layer token and key counts, and a run at the 7B depth is
priced from those (methods whose schedule two kept counts cannot describe included); a
shallower run, or one with episodes that stored none, keeps the rebuilt schedule."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from team_vla.flops.oft import oft_analytic_flops, token_counts
from team_vla.flops.projection import flops_percent_7b, prompt_tokens, run_flops_percent, seven_b_model
from team_vla.families import PolicySpec, build_policy
from team_vla.eval.report import format_report, summarize
from team_vla.eval.runner import EvalPlan, run_eval
from team_vla.eval.store import ResultStore, RunSpec, mean_layer_lengths_json

from test_eval_errors import SIM, task  # noqa: F401  (the fake task fixture)
from test_temporal_libero import StillEnv

INSTRUCTION = "put the bowl on the plate"


def _store_run(db: Path, method: str, config: dict, model_id: str, kept: tuple[float, float],
               lengths: list[tuple[list[int], list[int], list[int]]] | None, trial: int = 0,
               visual_in: float | None = 512.0) -> None:
    with ResultStore(db) as store:
        run = RunSpec("libero_10", method, config, model_id, 8, 7)
        store.ensure_run(run, "test")
        store.mark_started(run, task_id=0, task_name="t", instruction=INSTRUCTION, trial=trial, seed=1, version="test")
        store.mark_finished(run.key, task_id=0, trial=trial, success=False, steps=8, latencies_ms=[5.0] * 2,
                            kept_stage1=[kept[0]] * 2, kept_stage2=[kept[1]] * 2, layer_lengths=lengths,
                            visual_in=None if visual_in is None else [visual_in] * 2)


def _only_run(db: Path) -> dict:
    with ResultStore(db, readonly=True) as store:
        (run,) = summarize(store)["runs"]
    return run


def test_an_episode_stores_the_per_layer_means_of_its_queries() -> None:
    got = json.loads(mean_layer_lengths_json([((10, 8), (10, 8), (9, 8)), ((12, 6), (12, 10), (11, 5))]))
    assert got == {"queries": 2, "seq": [11.0, 7.0], "kv": [11.0, 9.0], "mlp": [10.0, 6.5], "visual_in": None}
    with_visual = json.loads(mean_layer_lengths_json([((10,), (10,), (10,))] * 2, visual_in=[512.0, 256.0]))
    assert with_visual["visual_in"] == 384.0
    assert mean_layer_lengths_json([]) is None
    with pytest.raises(ValueError, match="same depth"):
        mean_layer_lengths_json([((10, 8), (10, 8), (10, 8)), ((12,), (12,), (12,))])
    with pytest.raises(ValueError, match="3 series"):
        mean_layer_lengths_json([((10, 8), (10, 8))])


def test_measured_lengths_at_the_7b_depth_reproduce_the_rebuilt_team_schedule(tmp_path: Path) -> None:
    """TEAM's measured lengths and its schedule rebuilt from two counts are the same FLOPs."""
    prompt, _ = prompt_tokens(INSTRUCTION)
    full_len = 1 + 512 + 1 + prompt + 56 + 1
    seq = token_counts(full_len, 512, 196, 80, 16, 32)
    config = {"merge_layer": 16, "merge_budget": 80}
    _store_run(tmp_path / "r.sqlite", "team", config, "ckpt@0123456789ab", (196.0, 80.0), [(seq, seq, seq)] * 2)
    run = _only_run(tmp_path / "r.sqlite")
    assert run["layer_lengths"] == {"queries": 2, **{k: [float(x) for x in seq] for k in ("seq", "kv", "mlp")},
                                    "visual_in": 512.0}
    rebuilt = flops_percent_7b("team", config, 196.0, 80.0, 32, [INSTRUCTION])
    assert run["flops_percent_7b"] == pytest.approx(rebuilt, rel=1e-12) and 35 < rebuilt < 50


def test_a_7b_depth_run_of_a_progressive_method_is_priced_from_its_measured_lengths(tmp_path: Path) -> None:
    """ToMe's per-layer merges (before each MLP) and extended keys: exactly the trace's FLOPs
    over the full model's."""
    model = seven_b_model()
    prompt, _ = prompt_tokens(INSTRUCTION)
    non_visual = 1 + 1 + prompt + 56 + 1
    visual = [512 - 13 * i for i in range(32)]
    q1 = ([non_visual + v for v in visual], [non_visual + 512] * 32,  # every layer attends to 512 visual keys
          [non_visual + v - 13 for v in visual])  # and its MLP runs on 13 fewer
    q2 = ([non_visual + v - 2 for v in visual], [non_visual + 510] * 32, [non_visual + v - 15 for v in visual])
    _store_run(tmp_path / "r.sqlite", "tome", {"r": 13}, "ckpt@0123456789ab", (511.0, 108.0), [q1, q2])
    run = _only_run(tmp_path / "r.sqlite")
    seq, kv, mlp = ([int(round((a + b) / 2)) for a, b in zip(x, y)] for x, y in zip(q1, q2))
    full = oft_analytic_flops(model, [non_visual + 512] * 32).total
    expected = 100 * oft_analytic_flops(model, seq, kv, mlp).total / full
    assert expected < 100 * oft_analytic_flops(model, seq, kv).total / full  # the MLPs' smaller counts count
    assert run["flops_percent_7b"] == pytest.approx(expected, rel=1e-12)
    assert 50 < expected < 90
    with ResultStore(tmp_path / "r.sqlite", readonly=True) as store:
        text = format_report(summarize(store))
    assert f"{expected:.1f} % of the full model (vision towers included; from each layer's measured token counts)" in text
    # the two counts alone still give no number for ToMe (its schedule is per layer)
    assert flops_percent_7b("tome", {"r": 13}, 511.0, 108.0, 32, [INSTRUCTION]) is None


def test_shallow_runs_and_runs_with_unmeasured_episodes_keep_the_rebuilt_schedule(tmp_path: Path) -> None:
    two = ([100, 60], [100, 60], [100, 60])
    _store_run(tmp_path / "tiny.sqlite", "tome", {"r": 13}, "random:tiny:seed=0", (80.0, 40.0), [two] * 2)
    assert _only_run(tmp_path / "tiny.sqlite")["flops_percent_7b"] is None  # 2 layers cannot be stretched to 32
    seq = [600] * 32
    db = tmp_path / "mixed.sqlite"
    _store_run(db, "tome", {"r": 13}, "ckpt@0123456789ab", (512.0, 512.0), [(seq, seq, seq)] * 2, trial=0)
    _store_run(db, "tome", {"r": 13}, "ckpt@0123456789ab", (512.0, 512.0), None, trial=1)  # e.g. before schema 3
    run = _only_run(db)
    assert run["layer_lengths"] is None and run["flops_percent_7b"] is None
    # a model with another camera layout (one view: 256 visual tokens) is not priced as the 2-view 7B
    one_view = tmp_path / "one_view.sqlite"
    _store_run(one_view, "none", {}, "ckpt@0123456789ab", (256.0, 256.0), [([344] * 32,) * 3] * 2, visual_in=256.0)
    assert _only_run(one_view)["flops_percent_7b"] is None
    assert run_flops_percent("none", {}, "ckpt@0123456789ab", 512.0, 512.0, [INSTRUCTION], None) == pytest.approx(100.0)


@pytest.mark.usefixtures("one_torch_thread")
def test_a_rollout_at_the_7b_depth_stores_what_each_layer_ran_and_the_report_prices_it(
    tmp_path: Path, task  # noqa: F811
) -> None:
    """SparseVLM at its published layers (2, 6, 15) on a 32-layer tiny model: real queries."""
    policy = build_policy(PolicySpec(suite="libero_spatial", random_model="tiny", method="sparsevlm", layers=32))
    db = tmp_path / "r.sqlite"
    with ResultStore(db) as store:
        run_eval(EvalPlan(suite="libero_spatial", tasks=(0,), trials=1, max_steps=16), policy, store, version="test",
                 progress=False, env_factory=lambda _: StillEnv(), tasks=[task], simulator=SIM)
        (row,) = store.episodes(status="finished")
    stored = json.loads(row["layer_lengths_json"])
    assert stored["queries"] == row["num_queries"] == 2 and stored["visual_in"] == 512.0
    last = policy.model.last_stats
    assert len(stored["seq"]) == 32 and stored["seq"][0] == last.seq_len_per_layer[0][0]
    drops = [i for i in range(1, 32) if stored["seq"][i] < stored["seq"][i - 1]]
    assert drops == [3, 7, 16]  # it scores at layers 2, 6 and 15 and prunes what enters the next one
    run = _only_run(db)
    cfg = seven_b_model().config
    prompt, _ = prompt_tokens(row["instruction"])
    non_visual = stored["seq"][0] - run["suite_total"]["kept_stage1"]
    assert non_visual == 1 + 1 + prompt + cfg.chunk * cfg.action_dim + 1
    assert run["flops_percent_7b"] is not None and 0 < run["flops_percent_7b"] < 100
    model = seven_b_model()
    seq = [int(round(x)) for x in stored["seq"]]
    full = oft_analytic_flops(model, [int(non_visual) + 512] * 32).total
    assert run["flops_percent_7b"] == pytest.approx(100 * oft_analytic_flops(model, seq, seq).total / full, rel=1e-12)
