"""Every method inside the real OFT forward (tiny random model, real token geometry):
keep-everything is the plain model bit for bit, a batch of 3 equals 3 single calls, the
same seed gives the same kept set, and the trace's FLOPs."""

from __future__ import annotations

import pytest
import torch

import team_vla
from team_vla.flops.oft import oft_analytic_flops, token_counts, trace_flops
from team_vla.compress.layout import Role

from methods_helpers import batch_inputs, single, small_model

#: options that keep every token, per method
KEEP_ALL = {
    "random": {"keep": 10**6},
    "uniform": {"keep": 512},
    "fastv": {"keep": 512},
    "sparsevlm": {"keep": 10**6, "layers": (2, 5), "fractions": (0.5, 0.3)},
    "efficientvla": {"keep": 512},
    "tome": {"r": 0},
    "team": {"context_ratio": 1.0, "merge_budget": None},
    "none": {},
}
#: options that compress, fitted to the 8-layer test model
ACTIVE = {
    "random": {"keep": 150, "seed": 4},
    "uniform": {"keep": 150},
    "fastv": {"keep": 120},
    "sparsevlm": {"layers": (1, 3, 5)},
    "efficientvla": {"keep": 100},
    "tome": {"r": 17},
    "team": {"preset": "libero_goal", "merge_layer": 4, "tau": 2, "seed": 5},
    "sparsevlm_rank": {"schedule": "rank", "layers": (1, 4), "fractions": (0.5, 0.3), "rank_scale": 2.0, "rank_bias": 3.0},
    "fastv_last_joint": {"keep": 99, "query": "last", "per_view": False, "score_layer": 1},
    "efficientvla_one_shot": {"keep": 64, "diversity": "one_shot", "key_tokens": 8, "alpha": 0.25},
    "tome_no_prop": {"r": 9, "prop_attn": False},
    "sparsevlm_original_positions": {"positions": "original", "layers": (0, 6), "fractions": (0.4, 0.2)},
}


def _method(key: str) -> str:
    return key.split("_")[0]


@pytest.fixture(scope="module")
def model():
    return small_model(8)


@pytest.fixture(scope="module")
def inputs(model):
    return batch_inputs(model, 3)


@pytest.mark.parametrize("method", sorted(KEEP_ALL))
def test_keep_everything_is_the_plain_model_bit_for_bit(model, inputs, method: str) -> None:
    team_vla.compress(model, None)
    plain_single = model.forward_tokens(**single(inputs, 1))
    plain_batch = model.forward_tokens(**inputs)
    team_vla.compress(model, method, **KEEP_ALL[method])
    kept_single = model.forward_tokens(**single(inputs, 1))
    kept_batch = model.forward_tokens(**inputs)
    stats = model.last_stats
    team_vla.compress(model, None)
    for a, b in ((plain_single, kept_single), (plain_batch, kept_batch)):
        assert torch.equal(a.normalized_actions, b.normalized_actions)
        assert torch.equal(a.final_hidden_states, b.final_hidden_states)
    assert stats.seq_len_per_layer[0] == stats.seq_len_per_layer[-1]


@pytest.mark.parametrize("key", sorted(ACTIVE))
def test_a_batch_of_three_equals_three_single_calls(model, inputs, key: str) -> None:
    team_vla.compress(model, _method(key), **ACTIVE[key])
    batched = model.forward_tokens(**inputs)
    batch_layout = batched.layout
    batch_lens = model.last_stats.seq_len_per_layer
    team_vla.compress(model, _method(key), **ACTIVE[key])  # fresh state: singles draw in batch order
    singles = [model.forward_tokens(**single(inputs, b)) for b in range(3)]
    single_lens = []
    for b, out in enumerate(singles):
        torch.testing.assert_close(batched.normalized_actions[b], out.normalized_actions[0], rtol=1e-4, atol=1e-5)  # batch vs single: reordered float32 sums (tests/bounds.py: well under 1e-5 rel. for these depths); rtol 10x for the smallest entries
        real = batch_layout.valid[b]
        assert batch_layout.patches[b][real].tolist() == out.layout.patches[0].tolist()  # same kept set, same order
        assert batch_layout.views[b][real].tolist() == out.layout.views[0].tolist()
    team_vla.compress(model, None)
    # the batch trace holds each sample's own real length at every layer
    team_vla.compress(model, _method(key), **ACTIVE[key])
    for b in range(3):
        model.forward_tokens(**single(inputs, b))
        single_lens.append([row[0] for row in model.last_stats.seq_len_per_layer])
    team_vla.compress(model, None)
    assert [[row[b] for row in batch_lens] for b in range(3)] == single_lens
    full_len = int(inputs["attention_mask"][0].sum()) + 512 + 1 + 56 + 1
    assert batch_lens[-1][0] < full_len  # it did compress


@pytest.mark.parametrize("key", sorted(ACTIVE))
def test_same_seed_same_kept_set_and_actions(model, inputs, key: str) -> None:
    runs = []
    for _ in range(2):
        team_vla.compress(model, _method(key), **ACTIVE[key])
        out = model.forward_tokens(**inputs)
        runs.append((out.normalized_actions.clone(), out.layout.patches.clone(), out.layout.views.clone()))
    team_vla.compress(model, None)
    assert all(torch.equal(x, y) for x, y in zip(*runs))


@pytest.mark.parametrize("key", sorted(ACTIVE))
def test_read_out_and_counts_survive(model, inputs, key: str) -> None:
    team_vla.compress(model, _method(key), **ACTIVE[key])
    out = model.forward_tokens(**inputs)
    stats = model.last_stats
    team_vla.compress(model, None)
    assert out.layout.readout.sum(dim=1).tolist() == [56, 56, 56]
    assert torch.isfinite(out.normalized_actions).all()
    visual = out.layout.count(Role.VISUAL)
    assert bool((visual >= 1).all()) and bool((visual < 512).all())
    assert len(stats.seq_len_per_layer) == 8


def test_random_seed_changes_the_kept_set(model, inputs) -> None:
    sets = []
    for seed in (0, 1):
        team_vla.compress(model, "random", keep=100, seed=seed)
        sets.append(model.forward_tokens(**single(inputs, 0)).layout.patches.tolist())
    team_vla.compress(model, None)
    assert sets[0] != sets[1]


# ----------------------------------------------------------------------------- FLOPs of the trace
def test_trace_flops_of_a_team_forward_equal_the_analytic_formula(model, inputs) -> None:
    cfg = team_vla.TeamConfig(context_ratio=196 / 512, use_anchors=False, merge_budget=80, merge_layer=4)
    team_vla.compress(model, cfg)
    model.forward_tokens(**single(inputs, 0))
    stats = model.last_stats
    team_vla.compress(model, None)
    full_len = stats.seq_len_per_layer[0][0] - 196 + 512
    expected = oft_analytic_flops(model, token_counts(full_len, 512, 196, 80, 4, 8))
    got = trace_flops(model, stats.seq_len_per_layer)
    assert got.as_dict() == expected.as_dict()
    assert trace_flops(model, [row[0] for row in stats.seq_len_per_layer]).total == expected.total


def test_trace_flops_count_skipped_layers_as_zero(model, inputs) -> None:
    team_vla.compress(model, "efficientvla", keep=100, skip_layers=(6, 7))
    model.forward_tokens(**single(inputs, 0))
    stats = model.last_stats
    team_vla.compress(model, None)
    flops = trace_flops(model, stats.seq_len_per_layer)
    assert flops.backbone_layers[6] == 0 and flops.backbone_layers[7] == 0 and flops.backbone_layers[5] > 0
    with pytest.raises(ValueError, match="one per layer"):
        trace_flops(model, stats.seq_len_per_layer[:3])
    with pytest.raises(ValueError, match="sample must be in"):
        trace_flops(model, stats.seq_len_per_layer, sample=2)
