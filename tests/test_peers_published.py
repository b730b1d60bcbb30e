"""The peers as their published code runs them (issue 19): each test's right answer is worked
out here from the code's rule, on a constructed input, not by calling our code twice."""

from __future__ import annotations

import pytest
import torch

from team_vla.eval.policy import build_policy, fit_explicitly
from team_vla.methods.efficientvla import EfficientVLAOptions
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
