"""The registry: methods by name with options, TEAM's spellings, clear errors, CLI options."""

from __future__ import annotations

import dataclasses

import pytest

import team_vla
import team_vla.methods as methods
from team_vla import TeamConfig
from team_vla.cli import CliError, parse_option_value, parse_options
from team_vla.compress import Compressor, TeamCompressor
from team_vla.compress.api import make_compressor, make_options
from team_vla.eval.policy import fit_to_depth
from team_vla.families import PolicySpec, build_policy
from team_vla.methods import EfficientVLAOptions, FastVOptions, SparseVLMOptions, ToMeOptions

NAMES = ["team", "none", "random", "uniform", "fastv", "sparsevlm", "efficientvla", "tome", "vla_cache", "specprune"]


class FakeModel:
    num_backbone_layers = 32

    def __init__(self) -> None:
        self.compressor = Compressor()


def test_available_lists_every_method_with_its_defaults() -> None:
    table = methods.available()
    assert list(table) == NAMES
    assert table["fastv"]["options"] == {"keep": None, "score_layer": 3, "query": "prefill", "per_view": True}
    assert table["tome"]["options"] == {"r": 13, "prop_attn": True, "rope_theta": 10000.0, "order": "position"}
    assert table["sparsevlm"]["options"]["version"] == "1.5"
    assert table["team"]["options"]["preset"] is None and table["team"]["options"]["merge_budget"] == 80
    assert table["none"]["options"] == {}
    assert all(isinstance(v["summary"], str) and v["summary"] for v in table.values())


def test_compress_by_name_with_options() -> None:
    model = FakeModel()
    team_vla.compress(model, "fastv", keep=196)
    assert type(model.compressor).__name__ == "FastVCompressor" and model.compressor.options == FastVOptions(keep=196)
    team_vla.compress(model, "sparsevlm", layers=[2, 6], fractions=[0.5, 0.25])  # lists become tuples
    assert model.compressor.options.layers == (2, 6)
    team_vla.compress(model, ToMeOptions(r=4))
    assert model.compressor.options.r == 4
    team_vla.compress(model, "none")
    assert type(model.compressor) is Compressor


def test_team_keeps_its_meanings() -> None:
    model = FakeModel()
    team_vla.compress(model, "libero_goal")
    assert isinstance(model.compressor, TeamCompressor) and model.compressor.config == TeamConfig.preset("libero_goal")
    team_vla.compress(model, TeamConfig.preset("libero_10"))
    assert model.compressor.config == TeamConfig.preset("libero_10")
    team_vla.compress(model, "team", preset="libero_goal", tau=2)
    assert model.compressor.config == TeamConfig.preset("libero_goal", tau=2)
    team_vla.compress(model, "team")
    assert model.compressor.config == TeamConfig()
    team_vla.compress(model, "libero_object", merge_layer=8)
    assert model.compressor.config == TeamConfig.preset("libero_object", merge_layer=8)


def test_unknown_name_or_option_lists_the_valid_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown method 'fastvv'.*team, none, random, uniform, fastv, sparsevlm"):
        make_compressor("fastvv")
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['kep'\] for method 'fastv'.*keep, per_view, query, score_layer"):
        make_compressor("fastv", kep=3)
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['budget'\].*merge_budget.*preset"):
        make_compressor("team", budget=3)
    with pytest.raises(ValueError, match="takes no options"):
        make_compressor("none", keep=3)
    with pytest.raises(ValueError, match="preset must be one of"):
        make_compressor("team", preset="libero_91")


@pytest.mark.parametrize(
    "method, options, needle",
    [
        ("random", {"keep": 0}, "keep must be an integer >= 1"),
        ("random", {"seed": -1}, "seed must be an integer"),
        ("uniform", {"keep": 2.5}, "keep must be an integer"),
        ("fastv", {"score_layer": -1}, "score_layer must be an integer >= 0"),
        ("fastv", {"query": "first"}, "query must be one of 'prefill', 'last'"),
        ("fastv", {"per_view": 1}, "per_view must be True or False"),
        ("fastv", {"score_layer": 31}, r"score_layer must be in \[0, 30\]"),  # checked against the model
        ("sparsevlm", {"layers": (6, 2)}, "layers must be strictly increasing"),
        ("sparsevlm", {"fractions": (0.5,)}, "fractions must be a tuple with one value per layer"),
        ("sparsevlm", {"fractions": (0.2, 0.3, 0.1)}, "fractions must be non-increasing"),
        ("sparsevlm", {"schedule": "rank", "keep": 10}, "keep applies to schedule='fixed'"),
        ("sparsevlm", {"positions": "shifted"}, "positions must be one of"),
        ("sparsevlm", {"layers": (2, 31), "fractions": (0.5, 0.2)}, r"layers must be in \[0, 30\]"),
        ("efficientvla", {"alpha": 1.5}, r"alpha must be a number in \[0.0, 1.0\]"),
        ("efficientvla", {"keep": 3, "key_tokens": 4}, r"key_tokens must be <= keep \(3\)"),
        ("efficientvla", {"skip_layers": (2,)}, "score_layer 2 cannot be in skip_layers"),
        ("efficientvla", {"skip_layers": (40,)}, r"skip_layers must be in \[0, 31\]"),
        ("efficientvla", {"diversity": "random"}, "diversity must be one of"),
        ("tome", {"r": -1}, "r must be an integer >= 0"),
        ("tome", {"prop_attn": "yes"}, "prop_attn must be True or False"),
        ("team", {"tau": -1}, "tau must be a finite number >= 0"),
    ],
)
def test_bad_options_name_the_option(method: str, options: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        team_vla.compress(FakeModel(), method, **options)


def test_options_are_frozen_and_round_trip() -> None:
    opts = make_options("sparsevlm", keep=50)
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.keep = 3  # type: ignore[misc]
    assert SparseVLMOptions(**{k: tuple(v) if isinstance(v, list) else v for k, v in opts.to_dict().items()}) == opts


def test_fit_to_depth_moves_only_layers_that_do_not_fit() -> None:
    assert fit_to_depth(FastVOptions(), 32) == FastVOptions()
    assert fit_to_depth(FastVOptions(), 2).score_layer == 0
    assert fit_to_depth(SparseVLMOptions(), 8).layers == (0, 2, 4)
    assert fit_to_depth(SparseVLMOptions(), 2).layers == (0,) and fit_to_depth(SparseVLMOptions(), 2).fractions == (110 / 576,)
    assert fit_to_depth(EfficientVLAOptions(skip_layers=(1,)), 3) == EfficientVLAOptions(score_layer=0, skip_layers=(1,))
    assert fit_to_depth(TeamConfig.preset("libero_goal"), 2).merge_layer == 1


def test_cli_option_values() -> None:
    assert parse_option_value("196") == 196 and parse_option_value("0.5") == 0.5
    assert parse_option_value("true") is True and parse_option_value("None") is None
    assert parse_option_value("2,6,15") == (2, 6, 15) and parse_option_value("[1, 2]") == (1, 2)
    assert parse_option_value("last") == "last" and parse_option_value('"3"') == "3"
    assert parse_options(["keep=196", "query=last"]) == {"keep": 196, "query": "last"}
    for bad, needle in ((["keep"], "expected KEY=VALUE"), (["keep=1", "keep=2"], "given twice"), (["preset=x"], "use --preset")):
        with pytest.raises(CliError, match=needle):
            parse_options(bad)


def test_build_policy_records_the_full_options() -> None:
    policy = build_policy(PolicySpec(suite="libero_goal", random_model="tiny", method="fastv", options={"keep": 100}))
    info = policy.info
    assert info.method == "fastv" and info.preset is None
    assert info.config == dataclasses.asdict(FastVOptions(keep=100, score_layer=0))  # fitted to the 2-layer model
    team = build_policy(PolicySpec(suite="libero_goal", random_model="tiny", method="team", options={"tau": 2}))
    assert team.info.preset == "libero_goal"
    assert team.info.config == dataclasses.asdict(TeamConfig.preset("libero_goal", tau=2, merge_layer=1))
    with pytest.raises(ValueError, match="--preset only applies to --method team"):
        build_policy(PolicySpec(suite="libero_goal", random_model="tiny", method="tome", preset="libero_goal"))
    with pytest.raises(ValueError, match="method must be one of"):
        build_policy(PolicySpec(suite="libero_goal", random_model="tiny", method="fastvv"))
