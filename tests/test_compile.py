"""The compiled forward (issue 18 step 3), traced by dynamo: every registered method on both
Prismatic families (OpenVLA-OFT, OpenVLA) compiles its graphs with ``fullgraph=True`` (a
graph break raises) and equals the eager forward, with the same kept tokens; the segment
plan of each method is pinned; a batch of 3 equals 3 singles under compile.

Split for the default run's time budget: here the graphs are traced with dynamo's "eager"
backend (the same tracing, guards and recompiles as inductor, without code generation):
every method on OFT and TEAM on OpenVLA in the default run, OpenVLA's other methods marked
slow; the batch test runs TEAM on OFT by default, the rest slow. tests/test_compile_inductor.py compiles with inductor;
tests/test_compile_recompiles.py counts the graphs a task's frames make.
"""

from __future__ import annotations

import pytest

from team_vla.compress.segments import plan_layers
from team_vla.graphs import compile_counters

from compile_helpers import (
    DEPTH, METHODS, REORDERED, TEMPORAL, assert_same, attach, compiled_tiny, episode, queries, rel_l2, result,
)
from methods_helpers import single

pytestmark = pytest.mark.usefixtures("one_torch_thread")

#: the layer runs each method's hooks leave on the 4-layer model (after a forward set its
#: layers); every other layer runs eagerly, its hook inside (both families alike)
PLANS = {
    "none": ((0, 4),),
    "team": ((0, 2), (2, 4)),  # stage 2 before layer 2: two graphs, stage 1 before layer 0
    "random": ((0, 4),),  # acts before layer 0 only
    "uniform": ((0, 4),),
    "fastv": ((1, 4),),  # scores in layer 0 (eager), prunes before layer 1
    "efficientvla": ((0, 2), (3, 4)),  # scores in layer 2, prunes before layer 3
    "sparsevlm": ((3, 4),),  # scores in layers 0..2
    "specprune": ((2, 4),),  # scores in layers 0 and 1, prunes before 1 and 2
    "tome": (),  # reads keys and merges inside every layer
    "vla_cache": (),  # every layer feeds its cache and scores its attention
}
DEFAULT_OPENVLA = ("team",)


def compiled(family: str):
    return compiled_tiny(family, "eager")


def _cases() -> list:
    out = [pytest.param("oft", n, id=f"oft-{n}") for n in METHODS]
    out += [
        pytest.param("openvla", n, id=f"openvla-{n}", marks=() if n in DEFAULT_OPENVLA else pytest.mark.slow)
        for n in METHODS
    ]
    return out


def test_every_registered_method_has_its_plan() -> None:
    assert set(METHODS) == set(PLANS)


@pytest.mark.parametrize(("family", "name"), _cases())
def test_compiled_equals_eager_with_no_graph_break_and_the_pinned_plan(family: str, name: str) -> None:
    model = compiled(family)
    inputs = queries(model, 3 if name in TEMPORAL else 1)
    eager = episode(model, name, inputs, compiled=False)
    before = compile_counters()
    out = episode(model, name, inputs, compiled=True)
    assert compile_counters()["graph_breaks"] == before["graph_breaks"] == 0
    assert_same(out, eager)
    assert plan_layers(model.compressor, DEPTH).runs == model._graphs.plan.runs == PLANS[name]
    met = {(a, b) for a, b, _, _ in model._graphs.met}
    # every run went through its graph; SparseVLM's own layout keeps a width off the ladder
    # after its first cut, so its last run stays eager (VLA-Cache and ToMe have no run)
    assert met == (set() if name == "sparsevlm" else set(PLANS[name]))


@pytest.mark.parametrize(
    ("family", "name"),
    [
        pytest.param(f, n, marks=() if (f, n) == ("oft", "team") else pytest.mark.slow)
        for f in ("oft", "openvla")
        for n in ("none", "team")
    ],
)
def test_batch_of_three_equals_three_singles_under_compile(family: str, name: str) -> None:
    model = compiled(family)
    batch = queries(model, 1, batch=3)[0]
    attach(model, name)
    together = result(model, batch)
    for b in range(3):
        attach(model, name)  # fresh state: each single draws as its batch row did
        alone = result(model, single(batch, b))
        assert rel_l2(together["actions"][b], alone["actions"][0]) <= REORDERED  # another batch: reordered sums
        assert together["kept"][b : b + 1] == alone["kept"]  # TEAM's kept patches (none keeps no list)
