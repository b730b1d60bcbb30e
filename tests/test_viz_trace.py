"""The traces behind ``team-vla viz``: TEAM's stage-1 masks and merge sources (TeamTracer) and
any method's kept set per pruning point (KeptSetRecorder) are what the real compressors did."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from methods_helpers import hand_state, segments  # noqa: E402

import team_vla  # noqa: E402
from team_vla.compress.api import make_compressor, make_options  # noqa: E402
from team_vla.compress.wrappers.kept_trace import KeptSetRecorder, trace_kept  # noqa: E402
from team_vla.compress.layout import Role  # noqa: E402
from team_vla.compress.team import TeamCompressor  # noqa: E402
from team_vla.compress.team_trace import TeamTracer, trace_team  # noqa: E402
from team_vla.config import TeamConfig  # noqa: E402
from team_vla.eval.policy import fit_to_depth  # noqa: E402
from team_vla.ops import density, merge_weights  # noqa: E402

GRID = 4  # 16 patches a view in the hand-made states


def _visual_block(state, view: int) -> slice:
    p = GRID * GRID
    return slice(1 + view * p, 1 + (view + 1) * p)  # BOS, then the views in order


def test_tracer_places_anchors_in_their_view_and_cell():
    """A text token equal to patch 6 of view 0 and one equal to patch 13 of view 1 (joint
    argmax) are anchors at cells (1, 2) of view 0 and (3, 1) of view 1, nowhere else."""
    state = hand_state([segments(2, GRID, 2, 2, 3)], GRID, dim=16, seed=3)
    h = state.hidden.clone()
    inst = state.layout.mask(Role.INSTRUCTION)[0].nonzero(as_tuple=True)[0]
    h[0, inst[0]] = h[0, _visual_block(state, 0)][6]
    h[0, inst[1]] = h[0, _visual_block(state, 1)][13]
    state = type(state)(h, state.position_ids, state.layout)
    cfg = TeamConfig(context_ratio=0.0, merge_budget=None, anchor_scope="joint", use_expansion=False)
    tracer = TeamTracer(cfg)
    tracer.begin(state)
    tracer.before_backbone(state)
    trace = tracer.trace()
    expected = np.zeros((2, GRID, GRID), dtype=bool)
    expected[0, 1, 2] = expected[1, 3, 1] = True
    np.testing.assert_array_equal(trace.anchors, expected)
    np.testing.assert_array_equal(trace.kept, expected)
    assert trace.expanded is None and trace.context.sum() == 0 and trace.merge is None
    np.testing.assert_array_equal(trace.density, density(torch.from_numpy(expected)[None], 3)[0].numpy())


def test_tracer_merge_sources_and_weights():
    """M = 1 with the guide equal to one visual token: that token is the only source, every
    other visual token a target assigned to it, carrying its full weight (rows sum to 1)."""
    state = hand_state([segments(2, GRID, 2, 2, 3)], GRID, dim=16, seed=5)
    h = state.hidden.clone()
    guides = state.layout.mask(Role.INSTRUCTION, Role.ACTION)[0].nonzero(as_tuple=True)[0]
    h[0, guides] = h[0, _visual_block(state, 1)][9].clone()  # every guide points at view 1, patch 9
    state = type(state)(h, state.position_ids, state.layout)
    cfg = TeamConfig(context_ratio=1.0, merge_budget=1, merge_layer=0)
    tracer = TeamTracer(cfg)
    tracer.begin(state)
    out = tracer.before_layer(0, tracer.before_backbone(state))
    merge = tracer.trace().merge
    assert merge is not None and merge.layer == 0 and merge.mode == "merge"
    assert merge.sources.tolist() == [16 + 9]
    assert sorted(merge.targets.tolist()) == [i for i in range(32) if i != 25]
    np.testing.assert_allclose(merge.weights.sum(axis=1), 1.0, rtol=1e-6)  # a 31-term float32 softmax row: sqrt(31) * 2**-24 = 3.3e-7
    assert merge.assignment.tolist() == [0] * 31
    assert merge.received.tolist() == pytest.approx([31.0])
    assert int(out.layout.count(Role.VISUAL)[0]) == 1
    grid = tracer.trace().merge_grid()
    assert grid[1, 2, 1] == 0 and (grid == 0).all()  # every cell ends in the one source


@pytest.fixture(scope="module")
def query_small(small):
    """The 8-layer tiny model and one query's inputs (conftest's ``small``), on one thread
    (see conftest's ``one_torch_thread``: a tiny forward is ~10x faster on a busy machine)."""
    model, inputs = small
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield model, inputs, lambda: model.forward_tokens(**inputs)
    torch.set_num_threads(threads)


def test_trace_team_equals_the_real_compressor(query_small):
    """trace_team's kept set and sources are the ones TeamCompressor keeps on the same
    query; masks nest (anchors within expanded within kept; context within kept);
    the model's own method is back afterwards."""
    model, _, forward = query_small
    cfg = fit_to_depth(TeamConfig.preset("libero_spatial", tau=2), model.num_backbone_layers)
    before = model.compressor
    trace = trace_team(model, cfg, forward)
    assert model.compressor is before
    team_vla.compress(model, TeamCompressor(cfg))
    try:
        forward()
        stats = model.last_stats
    finally:
        team_vla.compress(model, None)
    kept_ids = [np.flatnonzero(v).tolist() for v in trace.kept]
    assert kept_ids == [sorted(v) for v in stats.kept_patches[0]]
    assert trace.anchors is not None and trace.expanded is not None
    assert not (trace.anchors & ~trace.expanded).any() and not (trace.expanded & ~trace.kept).any()
    np.testing.assert_array_equal(trace.kept, trace.expanded | trace.context)
    assert trace.context.sum() == 51  # round(0.1 * 512)
    merge = trace.merge
    assert merge is not None and len(merge.sources) == stats.visual_after_stage2[0] == 50
    assert sorted(merge.sources.tolist() + merge.targets.tolist()) == np.flatnonzero(trace.kept.reshape(-1)).tolist()
    assert merge.weights.shape == (len(merge.targets), 50)


def test_merge_weights_are_the_merge_applied(query_small):
    """The merged source states equal (S + W.T T) / (1 + W.T 1) with the traced W."""
    model, _, forward = query_small
    cfg = fit_to_depth(TeamConfig.preset("libero_goal"), model.num_backbone_layers)

    class Probe(TeamTracer):
        def before_layer(self, layer, state):
            out = super().before_layer(layer, state)
            if layer == self.config.merge_layer:
                self.states = (state, out)
            return out

    probe = Probe(cfg)
    with team_vla.compressed(model, probe):
        forward()
    merge, (before, after) = probe.trace().merge, probe.states
    p = before.layout.grid ** 2

    def by_id(st):
        lay = st.layout
        pos = lay.visual[0].nonzero(as_tuple=True)[0]
        return {int(lay.views[0, q] * p + lay.patches[0, q]): st.hidden[0, q].float() for q in pos}

    old, new = by_id(before), by_id(after)
    src = torch.stack([old[i] for i in merge.sources.tolist()])
    tgt = torch.stack([old[i] for i in merge.targets.tolist()])
    w = torch.from_numpy(merge.weights)
    np.testing.assert_allclose(w.numpy(), merge_weights(src[None], tgt[None])[0].numpy(), rtol=1e-6)  # the same float32 function, another batch shape
    expected = (src + w.T @ tgt) / (1 + w.sum(dim=0))[:, None]
    got = torch.stack([new[i] for i in merge.sources.tolist()])
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)  # float32 re-derivation of the merge: reordered sums


def test_recorder_changes_nothing_and_records_fastv_cut(query_small):
    """FastV through the recorder: the same actions bit for bit, one pruning point right
    after its scoring layer, 128 patches a view (keep = half, split per view)."""
    model, _, forward = query_small
    opts = fit_to_depth(make_options("fastv"), model.num_backbone_layers)
    team_vla.compress(model, make_compressor(opts))
    try:
        plain = forward().normalized_actions
    finally:
        team_vla.compress(model, None)
    recorder = KeptSetRecorder(make_compressor(opts))
    with team_vla.compressed(model, recorder):
        traced = forward().normalized_actions
        stats = model.last_stats
    assert torch.equal(plain, traced)
    assert recorder.visual_in is not None and recorder.visual_in.count == 512
    assert [pt.layer for pt in recorder.points] == [opts.score_layer + 1]
    assert recorder.points[0].kept.sum(axis=(1, 2)).tolist() == [128, 128]
    assert recorder.points[0].count == stats.visual_after_stage2[0]


def test_sparsevlm_kept_set_per_pruning_point(query_small):
    """SparseVLM on 8 layers: its three cuts (after layers 0, 2, 4) each recorded, the kept
    patches fewer at each cut and each one a survivor of the cut before, its recycled tokens
    counted apart (no patch of their own), the last count the method's own."""
    model, _, forward = query_small
    opts = fit_to_depth(make_options("sparsevlm"), model.num_backbone_layers)
    assert opts.layers == (0, 2, 4)
    visual_in, points = trace_kept(model, make_compressor(opts), forward)
    assert [pt.layer for pt in points] == [1, 3, 5]
    placed = [int(pt.kept.sum()) for pt in points]
    assert placed == sorted(placed, reverse=True)
    for pt, k in zip(points, opts.counts(512)):  # k kept (recycled ones re-scored too), then new recycled
        assert int(pt.kept.sum()) <= k < pt.count
    assert points[-1].count == model.last_stats.visual_after_stage2[0]
    prev = visual_in.kept
    for pt in points:
        assert not (pt.kept & ~prev).any()
        prev = pt.kept
    assert all(pt.unplaced.sum() > 0 for pt in points)


def test_tracer_refuses_a_batch():
    model_inputs = hand_state([segments(2, GRID, 2, 2, 3)] * 2, GRID)
    with pytest.raises(ValueError, match="one query at a time"):
        TeamTracer(TeamConfig()).begin(model_inputs)
    with pytest.raises(ValueError, match="no forward pass"):
        TeamTracer(TeamConfig()).trace()
    with pytest.raises(ValueError, match="Compressor"):
        KeptSetRecorder("fastv")  # type: ignore[arg-type]

