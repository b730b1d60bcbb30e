"""Each method's defining behaviour on a constructed input whose answer is known."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from team_vla.compress.base import Compressor, SequenceState
from team_vla.compress.layout import Role
from team_vla.methods.common import evenly_spaced
from team_vla.methods.efficientvla import (
    EfficientVLACompressor,
    EfficientVLAOptions,
    layer_importance,
    layers_to_remove,
    select_tokens,
)
from team_vla.methods.fastv import FastVCompressor, FastVOptions
from team_vla.methods.sparsevlm import (
    SparseVLMCompressor,
    SparseVLMOptions,
    dpc_knn_merge,
    rank_keep_count,
    recycle_counts,
    select_raters,
)
from team_vla.methods.tome import ToMeOptions, bipartite_merge, unrotate_keys
from team_vla.models.prismatic.backbone import LlamaAttention, apply_rope, key_padding_masks, rope_cos_sin
from team_vla.models.prismatic.config import LlamaTextConfig

from methods_helpers import hand_state, kept_visual_ids, segments


# ----------------------------------------------------------------------------- uniform
@pytest.mark.parametrize("total, n", [(512, 196), (512, 1), (512, 2), (512, 511), (10, 4), (7, 3)])
def test_uniform_indices_are_round_linspace(total: int, n: int) -> None:
    got = evenly_spaced(total, n).tolist()
    expected = [math.floor(i * (total - 1) / (n - 1) + 0.5) if n > 1 else 0 for i in range(n)]
    assert got == expected and len(set(got)) == n


def test_uniform_keeps_exactly_the_evenly_spaced_patches() -> None:
    from team_vla.methods.uniform import UniformCompressor, UniformOptions

    state = hand_state([segments(2, 4, 3, 4, 5)], grid=4)
    out = UniformCompressor(UniformOptions(keep=7)).before_backbone(state)
    flat = [v * 16 + p for v, p in kept_visual_ids(out)]
    assert flat == evenly_spaced(32, 7).tolist() == [0, 5, 10, 16, 21, 26, 31]
    # non-visual tokens all kept, in order, with their original positions
    non_vis = ~out.layout.visual[0]
    assert out.layout.roles[0][non_vis].tolist() == state.layout.roles[0][~state.layout.visual[0]].tolist()
    assert out.position_ids[0].tolist() == sorted(out.position_ids[0].tolist())


def test_random_keeps_keep_tokens_with_seeded_draws() -> None:
    from team_vla.methods.random import RandomCompressor, RandomOptions

    state = hand_state([segments(2, 4, 3, 4, 5)] * 2, grid=4)
    a = RandomCompressor(RandomOptions(keep=9, seed=3)).before_backbone(state)
    b = RandomCompressor(RandomOptions(keep=9, seed=3)).before_backbone(state)
    c = RandomCompressor(RandomOptions(keep=9, seed=4)).before_backbone(state)
    assert a.layout.count(Role.VISUAL).tolist() == [9, 9]
    assert kept_visual_ids(a, 0) == kept_visual_ids(b, 0) and kept_visual_ids(a, 1) == kept_visual_ids(b, 1)
    assert kept_visual_ids(a, 0) != kept_visual_ids(a, 1)  # each sample its own draw
    assert kept_visual_ids(a, 0) != kept_visual_ids(c, 0)


# ----------------------------------------------------------------------------- FastV
def _attention_favouring(state: SequenceState, favoured: dict[int, float], rows: torch.Tensor, heads: int = 2) -> torch.Tensor:
    """(1, H, S, S) probabilities: ``rows`` queries put the given weight on given keys."""
    s = state.layout.seq_len
    probs = torch.full((1, heads, s, s), 1.0 / s)
    for key, w in favoured.items():
        probs[0, :, rows, key] = w
    return probs / probs.sum(-1, keepdim=True)


def test_fastv_drops_exactly_the_least_attended_of_the_scoring_layer() -> None:
    state = hand_state([segments(2, 3, 2, 3, 4)], grid=3)  # visual at positions 1..18
    opts = FastVOptions(keep=4, score_layer=1, query="last", per_view=False)
    comp = FastVCompressor(opts)
    comp.begin(state)
    assert comp.attention_layers == frozenset({1})
    last = state.layout.mask(Role.STOP)[0]
    favoured = {3: 0.9, 17: 0.8, 10: 0.7, 5: 0.6, 2: 0.5}  # sequence positions of visual tokens
    comp.after_attention(1, _attention_favouring(state, favoured, last), state)
    assert comp.before_layer(1, state) is state  # the cut comes right after the scoring layer
    out = comp.before_layer(2, state)
    kept_pos = out.position_ids[0][out.layout.visual[0]].tolist()
    assert kept_pos == [3, 5, 10, 17]  # top 4, in sequence order, with their original position ids
    assert int(out.layout.count(Role.BOS, Role.PROPRIO, Role.TEMPLATE, Role.INSTRUCTION, Role.ACTION, Role.STOP)[0]) == (
        state.layout.seq_len - 18
    )


def test_fastv_per_view_budget_and_query_rows() -> None:
    state = hand_state([segments(2, 3, 2, 3, 4)], grid=3)
    comp = FastVCompressor(FastVOptions(keep=4, score_layer=0, query="prefill", per_view=True))
    comp.begin(state)
    prefill = state.layout.mask(Role.BOS, Role.VISUAL, Role.PROPRIO, Role.TEMPLATE, Role.INSTRUCTION)[0]
    favoured = {1: 0.9, 2: 0.8, 3: 0.7, 4: 0.6, 12: 0.1}  # four in view 0, one in view 1
    comp.after_attention(0, _attention_favouring(state, favoured, prefill), state)
    out = comp.before_layer(1, state)
    ids = kept_visual_ids(out)
    assert [v for v, _ in ids] == [0, 0, 1, 1]  # two per view, whatever the joint ranking says
    assert (1, 2) in ids and (0, 0) in ids and (0, 1) in ids


def test_fastv_in_the_model_keeps_the_top_of_the_real_scoring_attention(small) -> None:
    model, inputs = small
    seen: dict[int, torch.Tensor] = {}

    class Spy(FastVCompressor):
        def after_attention(self, layer, probs, state):
            seen[layer] = probs.clone()
            super().after_attention(layer, probs, state)

    import team_vla

    team_vla.compress(model, Spy(FastVOptions(keep=40, score_layer=2, query="last", per_view=False)))
    out = model.forward_tokens(**inputs)
    team_vla.compress(model, None)
    assert set(seen) == {2}  # probabilities only where asked
    probs = seen[2][0].float().mean(0)  # (S, S)
    layout = out.layout
    stop = int(inputs["attention_mask"][0].sum()) + 512 + 1 + 56  # the stop token of the layer-0 sequence
    vis = torch.arange(1, 513)
    expected = sorted(vis[torch.argsort(probs[stop, 1:513], descending=True, stable=True)[:40]].tolist())
    assert layout.visual[0].sum() == 40
    kept = sorted((layout.views[0][layout.visual[0]] * 256 + layout.patches[0][layout.visual[0]] + 1).tolist())
    assert kept == expected


# ----------------------------------------------------------------------------- SparseVLM
def test_sparsevlm_raters_are_the_text_tokens_aligned_with_the_image() -> None:
    torch.manual_seed(0)
    d = 16
    visual = torch.zeros(1, 10, d)
    visual[0, :, 0] = 5.0  # every patch points along e0
    text = torch.zeros(1, 6, d)
    text[0, [1, 4], 0] = 2.0  # two text tokens aligned with the image
    text[0, [0, 2, 3, 5], 1] = 2.0  # four orthogonal
    raters = select_raters(visual, text, torch.ones(1, 6, dtype=torch.bool))
    assert raters[0].nonzero().flatten().tolist() == [1, 4]


def test_sparsevlm_rank_schedule_counts() -> None:
    base = torch.rand(2, 12, generator=torch.Generator().manual_seed(1))
    p = torch.cat([base, base, base[:1] * 2], dim=0)  # rank 2
    assert rank_keep_count(p, scale=3.0, bias=1.0) == int(2 * 3.0 + 1.0)
    assert rank_keep_count(p, scale=100.0, bias=0.0) == 11  # capped at Nv - 1
    square = torch.eye(4)
    assert rank_keep_count(square, 1.0, 0.0) == 4  # full rank: keep all
    assert recycle_counts(10) == (4, 1) and recycle_counts(245) == (74, 8) and recycle_counts(0) == (0, 0)


def test_sparsevlm_dpc_merges_identical_top_tokens_into_one() -> None:
    v = torch.randn(8)
    merged, centres = dpc_knn_merge(torch.stack([v, v, v, v]), clusters=1)
    assert merged.shape == (1, 8) and torch.allclose(merged[0], v)
    # two well separated groups -> two centres, each mean its group
    a, b = torch.zeros(4), torch.full((4,), 10.0)
    x = torch.stack([a, a + 0.1, b, b + 0.1, b - 0.1])
    merged, centres = dpc_knn_merge(x, clusters=2)
    means = sorted(merged[:, 0].tolist())
    assert means == pytest.approx([0.05, 10.0], abs=1e-5)


def test_sparsevlm_recycles_deleted_tokens_after_the_kept_visual_tokens() -> None:
    state = hand_state([segments(1, 4, 2, 3, 4)], grid=4, dim=6)  # 16 visual at positions 1..16
    comp = SparseVLMCompressor(SparseVLMOptions(layers=(0,), fractions=(6 / 16,)))
    comp.begin(state)
    comp.before_backbone(state)
    vec = torch.randn(6)
    hidden = state.hidden.clone()
    scores = torch.arange(16, 0, -1, dtype=torch.float32)[None]  # visual slot 0 best ... 15 worst
    # the deleted are slots 6..15 (10 tokens); their top 4 by score (6..9) are identical
    hidden[0, 7:11] = vec
    st = SequenceState(hidden, state.position_ids, state.layout)
    out = comp._prune(st, scores, [6])
    vis = out.layout.visual[0].nonzero().flatten().tolist()
    assert len(vis) == 7 and vis == list(range(1, 8))  # 6 kept + 1 recycled, contiguous
    assert torch.allclose(out.hidden[0, 7], vec)  # the recycled token is that vector
    assert out.layout.patches[0, 1:7].tolist() == [0, 1, 2, 3, 4, 5] and int(out.layout.patches[0, 7]) == -1
    assert int(out.layout.roles[0, 8]) == int(Role.PROPRIO)  # then the rest of the sequence
    assert out.position_ids[0].tolist() == list(range(out.layout.seq_len))  # re-indexed (the code's arange)


def test_sparsevlm_fixed_counts_scale_with_keep() -> None:
    assert SparseVLMOptions().counts(512) == [267, 178, 98]  # v1.5's 300 : 200 : 110 of 576
    assert SparseVLMOptions(version="2.0", keep=118).counts(576) == [300, 200, 118]


# ----------------------------------------------------------------------------- EfficientVLA
def test_efficientvla_diversity_removes_the_near_duplicate_of_a_kept_token() -> None:
    g = torch.Generator().manual_seed(0)
    d = 16
    base = torch.randn(d, generator=g)
    feats = torch.stack([base + 0.3 * torch.randn(d, generator=g) for _ in range(8)])
    feats[1] = feats[0]
    feats[2] = feats[0] * 2.0  # copies of token 0
    feats[3:7] = feats[0] + 0.5 * torch.randn(4, d, generator=g)  # close to token 0
    ortho = torch.randn(d, generator=g)
    ortho -= (ortho @ feats[0]) / (feats[0] @ feats[0]) * feats[0]
    feats[7] = ortho  # orthogonal to token 0
    relevance = torch.arange(8, 0, -1, dtype=torch.float32)[None]
    for mode in ("greedy", "one_shot"):
        kept = select_tokens(relevance, feats[None], torch.ones(1, 8, dtype=torch.bool), keep=2, key_tokens=1, alpha=0.0,
                             diversity=mode)
        assert kept[0].nonzero().flatten().tolist() == [0, 7], mode
    # alpha = 1: all by relevance
    kept = select_tokens(relevance, feats[None], torch.ones(1, 8, dtype=torch.bool), keep=3, key_tokens=1, alpha=1.0)
    assert kept[0].nonzero().flatten().tolist() == [0, 1, 2]


def test_efficientvla_layer_importance_removes_identity_layers_first() -> None:
    torch.manual_seed(0)
    x = torch.randn(5, 10, 8)
    layers = [lambda t: t + torch.randn_like(t), lambda t: t, lambda t: -t + 0.1, lambda t: t]
    importance = []
    for f in layers:
        out = f(x)
        importance.append(layer_importance(x, out))
        x = out
    assert importance[1] == pytest.approx(0.0, abs=1e-6) and importance[3] == pytest.approx(0.0, abs=1e-6)
    assert layers_to_remove(importance, 2) == (1, 3)
    assert layers_to_remove(importance, 0) == ()


def test_efficientvla_skipped_layer_is_the_identity(small) -> None:
    import team_vla

    model, inputs = small
    team_vla.compress(model, "efficientvla", keep=10**6, skip_layers=(1, 5))
    skipped = model.forward_tokens(**inputs)
    lens = model.last_stats.seq_len_per_layer
    team_vla.compress(model, None)
    assert lens[1] == [0] and lens[5] == [0] and lens[0][0] > 0
    layers = model.language_model.model.layers
    saved = {i: (layers[i].self_attn.o_proj.weight.clone(), layers[i].mlp.down_proj.weight.clone()) for i in (1, 5)}
    try:
        for i in (1, 5):  # a layer whose two residual branches output zero is the identity
            layers[i].self_attn.o_proj.weight.zero_()
            layers[i].mlp.down_proj.weight.zero_()
        zeroed = model.forward_tokens(**inputs)
    finally:
        for i, (o, dn) in saved.items():
            layers[i].self_attn.o_proj.weight.copy_(o)
            layers[i].mlp.down_proj.weight.copy_(dn)
    assert torch.equal(skipped.normalized_actions, zeroed.normalized_actions)


# ----------------------------------------------------------------------------- ToMe
def test_tome_merges_the_identical_pair_with_sizes() -> None:
    x, y, z = torch.tensor([1.0, 0, 0]), torch.tensor([0, 1.0, 0]), torch.tensor([0, 0, 1.0])
    tokens = torch.stack([y, x, x, z])[None]  # A = {y, x}, B = {x, z}: the x pair is the best match
    merged, sizes, kept = bipartite_merge(tokens, tokens, torch.ones(1, 4), r=1)
    assert kept[0].tolist() == [True, True, False, True]
    assert torch.equal(merged[0, 1], x) and sizes[0].tolist() == [1, 2, 1, 1]
    # size-weighted: a token of size 3 merging into a token of size 1 -> (3x + y) / 4
    pair = torch.stack([x, y])[None]
    merged, sizes, kept = bipartite_merge(pair, torch.ones(1, 2, 3), torch.tensor([[3.0, 1.0]]), r=1)
    assert torch.allclose(merged[0, 1], (3 * x + y) / 4) and sizes[0, 1] == 4 and kept[0].tolist() == [False, True]
    # r is capped at half the tokens
    _, _, kept = bipartite_merge(torch.randn(1, 5, 3), torch.randn(1, 5, 3), torch.ones(1, 5), r=10)
    assert int(kept.sum()) == 3


def test_proportional_attention_equals_duplicated_keys() -> None:
    cfg = LlamaTextConfig.from_dict({"hidden_size": 16, "intermediate_size": 32, "num_hidden_layers": 1,
                                     "num_attention_heads": 2, "vocab_size": 10})
    torch.manual_seed(0)
    attn = LlamaAttention(cfg).double()
    u, w = torch.randn(16, dtype=torch.float64), torch.randn(16, dtype=torch.float64)
    three = torch.stack([u, u, w])[None]
    two = torch.stack([u, w])[None]
    pos3, pos2 = torch.tensor([[0, 0, 1]]), torch.tensor([[0, 1]])
    cos3, sin3 = rope_cos_sin(pos3, cfg.head_dim, cfg.rope_theta, torch.float64)
    cos2, sin2 = rope_cos_sin(pos2, cfg.head_dim, cfg.rope_theta, torch.float64)
    out3, _ = attn(three, cos3, sin3, (None, None))
    bias = torch.log(torch.tensor([[2.0, 1.0]], dtype=torch.float64))
    out2, _ = attn(two, cos2, sin2, key_padding_masks(torch.ones(1, 2, dtype=torch.bool), torch.float64, bias))
    # float64 (unit roundoff 1.1e-16): the bias identity holds to a few hundred ulps
    torch.testing.assert_close(out2[0, 0], out3[0, 0], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out2[0, 1], out3[0, 2], rtol=1e-10, atol=1e-12)
    # the explicit-probability path agrees (FastV-style layers)
    out2p, probs = attn(two, cos2, sin2, key_padding_masks(torch.ones(1, 2, dtype=torch.bool), torch.float64, bias), True)
    torch.testing.assert_close(out2p, out2, rtol=1e-5, atol=1e-6)  # its softmax runs in float32


def test_tome_metric_is_the_pre_rope_key() -> None:
    k = torch.randn(2, 3, 7, 8)
    pos = torch.randint(0, 600, (2, 7))
    cos, sin = rope_cos_sin(pos, 8, 10000.0, torch.float32)
    # both ways rotate by the same float32 angles: the round trip is exact but for cos^2 + sin^2 = 1 to a few ulps
    torch.testing.assert_close(unrotate_keys(apply_rope(k, cos, sin), pos, 10000.0), k, rtol=1e-4, atol=1e-4)


def test_tome_in_the_model_removes_r_per_layer(small) -> None:
    import team_vla

    model, inputs = small
    team_vla.compress(model, "tome", r=20)
    out = model.forward_tokens(**inputs)
    lens = [row[0] for row in model.last_stats.seq_len_per_layer]
    mlps = [row[0] for row in model.last_stats.mlp_len_per_layer]
    team_vla.compress(model, None)
    assert [a - b for a, b in zip(lens, lens[1:])] == [20] * 7
    # the merge sits between each layer's attention and its MLP (the code's place), the last layer's too
    assert [a - b for a, b in zip(lens, mlps)] == [20] * 8 and mlps[:-1] == lens[1:]
    assert int(out.layout.visual[0].sum()) == 512 - 20 * 8 and out.actions_hidden_states.shape[1] == 56
    assert np.isfinite(out.normalized_actions.numpy()).all()
