"""The layer loop both model families run (``compress.loop``): hook order, stop and skipped
layers on a fake step; recompute-on-replace; and the same hook order from OpenVLA-OFT's
backbone and pi0's prefix for one recording method."""

from __future__ import annotations

import pytest
import torch

from team_vla.compress import Compressor, Role, SequenceState, TokenLayout
from team_vla.compress.base import CompressionStats
from team_vla.compress.loop import WhenReplaced, run_layers
from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT
from team_vla.models.pi0 import Pi0, Pi0Config

from test_oft_backbone import Recorder, _inputs
from test_pi0_model import make_inputs


def _state(n: int = 5) -> SequenceState:
    roles = torch.full((1, n), int(Role.VISUAL))
    layout = TokenLayout(roles=roles, views=torch.zeros(1, n, dtype=torch.long), patches=torch.arange(n)[None],
                         readout=torch.zeros(1, n, dtype=torch.bool), num_views=1, grid=(1, n))
    return SequenceState(torch.zeros(1, n, 4), torch.arange(n)[None], layout)


class Logger(Compressor):
    attention_layers = frozenset({1, 2})

    def __init__(self) -> None:
        super().__init__()
        self.log: list[tuple] = []

    def begin(self, state: SequenceState) -> None:
        super().begin(state)
        self.log.append(("begin",))

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        self.log.append(("before_layer", layer))
        return state

    def after_attention(self, layer: int, probs: torch.Tensor, state: SequenceState) -> None:
        self.log.append(("after_attention", layer, float(probs.sum())))

    def end(self, state: SequenceState) -> None:
        self.log.append(("end",))


def test_the_loop_calls_the_hooks_in_order_and_stops_where_the_step_says() -> None:
    asked: list[tuple[int, bool]] = []

    def step(i: int, state: SequenceState, want: bool):
        asked.append((i, want))
        probs = None if i == 2 else torch.full((1, 1, 5, 5), float(i))  # layer 2 ran no attention (skipped)
        return state, probs, i == 3

    c = Logger()
    stats = CompressionStats()
    run_layers(_state(), c, 6, step, layer_stats=stats, label="fake")
    assert asked == [(0, False), (1, True), (2, True), (3, False)]
    assert c.log == [("begin",), ("before_layer", 0), ("before_layer", 1), ("after_attention", 1, 25.0),
                     ("before_layer", 2), ("before_layer", 3), ("end",)]
    assert sorted(stats.timings_ms) == [f"fake.layer{i:02d}" for i in range(4)]


def test_a_derived_value_is_recomputed_only_when_an_input_is_replaced() -> None:
    calls: list[int] = []
    derived = WhenReplaced(lambda t: calls.append(1) or t * 2)
    a, b = torch.ones(3), torch.ones(3)
    assert torch.equal(derived(a), a * 2) and torch.equal(derived(a), a * 2)
    assert len(calls) == 1
    derived(b)  # equal values, another object: recomputed
    assert len(calls) == 2


def _names(calls: list[tuple]) -> list[tuple]:
    return [c[:2] if c[0] in ("before_layer", "transform_kv", "after_attention") else c[:1] for c in calls]


def test_both_model_families_call_one_method_in_the_same_order() -> None:
    torch.manual_seed(0)
    oft = OpenVLAOFT.random(OFTConfig.tiny(), seed=0)
    pi0 = Pi0.random(Pi0Config.tiny(), seed=4)
    seen = []
    for model, run in ((oft, lambda m: m.forward_tokens(*_inputs()[:3])),
                       (pi0, lambda m: m.sample_actions(**make_inputs(1, m.config, libero=True)))):
        rec = Recorder()
        model.compressor = rec
        try:
            run(model)
        finally:
            model.compressor = Compressor()
        depth = model.num_backbone_layers
        assert _names(rec.calls) == [("begin",), ("before_backbone",), ("before_layer", 0), ("transform_kv", 0),
                                     ("before_layer", 1), ("after_attention", 1),
                                     *[("before_layer", i) for i in range(2, depth)], ("end",)], type(model).__name__
        assert len(rec.stats.resolve().seq_len_per_layer) == len(rec.stats.resolve().kv_len_per_layer) == depth
        seen.append(depth)
    assert seen == [2, 18]  # OFT's tiny backbone and pi0's tiny prefix


def test_a_merge_before_the_mlp_runs_per_row_in_a_rowwise_batch() -> None:
    """ToMe (it merges in ``before_mlp``) through serve's RowwiseCompressor: each row of a
    batch of two equals that row alone, and each MLP's token count is recorded per row."""
    import team_vla
    from team_vla.methods.tome import ToMeCompressor, ToMeOptions
    from team_vla.compress.wrappers.rows import RowwiseCompressor

    from methods_helpers import batch_inputs, single, small_model

    model = small_model(3)
    x = batch_inputs(model, 2)
    rows = [ToMeCompressor(ToMeOptions(r=30)), ToMeCompressor(ToMeOptions(r=30))]
    model.compressor = RowwiseCompressor(rows)
    batched = model.forward_tokens(**x).normalized_actions
    mlp = model.last_stats.mlp_len_per_layer
    seq = model.last_stats.seq_len_per_layer
    for b in range(2):
        team_vla.compress(model, ToMeOptions(r=30))
        alone = model.forward_tokens(**single(x, b)).normalized_actions
        torch.testing.assert_close(batched[b : b + 1], alone, rtol=1e-4, atol=1e-5)  # batch vs single: reordered float32 sums (tests/bounds.py: well under 1e-5 rel. for these depths); rtol 10x for the smallest entries
        assert [m[0] for m in model.last_stats.mlp_len_per_layer] == [m[b] for m in mlp]
        assert [s[b] - m[b] for s, m in zip(seq, mlp)] == [30, 30, 30]
    team_vla.compress(model, None)


def test_a_layer_in_both_attention_layers_and_mlp_layers_is_refused() -> None:
    c = Logger()
    c.mlp_layers = frozenset({2})

    def step(i: int, state: SequenceState, want: bool):
        return state, None, False

    with pytest.raises(ValueError, match="layer 2's attention probabilities and changes its tokens before the MLP"):
        run_layers(_state(), c, 4, step)
