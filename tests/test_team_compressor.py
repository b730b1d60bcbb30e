"""TeamCompressor on synthetic backbone states (no model): counts, invariants, batching."""

from __future__ import annotations

import pytest
import torch

from team_vla import TeamConfig, compress
from team_vla.compress import Compressor, Role, Segment, SequenceState, TeamCompressor, TokenLayout


def oft_like_rows(instr_lengths: list[int]) -> list[list[Segment]]:
    rows = []
    for n in instr_lengths:
        rows.append(
            [
                Segment(Role.BOS, 1),
                Segment(Role.VISUAL, 256, view=0),
                Segment(Role.VISUAL, 256, view=1),
                Segment(Role.PROPRIO, 1),
                Segment(Role.TEMPLATE, 9),
                Segment(Role.INSTRUCTION, n),
                Segment(Role.TEMPLATE, 4),
                Segment(Role.TEMPLATE, 1, readout=True),
                Segment(Role.ACTION, 55, readout=True),
                Segment(Role.ACTION, 1),
                Segment(Role.STOP, 1),
            ]
        )
    return rows


def make_state(instr_lengths: list[int], d: int = 32, seed: int = 0) -> SequenceState:
    layout = TokenLayout.from_segments(oft_like_rows(instr_lengths), grid=16)
    b, s = layout.roles.shape
    g = torch.Generator().manual_seed(seed)
    hidden = torch.randn(b, s, d, generator=g) * layout.valid.unsqueeze(-1)
    pos = torch.arange(s).expand(b, s) * layout.valid
    return SequenceState(hidden, pos.clone(), layout)


def run(comp: Compressor, state: SequenceState, layers: int = 4) -> list[SequenceState]:
    comp.begin(state)
    states = [comp.before_backbone(state)]
    for i in range(layers):
        states.append(comp.before_layer(i, states[-1]))
    return states


@pytest.mark.parametrize("u, kept", [(0.1, 51), (0.25, 128), (0.3, 154), (0.4, 205)])
def test_context_only_counts(u: float, kept: int) -> None:
    comp = TeamCompressor(TeamConfig(context_ratio=u, merge_budget=None, use_anchors=False))
    out = run(comp, make_state([12]))[0]
    assert int(out.layout.count(Role.VISUAL)) == kept
    assert sum(comp.stats.resolve().visual_after_stage1[0]) == kept
    # non-visual tokens all survive, readout intact
    assert int(out.layout.count(Role.INSTRUCTION)) == 12
    assert int(out.layout.readout_count) == 56


@pytest.mark.parametrize("m", [50, 80, 110, 130])
def test_exactly_m_visual_tokens_after_the_merge_layer(m: int) -> None:
    comp = TeamCompressor(TeamConfig(context_ratio=0.4, merge_budget=m, merge_layer=2))
    states = run(comp, make_state([12]))
    assert int(states[0].layout.count(Role.VISUAL)) > m  # stage 1 kept more than M
    assert int(states[2].layout.count(Role.VISUAL)) > m  # before layer 2: untouched
    assert int(states[3].layout.count(Role.VISUAL)) == m
    assert comp.stats.resolve().visual_after_stage2 == [m]
    assert int(states[3].layout.readout_count) == 56


def test_keep_all_is_the_identity_object() -> None:
    state = make_state([7])
    comp = TeamCompressor(TeamConfig.keep_all())
    states = run(comp, state)
    assert all(s is state for s in states)


def test_kept_tokens_keep_order_and_original_positions() -> None:
    state = make_state([10])
    out = run(TeamCompressor(TeamConfig(context_ratio=0.25, merge_budget=None)), state)[0]
    pos = out.position_ids[0]
    assert torch.all(pos[1:] > pos[:-1])
    torch.testing.assert_close(out.hidden[0], state.hidden[0, pos])


def test_merge_sources_are_the_top_m_and_carry_the_merged_mean_for_one_source() -> None:
    state = make_state([10])
    comp = TeamCompressor(TeamConfig(context_ratio=1.0, merge_budget=1, merge_layer=0))
    comp.begin(state)
    out = comp.before_layer(0, state)
    vis = out.layout.visual[0]
    assert int(vis.sum()) == 1
    expected = state.hidden[0][state.layout.visual[0]].mean(dim=0)
    torch.testing.assert_close(out.hidden[0][vis][0], expected, rtol=1e-5, atol=1e-6)  # a 10-term float32 mean: sqrt(10) * 2**-24


def test_prune_mode_keeps_source_values() -> None:
    state = make_state([10])
    comp = TeamCompressor(TeamConfig(context_ratio=1.0, merge_budget=20, merge_layer=0, merge_mode="prune"))
    comp.begin(state)
    out = comp.before_layer(0, state)
    pos = out.position_ids[0]
    torch.testing.assert_close(out.hidden[0], state.hidden[0, pos])
    assert int(out.layout.count(Role.VISUAL)) == 20


def test_batch_equals_single_samples() -> None:
    cfg = TeamConfig(context_ratio=0.1, merge_budget=30, merge_layer=1, tau=2, seed=3)
    batch = make_state([5, 12, 8], seed=1)
    out_b = run(TeamCompressor(cfg), batch)[-1]
    one_by_one = TeamCompressor(cfg)  # a batch equals consecutive calls (same generator stream)
    for b in range(3):
        n = int(batch.layout.valid[b].sum())
        single = SequenceState(
            batch.hidden[b : b + 1, :n],
            batch.position_ids[b : b + 1, :n],
            TokenLayout.from_segments([oft_like_rows([[5, 12, 8][b]])[0]], grid=16),
        )
        out_s = run(one_by_one, single)[-1]
        m = int(out_b.layout.valid[b].sum())
        assert m == out_s.hidden.shape[1]
        assert torch.equal(out_b.position_ids[b, :m], out_s.position_ids[0])
        torch.testing.assert_close(out_b.hidden[b, :m], out_s.hidden[0], rtol=1e-5, atol=1e-6)  # reordered float32 sums, tests/bounds.py
        assert not out_b.layout.valid[b, m:].any()


def test_same_seed_same_kept_set_and_reset_replays() -> None:
    cfg = TeamConfig(context_ratio=0.1, merge_budget=None, tau=2, seed=11)
    comp = TeamCompressor(cfg)
    state = make_state([9], seed=4)
    first = run(comp, state)[0].position_ids
    comp.reset()
    again = run(comp, state)[0].position_ids
    other = run(TeamCompressor(cfg), state)[0].position_ids
    assert torch.equal(first, again) and torch.equal(first, other)


def test_sparse_draws_come_from_one_cpu_generator_seeded_by_the_config() -> None:
    """The same seed keeps the same tokens on every device: the draws are made on the CPU."""
    from team_vla.ops import expand_mask

    cfg = TeamConfig(context_ratio=0.0, merge_budget=None, tau=3, seed=5)
    comp = TeamCompressor(cfg)
    assert comp.generator.device.type == "cpu"
    anchors = torch.rand(1, 2, 16, 16, generator=torch.Generator().manual_seed(2)) > 0.9
    ours = expand_mask(anchors, 3, 3, comp.generator)
    ref = expand_mask(anchors, 3, 3, torch.Generator(device="cpu").manual_seed(5))
    assert torch.equal(ours, ref) and bool((ours & ~anchors).any())
    comp.reset()
    assert torch.equal(expand_mask(anchors, 3, 3, comp.generator), ref)


def test_stats_are_recorded() -> None:
    comp = TeamCompressor(TeamConfig.preset("libero_goal", merge_layer=2))
    run(comp, make_state([10]))
    s = comp.stats.resolve()
    assert s.visual_in == [512]
    assert len(s.visual_after_stage1[0]) == 2 and sum(s.visual_after_stage1[0]) >= 128
    assert s.visual_after_stage2 == [80]
    assert {"stage1", "stage2"} <= set(s.timings_ms)
    assert len(s.kept_patches[0]) == 2


def test_empty_instruction_with_anchors_is_an_error() -> None:
    comp = TeamCompressor(TeamConfig())
    with pytest.raises(ValueError, match="empty instruction"):
        run(comp, make_state([0]))


def test_zero_context_without_anchors_keeps_one_token_a_view_and_warns() -> None:
    comp = TeamCompressor(TeamConfig(context_ratio=0.0, use_anchors=False, merge_budget=None))
    with pytest.warns(RuntimeWarning, match="kept no visual token"):
        out = run(comp, make_state([4]))[0]
    assert comp.stats.resolve().visual_after_stage1 == [[1, 1]]
    assert int(out.layout.count(Role.VISUAL)) == 2


class FakeModel:
    num_backbone_layers = 4

    def __init__(self) -> None:
        self.compressor = Compressor()


def test_compress_checks_merge_layer_against_depth_and_detaches() -> None:
    model = FakeModel()
    with pytest.raises(ValueError, match=r"merge_layer must be in \[0, 3\].*got 16"):
        compress(model, "libero_goal")
    assert type(model.compressor) is Compressor
    compress(model, TeamConfig(merge_layer=3))
    assert isinstance(model.compressor, TeamCompressor)
    compress(model, None)
    assert type(model.compressor) is Compressor
    with pytest.raises(ValueError, match="preset must be one of"):
        compress(model, "libero_90")
