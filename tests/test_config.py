"""TeamConfig validation and presets."""

from __future__ import annotations

import pytest

from team_vla import TeamConfig


def test_presets_match_team_spec() -> None:
    expected = {
        "libero_spatial": (0.10, 50),
        "libero_object": (0.35, 130),
        "libero_goal": (0.25, 80),
        "libero_10": (0.25, 80),
    }
    assert set(TeamConfig.preset_names()) == set(expected)
    for name, (u, m) in expected.items():
        cfg = TeamConfig.preset(name)
        assert (cfg.context_ratio, cfg.merge_budget, cfg.kernel_size, cfg.tau, cfg.merge_layer) == (u, m, 3, 1, 16)
        assert cfg.anchor_tokens == "instruction" and cfg.anchor_scope == "per_view"


def test_preset_overrides_and_roundtrip() -> None:
    cfg = TeamConfig.preset("libero_goal", tau=2, seed=5)
    assert cfg.tau == 2 and cfg.seed == 5
    assert TeamConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown TeamConfig field"):
        TeamConfig.from_dict({"ratio": 0.2})
    with pytest.raises(ValueError, match="preset must be one of"):
        TeamConfig.preset("libero_90")


def test_keep_all() -> None:
    cfg = TeamConfig.keep_all()
    assert cfg.context_ratio == 1.0 and cfg.merge_budget is None


@pytest.mark.parametrize(
    "field, value, allowed",
    [
        ("context_ratio", -0.1, r"\[0, 1\]"),
        ("context_ratio", 1.01, r"\[0, 1\]"),
        ("context_ratio", "0.5", r"\[0, 1\]"),
        ("merge_budget", 0, ">= 1"),
        ("merge_budget", 2.5, ">= 1"),
        ("kernel_size", 4, "odd integer >= 1"),
        ("kernel_size", 0, "odd integer >= 1"),
        ("tau", -1, ">= 0"),
        ("tau", float("inf"), ">= 0"),
        ("merge_layer", -1, ">= 0"),
        ("anchor_tokens", "all", "'instruction' or 'prompt'"),
        ("anchor_scope", "global", "'per_view' or 'joint'"),
        ("merge_mode", "drop", "'merge' or 'prune'"),
        ("seed", -3, r"\[0, 2\*\*63\)"),
        ("use_anchors", 1, "True or False"),
    ],
)
def test_invalid_fields_name_field_value_and_range(field: str, value: object, allowed: str) -> None:
    with pytest.raises(ValueError, match=field) as info:
        TeamConfig(**{field: value})
    assert repr(value) in str(info.value)
    assert __import__("re").search(allowed, str(info.value))
