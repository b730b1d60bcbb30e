"""The peers as their published code runs them (issue 19): each test's right answer is worked
out here from the code's rule, on a constructed input, not by calling our code twice."""

from __future__ import annotations

import math

import pytest
import torch

from team_vla.compress.base import SequenceState
from team_vla.compress.layout import Role
from team_vla.eval.policy import build_policy, fit_explicitly
from team_vla.methods.efficientvla import EfficientVLAOptions
from team_vla.methods.sparsevlm import SparseVLMCompressor, SparseVLMOptions
from team_vla.methods.tome import ToMeCompressor, ToMeOptions

from methods_helpers import hand_state, segments


# ------------------------------------------------------------------ EfficientVLA: no silent drop
def test_efficientvla_out_of_range_skip_layers_is_an_error_naming_option_and_depth() -> None:
    # the tiny model has 2 layers: skip_layers=32 used to be dropped by the fit, running no skipping
    with pytest.raises(ValueError, match=r"skip_layers must be in \[0, 1\] for a backbone of 2 layers, got \[32\]"):
        build_policy(suite="libero_goal", random_model="tiny", method="efficientvla", options={"skip_layers": (32,)})
    with pytest.raises(ValueError, match=r"skip_layers must be in \[0, 3\] for a backbone of 4 layers"):
        EfficientVLAOptions(skip_layers=(1, 20)).fit_to_depth(4)


def test_a_given_option_that_does_not_fit_is_an_error_a_default_is_moved_and_reported() -> None:
    with pytest.raises(ValueError, match=r"option score_layer=2 does not fit a backbone of 2 layers \(layers 0..1\)"):
        build_policy(suite="libero_goal", random_model="tiny", method="efficientvla", options={"score_layer": 2})
    # the default score_layer 2 cannot cut on 3 layers (it needs a layer after it) -> round(2 * 3 / 32) = 0;
    # an in-range skip layer stays
    fitted, changes = fit_explicitly(EfficientVLAOptions(skip_layers=(1,)), 3, given={"skip_layers"})
    assert fitted == EfficientVLAOptions(score_layer=0, skip_layers=(1,))
    assert changes == {"score_layer": (2, 0)}
    assert fit_explicitly(EfficientVLAOptions(), 32) == (EfficientVLAOptions(), {})
    with pytest.raises(ValueError, match="which skip_layers"):
        EfficientVLAOptions(skip_layers=(0,)).fit_to_depth(3)  # score layer would land on a removed layer


# ------------------------------------------------------------------ ToMe: the code's token order
def _tome_code_order(metric: torch.Tensor, r: int) -> list[int]:
    """ToMe's rule (tome/merge.py L50-62, L80), written out: A = even, B = odd indices; each a
    takes its best cosine to B; A sorted by it descending; the first r merge; the output is
    [unmerged A in that order, then every B]."""
    m = [v / v.norm() for v in metric]
    a_idx, b_idx = list(range(0, len(m), 2)), list(range(1, len(m), 2))
    best = {a: max(float(m[a] @ m[b]) for b in b_idx) for a in a_idx}
    ranked = sorted(a_idx, key=lambda a: -best[a])
    return ranked[r:] + b_idx


@pytest.mark.parametrize("order", ["position", "tome"])
def test_tome_order_option_gives_the_codes_unmerged_then_destination_order(order: str) -> None:
    state = hand_state([segments(1, 3, 2, 3, 4)], grid=3, dim=6, seed=1)
    vis = state.layout.visual[0]
    metric = torch.randn(1, state.hidden.shape[1], 5, generator=torch.Generator().manual_seed(7))
    c = ToMeCompressor(ToMeOptions(r=2, order=order))
    c.check_model(2)
    c.begin(state)
    c._metric = metric
    out = c.before_mlp(0, state)
    expected = _tome_code_order(metric[0, vis], 2)
    if order == "position":
        expected = sorted(expected)
    kept_patches = out.layout.patches[0][out.layout.visual[0]].tolist()
    assert kept_patches == expected and len(expected) == 9 - 2
    # every token keeps its own position id (patch p sits at position 1 + p here), non-visual untouched
    assert out.position_ids[0][out.layout.visual[0]].tolist() == [1 + p for p in expected]
    assert out.layout.roles[0][~out.layout.visual[0]].tolist() == state.layout.roles[0][~vis].tolist()
    if order == "tome":
        assert expected != sorted(expected)  # the constructed case does tell the two orders apart


# ------------------------------------------------------------------ SparseVLM v1.5 and v2.0
def _gravity(pos: list[int], head_dim: int, theta: float = 10000.0) -> torch.Tensor:
    """v2.0's RoPE gravity (modelling_sparse_llama.py L243-250) worked out: rotating an all-ones
    q and k and taking q.k / sqrt(hd) gives 2 / sqrt(hd) * sum_i cos(theta_i (p_q - p_k))."""
    freqs = [theta ** (-2 * i / head_dim) for i in range(head_dim // 2)]
    return torch.tensor([[2 / math.sqrt(head_dim) * sum(math.cos((a - b) * f) for f in freqs) for b in pos] for a in pos])


def _sparsevlm_case() -> tuple[SequenceState, torch.Tensor, torch.Tensor]:
    """16 visual tokens (positions 1..16), raters = instruction slots 20 and 22, 16 heads: heads
    0-13 spread their attention, heads 14-15 put a lot on patches 13 and 15 only, with less
    total rater-to-visual mass than any other head."""
    state = hand_state([segments(1, 4, 2, 3, 4)], grid=4, dim=128, seed=2)  # hd = 128 / 16 = 8
    s = state.layout.seq_len
    g = torch.Generator().manual_seed(3)
    probs = 1.0 + 0.5 * torch.rand(1, 16, s, s, generator=g)
    probs[0, 14:] = 0.0
    probs[0, 14:, :, [14, 16]] = 6.0  # patch p sits at slot 1 + p
    raters = torch.zeros(1, s, dtype=torch.bool)
    raters[0, [20, 22]] = True
    return state, probs, raters


def _run_sparsevlm(version: str, state: SequenceState, probs: torch.Tensor, raters: torch.Tensor) -> SequenceState:
    c = SparseVLMCompressor(SparseVLMOptions(version=version, layers=(0,), fractions=(6 / 16,)))
    c.check_model(2)
    c.begin(state)
    c.before_backbone(state)
    c._raters = raters  # the hand-made raters (select_raters has its own test)
    c.after_attention(0, probs, state)
    return c.before_layer(1, state)


def test_sparsevlm_v15_keeps_the_all_head_top_recycles_and_reindexes() -> None:
    state, probs, raters = _sparsevlm_case()
    # score.py L27-32 (v1.5): mean over every head, rater rows, visual columns, mean over raters
    scores = probs[0].mean(dim=0)[[20, 22]][:, 1:17].mean(dim=0)
    top = sorted(torch.argsort(scores, descending=True)[:6].tolist())  # L41: min(6, 16 - 1) = 6
    out = _run_sparsevlm("1.5", state, probs, raters)
    vis = out.layout.visual[0]
    # the kept patches, then one recycled token (10 deleted -> int(0.3 * 10) + 1 = 4 -> int(4 / 10) + 1 = 1)
    assert out.layout.patches[0][vis].tolist() == top + [-1]
    assert out.layout.seq_len == 28 - 10 + 1
    assert out.position_ids[0].tolist() == list(range(out.layout.seq_len))  # L302: truncated arange


def test_sparsevlm_v20_corrects_rope_selects_14_heads_keeps_positions_no_recycling() -> None:
    state, probs, raters = _sparsevlm_case()
    corrected = probs[0] / _gravity(list(range(28)), 8)[None]  # L251
    mass = corrected[:, [20, 22]][:, :, 1:17].sum(dim=(1, 2))  # score.py L50-52
    heads = sorted(torch.argsort(mass, descending=True)[:14].tolist())  # L53: topk(14)
    assert heads == list(range(14))  # the constructed case: the two concentrated heads drop out
    scores = corrected[heads].mean(dim=0)[[20, 22]][:, 1:17].mean(dim=0)
    top = sorted(torch.argsort(scores, descending=True)[:6].tolist())
    all_heads = corrected.mean(dim=0)[[20, 22]][:, 1:17].mean(dim=0)
    assert top != sorted(torch.argsort(all_heads, descending=True)[:6].tolist())  # head selection matters here
    out = _run_sparsevlm("2.0", state, probs, raters)
    vis = out.layout.visual[0]
    assert out.layout.patches[0][vis].tolist() == top  # no recycled token (L273-274)
    assert out.layout.seq_len == 28 - 10
    keep_slots = [0] + [1 + p for p in top] + list(range(17, 28))
    assert out.position_ids[0].tolist() == keep_slots  # L311-312: original position ids


def test_sparsevlm_versions_default_to_their_codes_counts_and_drop_at_least_one() -> None:
    assert SparseVLMOptions().version == "1.5" and SparseVLMOptions().counts(512) == [267, 178, 98]
    assert SparseVLMOptions(version="2.0").counts(512) == [267, 178, 105]
    v2 = SparseVLMOptions(version="2.0")
    assert (v2.recycle, v2.positions, v2.top_heads, v2.rope_correction) == (False, "original", 14, True)
    v15 = SparseVLMOptions()
    assert (v15.recycle, v15.positions, v15.top_heads, v15.rope_correction) == (True, "reindex", 0, False)
    # a count at or above the current visual tokens still drops one (score.py L41: min(k, Nv - 1))
    state, probs, raters = _sparsevlm_case()
    c = SparseVLMCompressor(SparseVLMOptions(version="2.0", layers=(0, 1), fractions=(1.0, 0.5)))
    c.check_model(3)
    c.begin(state)
    c.before_backbone(state)
    c._raters = raters
    c.after_attention(0, probs, state)
    assert int(c.before_layer(1, state).layout.count(Role.VISUAL)[0]) == 15
