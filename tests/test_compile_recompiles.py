"""Graph counts of the compiled forward (issue 18 step 3): over 20 different frames of one
task the layer runs recompile only for the buckets they meet, a second task with another
instruction length adds no graph when its widths fall in the same buckets; a width above
the largest bucket runs eagerly with one warning; re-attaching a method re-plans; the
warm-up compiles every run at every bucket; ``team_vla.compile``'s checks.

Traced with dynamo's "eager" backend (its guards and recompiles are inductor's, without the
code generation); the tiny OFT model is shared with tests/test_compile.py.
"""

from __future__ import annotations

import warnings

import pytest

import team_vla
from team_vla.compress.base import Compressor
from team_vla.graphs import compile_counters, eager_forward

from compile_helpers import assert_same, attach, compiled_tiny, queries, result, tiny_oft

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def model():
    return compiled_tiny("oft", "eager")


def _span_entries(model) -> dict[tuple[int, int], int]:
    from team_vla.graphs.counters import cache_entries

    graphs = model._graphs
    return {key[:2]: cache_entries(fn.__wrapped__.__code__) for key, fn in graphs._spans.items()}


def test_recompiles_over_a_task_stay_within_the_buckets_met(model) -> None:
    attach(model, "team")
    before, entries_before = compile_counters(), _span_entries(model)  # other tests may have compiled some
    for q in queries(model, 20, instruction=0):  # 20 different frames of one task
        model.forward_tokens(**q)
    met = model._graphs.met
    entries = _span_entries(model)
    for run in ((0, 2), (2, 4)):
        widths = {w for a, b, w, _ in met if (a, b) == run}
        assert widths and entries[run] >= 1
        assert entries[run] - entries_before.get(run, 0) <= len(widths)  # at most one graph per bucket met
    after = compile_counters()
    assert after["recompiles"] - before["recompiles"] <= len(met)
    assert after["graph_breaks"] == 0

    first_task = set(met)
    frames_before = compile_counters()["frames"]
    for q in queries(model, 5, instruction=1):  # another instruction length (18 vs 31 tokens)
        model.forward_tokens(**q)
    assert queries(model, 1, instruction=1)[0]["input_ids"].shape[1] != queries(model, 1)[0]["input_ids"].shape[1]
    assert model._graphs.met <= first_task  # the same buckets ...
    assert compile_counters()["frames"] == frames_before  # ... and no new graph


def test_a_width_above_the_largest_bucket_runs_eagerly_with_one_warning(model) -> None:
    attach(model, "none")
    q = queries(model, 1)[0]
    with eager_forward(model):
        eager = [result(model, q)]
    ladder = model.buckets
    model.buckets = (64, 128)  # the prompt (~600 tokens) is wider
    model._graphs._warned = False
    try:
        with pytest.warns(RuntimeWarning, match="above the largest bucket 128"):
            out = [result(model, q)]
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            result(model, q)  # once per model
    finally:
        model.buckets = ladder
    assert_same(out, eager)
    assert model._graphs.met == set()


def test_re_attaching_a_method_re_plans_the_graphs(model) -> None:
    attach(model, "none")
    assert model._graphs.plan.runs == ((0, 4),)
    model.forward_tokens(**queries(model, 1)[0])
    assert model._graphs.met
    attach(model, "team")
    assert model._graphs.plan.runs == ((0, 2), (2, 4)) and model._graphs.met == set()
    with team_vla.compressed(model, None):
        assert model._graphs.plan.runs == ((0, 4),)
    assert model._graphs.plan.runs == ((0, 2), (2, 4))


def test_warmup_compiles_every_run_at_every_bucket(model) -> None:
    attach(model, "team")
    ladder = model.buckets
    model.buckets = (256, 640)
    messages: list[str] = []
    try:
        report = model.warmup(progress=messages.append)
    finally:
        model.buckets = ladder
    assert report["widths"] == [256, 640] and report["seconds"] > 0 and report["graphs"] >= 0
    assert {(a, b, w) for a, b, w, _ in model._graphs.met} >= {(0, 2, 256), (0, 2, 640), (2, 4, 256), (2, 4, 640)}
    assert any("layers 2..3 at width 640" in m for m in messages)


def test_compile_checks_its_mode_and_says_when_a_model_is_not_compiled() -> None:
    model = tiny_oft(depth=2)
    assert model.compile_mode is None
    with pytest.raises(ValueError, match="mode must be one of default, max-autotune, reduce-overhead"):
        team_vla.compile(model, mode="fast")
    with pytest.raises(RuntimeError, match="call team_vla.compile"):
        model.warmup()
    team_vla.compile(model, mode="max-autotune", buckets=(640,), backend="eager")
    assert model.compile_mode == "max-autotune" and model.buckets == (640,)
    team_vla.graphs.decompile(model)
    assert model.compile_mode is None


class _Undeclared(Compressor):
    """Overrides ``before_layer`` without saying where it acts (``before_layers`` None)."""

    name = "undeclared"

    def before_layer(self, layer: int, state):
        return state


class _Skipping(Compressor):
    name = "skipping"
    skip_layers = frozenset({1})
    attention_layers = frozenset({3})


def test_the_plan_splits_at_every_hook_layer() -> None:
    from team_vla.compress.segments import plan_layers

    assert _Undeclared().before_layers is None and _Undeclared().hook_layers is None
    assert plan_layers(_Undeclared(), 4).runs == ((0, 1), (1, 2), (2, 3), (3, 4))  # safe: a run per layer
    plan = plan_layers(_Skipping(), 6)
    assert plan.runs == ((0, 1), (2, 3), (4, 6)) and plan.skipped == (1,) and plan.eager == (3,)
    assert _Skipping().hook_layers == frozenset({1, 3})


def test_an_undeclared_before_layer_still_runs_before_every_layer(model) -> None:
    q = queries(model, 1)[0]
    team_vla.compress(model, _Undeclared())
    with eager_forward(model):
        eager = [result(model, q)]
    out = [result(model, q)]
    assert_same(out, eager)
    assert {(a, b) for a, b, _, _ in model._graphs.met} == {(0, 1), (1, 2), (2, 3), (3, 4)}


def test_warmup_on_a_suites_examples_compiles_only_what_they_meet(model) -> None:
    attach(model, "team")
    report = model.warmup(queries(model, 2), every_bucket=False)
    assert report["widths"] == sorted({w for _, _, w, _ in model._graphs.met}) and report["widths"]
    attach(model, "vla_cache")  # a temporal method: the warm-up queries leave no episode behind
    model.warmup(queries(model, 1), every_bucket=False)
    assert not model.compressor.holds_episode_state
