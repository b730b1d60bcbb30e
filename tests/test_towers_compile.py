"""The tower stage under ``team_vla.compile``: with a fixed r every length is fixed, so the
towers stay one compiled graph (the graph count equals the stock model's, no graph break),
and the compiled forward equals the eager one (slow: dynamo traces the towers)."""

from __future__ import annotations

import pytest
import torch
import torch._dynamo as dynamo
from torch._dynamo.utils import counters

import team_vla
from compile_helpers import BUCKETS, tiny_oft
from methods_helpers import batch_inputs, single
from team_vla.graphs import decompile

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]


def _compiled_run(model, inputs, towers):
    team_vla.compress(model, "team", preset="libero_goal", merge_layer=1, towers=towers)
    eager = model.forward_tokens(**inputs)
    team_vla.compile(model, buckets=BUCKETS, backend="eager")
    dynamo.reset()
    counters.clear()
    try:
        out = model.forward_tokens(**inputs)
        again = model.forward_tokens(**inputs)
        return eager, out, again, counters["stats"]["unique_graphs"], sum(counters["graph_break"].values())
    finally:
        decompile(model)
        team_vla.compress(model, None, towers=None)


def test_the_tower_stage_compiles_into_the_same_graphs() -> None:
    model = tiny_oft(2)
    inputs = single(batch_inputs(model, 1), 0)
    _, _, _, stock_graphs, stock_breaks = _compiled_run(model, inputs, None)
    for towers in (("tome", {"r": (10, -1.0)}), ("tomesd", {})):
        eager, out, again, graphs, breaks = _compiled_run(model, inputs, towers)
        assert (graphs, breaks) == (stock_graphs, stock_breaks) == (graphs, 0), towers
        # the eager backend runs the same kernels; the bucket padding of the compiled layer runs
        # reorders float32 sums (the stock model shows the same ~3e-6)
        torch.testing.assert_close(out.normalized_actions, eager.normalized_actions, rtol=1e-4, atol=1e-4)
        assert torch.equal(out.vision_features, eager.vision_features)
        assert torch.equal(again.normalized_actions, out.normalized_actions)
