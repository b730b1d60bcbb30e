"""The peers as their published code runs them (issue 19): each test's right answer is worked
out here from the code's rule, on a constructed input, not by calling our code twice."""

from __future__ import annotations

import pytest

from team_vla.eval.policy import build_policy, fit_explicitly
from team_vla.methods.efficientvla import EfficientVLAOptions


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
