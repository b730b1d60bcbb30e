"""SmolVLA's compiled forward (``team_vla.compile``): the tower + connector, each hook-free run of
prefix layers and one denoising step, each ``torch.compile(fullgraph=True)`` (a graph break
raises); compiled == eager to the float32 reordering bound (``tests/bounds.py``: the prefix is
padded to a bucket, which reorders sums) with the same kept tokens and layer widths. Traced
with dynamo's "eager" backend (tracing and guards, no code generation); the first traced query
took 15-17 s on the loaded 2-core CPU, so the file is in the slow pass."""

from __future__ import annotations

import pytest
import torch

import team_vla
from team_vla.graphs import eager_forward
from team_vla.models.smolvla import SmolVLA, SmolVLAConfig

from test_smolvla_model import make_inputs, rel_l2, reorder_bound

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]

STEPS = 2


@pytest.mark.parametrize("method", ["none", "team", "fastv", "tome"])
def test_smolvla_traced_compiled_equals_eager(method: str) -> None:
    model = SmolVLA.random(SmolVLAConfig.tiny(), seed=3)
    spec = model.team_preset("libero_goal") if method == "team" else method
    team_vla.compress(model, None if method == "none" else spec if method == "team" else None)
    if method in ("fastv", "tome"):
        from team_vla.compress.api import make_options

        opts = make_options(method)
        team_vla.compress(model, opts.fit_to_depth(16) if hasattr(opts, "fit_to_depth") else opts)
    team_vla.compile(model, backend="eager")
    x = make_inputs(model, 2)
    compiled = model.sample_actions(**x, num_steps=STEPS)
    c_stats = model.last_stats
    assert {"vision", "denoise"} <= set(model._graphs._modules)
    # ToMe merges before every layer's MLP: no hook-free run of layers, every layer eager
    assert bool(model._graphs.met) == (method != "tome"), "layer runs through a graph"
    model.reset()
    with eager_forward(model):
        eager = model.sample_actions(**x, num_steps=STEPS)
    e_stats = model.last_stats
    assert c_stats.kept_patches == e_stats.kept_patches
    assert c_stats.seq_len_per_layer == e_stats.seq_len_per_layer
    for i in range(2):
        assert rel_l2(compiled[i], eager[i]) <= reorder_bound(model, STEPS), method
    assert bool(torch.isfinite(compiled).all())


def test_smolvla_warmup_compiles_every_rung_of_the_plan() -> None:
    """What ``--compile`` adds after ``team_vla.compile`` (``eval.compiled.warm_up``): SmolVLA's
    synthetic query, then every hook-free run of TEAM's plan at every bucket width (eager backend)."""
    from team_vla.eval.compiled import warm_up

    model = SmolVLA.random(SmolVLAConfig.tiny(), seed=3)
    team_vla.compress(model, model.team_preset("libero_goal"))
    team_vla.compile(model, backend="eager", buckets=(64, 128, 177))
    report = warm_up(model)
    assert report["buckets"] == [64, 128, 177] and report["graphs"] > 0
    runs = {(start, end) for start, end, _, _ in model._graphs.met}
    assert runs == {(0, 8), (8, 16)}  # TEAM's merge at layer 8 splits the prefix in two runs
    assert {w for _, _, w, _ in model._graphs.met} == {64, 128, 177}
    out = model.sample_actions(**make_inputs(model, 1), num_steps=STEPS)
    assert bool(torch.isfinite(out).all())
