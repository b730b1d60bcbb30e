"""The compiled forward with inductor (issue 18 step 3) on the CPU: the graphs compile with
``fullgraph=True`` (a graph break raises), compiled == eager (float32 rel. L2 within tests/bounds.py's reordered-sum bound) with
the same kept tokens, per model family.

All marked slow (CI's last pass runs them): inductor compiles each graph's C++ code, and
with a cold cache (a fresh CI machine) even the smallest case, TEAM on OpenVLA-OFT (towers,
projector, head, TEAM's two layer runs), took 87-132 s on the 2-core CPU, more than the
default run's budget leaves. tests/test_compile.py traces every method with dynamo's "eager"
backend (same graphs, same fullgraph check, no C++) in the default run.
"""

from __future__ import annotations

import pytest

from team_vla.graphs import compile_counters

from compile_helpers import METHODS, TEMPORAL, assert_same, compiled_tiny, episode, queries

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def compiled(family: str):
    return compiled_tiny(family, "inductor")


def _cases() -> list:
    return [
        pytest.param(f, n, id=f"{f}-{n}", marks=pytest.mark.slow)
        for f in ("oft", "openvla")
        for n in METHODS
    ]


@pytest.mark.parametrize(("family", "name"), _cases())
def test_inductor_compiled_equals_eager(family: str, name: str) -> None:
    model = compiled(family)
    assert model.compile_mode == "default"
    inputs = queries(model, 3 if name in TEMPORAL else 1)
    eager = episode(model, name, inputs, compiled=False)
    before = compile_counters()
    out = episode(model, name, inputs, compiled=True)
    after = compile_counters()
    assert after["graph_breaks"] == before["graph_breaks"] == 0
    assert_same(out, eager)
    if name == "team":
        assert {(a, b) for a, b, _, _ in model._graphs.met} == {(0, 2), (2, 4)}
