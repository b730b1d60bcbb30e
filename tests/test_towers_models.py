"""The tower stage on every family (tiny random models): ``towers=None`` and ``r=0`` are
today's forward bit for bit, a batch of 3 equals 3 singles, runs are deterministic, the
output keeps its grid, the recorded lengths are what the FLOPs models count, and errors."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import team_vla
from team_vla import OpenVLA, OpenVLAConfig
from team_vla.models.pi0 import Pi0, Pi0Config

sys.path.insert(0, str(Path(__file__).parent))
from methods_helpers import batch_inputs, single, small_model  # noqa: E402
from test_pi0_model import assert_batch_equals_singles, make_inputs  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")

#: tower settings that change nothing
NO_OP = [None, ("tome", {"r": 0}), pytest.param(("tomesd", {"ratio": 0.0}), marks=pytest.mark.slow)]
#: settings that merge (the tiny towers have 3 blocks, 2 of which run, of 16 x 16 patches)
ACTIVE = [("tome", {"r": 16}), ("tome", {"r": (24, -1.0), "prop_attn": False}), ("tomesd", {"ratio": 0.5})]
#: batch = singles, as tests/test_oft_batch.py (the language side's own tolerance)
TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def oft():
    model = small_model(2)
    return model, batch_inputs(model, 3)


@pytest.fixture(scope="module")
def openvla():
    cfg = OpenVLAConfig.tiny()
    model = OpenVLA.random(cfg.with_(text=replace(cfg.text, num_hidden_layers=2)), seed=0)
    rng = np.random.default_rng(0)
    frames = [[np.kron(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), np.ones((16, 16, 1), np.uint8))] for _ in range(2)]
    return model, model.processor(frames, ["open the top drawer", "put the bowl on the plate"])


@pytest.fixture(scope="module")
def pi0():
    model = Pi0.random(Pi0Config.tiny(), seed=3)
    return model, make_inputs(3, model.config), make_inputs(3, model.config, libero=True)


def _oft_run(model, inputs):
    return model.forward_tokens(**inputs)


def _openvla_run(model, p):
    return model.forward_tokens(p["input_ids"], p["pixel_values"], p["attention_mask"], p["instruction_mask"])


@pytest.mark.parametrize("towers", NO_OP, ids=["none", "tome_r0", "tomesd_0"])
def test_no_op_towers_are_todays_forward_bit_for_bit(oft, openvla, pi0, towers) -> None:
    for model, inputs, run, fields in (
        (oft[0], oft[1], _oft_run, ("normalized_actions", "vision_features", "final_hidden_states")),
        (openvla[0], openvla[1], _openvla_run, ("generated_ids", "step_logits", "vision_features")),
    ):
        team_vla.compress(model, None, towers=None)
        want = run(model, inputs)
        team_vla.compress(model, None, towers=towers)
        got = run(model, inputs)
        team_vla.compress(model, None, towers=None)
        for f in fields:
            assert torch.equal(getattr(want, f), getattr(got, f)), (type(model).__name__, f)
    model, inputs, _ = pi0  # varied camera masks: SigLIP runs on the valid views only
    team_vla.compress(model, None, towers=None)
    want = model.sample_actions(**inputs)
    team_vla.compress(model, None, towers=towers)
    got = model.sample_actions(**inputs)
    team_vla.compress(model, None, towers=None)
    assert torch.equal(want, got)


@pytest.mark.parametrize("towers", ACTIVE, ids=["tome16", "tome_decreasing", "tomesd"])
def test_oft_batch_of_three_equals_three_singles_and_is_deterministic(oft, towers) -> None:
    model, inputs = oft
    team_vla.compress(model, "team", merge_layer=1, towers=towers)
    batched = _oft_run(model, inputs)
    again = _oft_run(model, inputs)
    lengths = model.tower_method.stats.as_dict()
    for b in range(3):
        one = _oft_run(model, single(inputs, b))
        torch.testing.assert_close(one.vision_features[0], batched.vision_features[b], **TOL)
        torch.testing.assert_close(one.normalized_actions[0], batched.normalized_actions[b], **TOL)
    team_vla.compress(model, None, towers=None)
    assert torch.equal(batched.normalized_actions, again.normalized_actions)
    assert batched.vision_features.shape == (3, 512, model.vision_backbone.embed_dim)  # the grid is kept
    # what ran is what the FLOPs models count (one image's lengths are every image's)
    team_vla.compress_towers(model, towers)
    planned = model.tower_lengths()
    team_vla.compress_towers(model, None)
    for name, per_block in planned.items():
        assert [a for a, _ in per_block] == lengths[name]["attn"] and [m for _, m in per_block] == lengths[name]["mlp"]
    assert lengths["featurizer"]["attn"][0] in (261, 261 - 128)  # 5 prefix tokens (ToMeSD: 128 fewer in attention)
    assert min(lengths["fused_featurizer"]["attn"] + lengths["fused_featurizer"]["mlp"]) < 256  # it merged


def test_oft_merged_groups_carry_one_feature(oft) -> None:
    """The fused features hold, per tower, one value per merged group (the source map)."""
    model, inputs = oft
    team_vla.compress(model, None, towers=("tome", {"r": 16}))
    out = _oft_run(model, single(inputs, 0))
    groups = model.tower_method.groups
    team_vla.compress(model, None, towers=None)
    d0 = model.vision_backbone.featurizer.embed_dim
    for name, part in (("featurizer", out.vision_features[0, :256, :d0]), ("fused_featurizer", out.vision_features[0, :256, d0:])):
        prefix = 5 if name == "featurizer" else 0
        source = groups[name][0, prefix:]  # the first image (view 0) is row 0 of the tower's batch
        assert len(set(source.tolist())) == 256 - 2 * 16 + 0  # two blocks of r = 16 merged
        for g in source.unique()[:20]:
            members = part[source == g]
            assert torch.equal(members, members[:1].expand_as(members))


@pytest.mark.parametrize("towers", [ACTIVE[0], pytest.param(ACTIVE[2], marks=pytest.mark.slow)], ids=["tome16", "tomesd"])
def test_pi0_batch_of_three_equals_three_singles(pi0, towers) -> None:
    """As tests/test_pi0_compress.py checks TEAM: the same kept tokens, K/V and velocities per
    sample (``assert_batch_equals_singles``), with the towers merging."""
    model, _, inputs = pi0
    team_vla.compress(model, "libero_spatial", towers=towers)
    batched = model.sample_actions(**inputs)
    kept = model.last_stats.kept_patches
    again = model.sample_actions(**inputs)
    stats = model.tower_method.stats.as_dict()["siglip"]
    planned = model.tower_lengths()["siglip"]
    singles = []
    for b in range(3):
        model.sample_actions(**{k: v[b : b + 1] for k, v in inputs.items()})
        singles += model.last_stats.kept_patches
    assert singles == kept
    assert_batch_equals_singles(model, inputs)
    team_vla.compress(model, None, towers=None)
    assert torch.equal(batched, again)
    assert not torch.allclose(batched, model.sample_actions(**inputs))  # the towers changed something
    assert stats == {"attn": [a for a, _ in planned], "mlp": [m for _, m in planned]}


def test_compressed_restores_both_stages(oft) -> None:
    model, _ = oft
    team_vla.compress_towers(model, ("tome", {"r": 4}))
    before = model.tower_method
    with team_vla.compressed(model, "uniform", keep=100, towers="tomesd"):
        assert model.tower_method.name == "tomesd"
    assert model.tower_method is before
    team_vla.compress(model, "uniform", keep=100)  # towers left out: the tower stage stays
    assert model.tower_method is before
    team_vla.compress(model, None, towers=None)
    assert model.tower_method is None


@pytest.mark.parametrize(
    "towers, match",
    [("nope", "unknown tower method 'nope'; registered: tome, tomesd"),
     (("tome", {"k": 1}), r"unknown option\(s\) \['k'\] for tower method 'tome'"),
     (("tome", {"r": -2}), "r must be an integer >= 0"),
     (3, "towers must be None, a tower method name")],
)
def test_bad_towers_name_the_problem(oft, towers, match: str) -> None:
    model, _ = oft
    team_vla.compress(model, None, towers=None)
    with pytest.raises(ValueError, match=match):
        team_vla.compress(model, "team", merge_layer=1, towers=towers)
    assert model.tower_method is None


def test_a_model_without_towers_refuses_a_tower_method() -> None:
    class NoTowers:
        num_backbone_layers = 2
        compressor = None

    with pytest.raises(ValueError, match="NoTowers does not support tower methods"):
        team_vla.compress(NoTowers(), None, towers="tome")
    team_vla.compress(NoTowers(), None, towers=None)  # towers=None asks nothing of it


def test_smolvla_no_op_towers_bit_for_bit_and_batch_equals_singles() -> None:
    """SmolVLA's SigLIP (pixel shuffle after it sees the full grid again)."""
    from team_vla.models.smolvla import SmolVLA, SmolVLAConfig
    from test_smolvla_model import make_inputs as smol_inputs

    model = SmolVLA.random(SmolVLAConfig.tiny(), seed=3)
    x = smol_inputs(model, 3)
    want = model.sample_actions(**x, num_steps=2)
    for towers in (None, ("tome", {"r": 0}), ("tomesd", {"ratio": 0.0})):
        team_vla.compress(model, None, towers=towers)
        assert torch.equal(model.sample_actions(**x, num_steps=2), want)
    team_vla.compress(model, None, towers=("tome", {"r": 8}))
    batched = model.sample_actions(**x, num_steps=2)
    stats = model.tower_method.stats.as_dict()["siglip"]
    planned = model.tower_lengths()["siglip"]
    for b in range(3):
        one = model.sample_actions(**{k: v[b : b + 1] for k, v in x.items()}, num_steps=2)
        torch.testing.assert_close(one[0], batched[b], rtol=1e-5, atol=1e-5)
    team_vla.compress(model, None, towers=None)
    assert stats == {"attn": [a for a, _ in planned], "mlp": [m for _, m in planned]}
    assert stats["mlp"][-1] < stats["attn"][0]
    assert not torch.equal(batched, want)
