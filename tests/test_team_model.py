"""TEAM inside the OpenVLA-OFT forward pass, on random-weight models with the real token
geometry (2 views x 16 x 16 patches)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from team_vla import TeamConfig, compress, compressed
from team_vla.compress import Compressor, Role, TeamCompressor
from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT

INSTRUCTIONS = [
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "open the top drawer",
    "put both the alphabet soup and the tomato sauce in the basket",
]


@pytest.fixture(scope="module")
def model() -> OpenVLAOFT:
    cfg = OFTConfig.tiny()
    cfg = cfg.with_(text=replace(cfg.text, num_hidden_layers=4))
    return OpenVLAOFT.random(cfg, seed=0)


def frames(seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.kron(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), np.ones((16, 16, 1), np.uint8)) for _ in range(2)]


def proprio(seed: int) -> np.ndarray:
    return np.random.default_rng(100 + seed).uniform(-0.3, 0.3, 8)


def batch_inputs(model: OpenVLAOFT, n: int = 3) -> dict:
    proc = model.processor([frames(i) for i in range(n)], INSTRUCTIONS[:n])
    prop = torch.from_numpy(np.stack([model.normalize_proprio(proprio(i), "libero_spatial_no_noops") for i in range(n)])).float()
    return dict(
        input_ids=proc["input_ids"],
        pixel_values=proc["pixel_values"],
        proprio=prop,
        attention_mask=proc["attention_mask"],
        instruction_mask=proc["instruction_mask"],
    )


def single(inputs: dict, b: int) -> dict:
    n = int(inputs["attention_mask"][b].sum())
    return {
        "input_ids": inputs["input_ids"][b : b + 1, :n],
        "pixel_values": inputs["pixel_values"][b : b + 1],
        "proprio": inputs["proprio"][b : b + 1],
        "attention_mask": inputs["attention_mask"][b : b + 1, :n],
        "instruction_mask": inputs["instruction_mask"][b : b + 1, :n],
    }


def test_detached_and_keep_all_are_bit_identical_to_the_plain_model(model: OpenVLAOFT) -> None:
    inputs = single(batch_inputs(model, 1), 0)
    compress(model, None)
    plain = model.forward_tokens(**inputs)
    with compressed(model, TeamConfig.keep_all().replace(merge_layer=2)):
        kept = model.forward_tokens(**inputs)
        assert isinstance(model.compressor, TeamCompressor)
    assert type(model.compressor) is Compressor  # context manager restored the identity
    again = model.forward_tokens(**inputs)
    for out in (kept, again):
        assert torch.equal(out.normalized_actions, plain.normalized_actions)
        assert torch.equal(out.final_hidden_states, plain.final_hidden_states)


def test_batch_of_three_equals_three_single_calls_with_team(model: OpenVLAOFT) -> None:
    cfg = TeamConfig.preset("libero_goal", merge_layer=2, merge_budget=60, tau=2, seed=5)
    inputs = batch_inputs(model, 3)
    compress(model, cfg)
    batched = model.forward_tokens(**inputs)
    kept_batch = model.last_stats.visual_after_stage1
    compress(model, cfg)  # fresh generator; singles consume it in batch order
    singles = [model.forward_tokens(**single(inputs, b)) for b in range(3)]
    for b, out in enumerate(singles):
        torch.testing.assert_close(batched.normalized_actions[b], out.normalized_actions[0], rtol=1e-4, atol=1e-5)  # batch vs single: reordered float32 sums (tests/bounds.py: well under 1e-5 rel. for these depths); rtol 10x for the smallest entries
        torch.testing.assert_close(batched.actions_hidden_states[b], out.actions_hidden_states[0], rtol=1e-4, atol=1e-5)
    compress(model, None)
    assert len(kept_batch) == 3


def test_same_seed_same_actions_and_kept_tokens(model: OpenVLAOFT) -> None:
    inputs = batch_inputs(model, 2)
    runs = []
    for _ in range(2):
        compress(model, TeamConfig.preset("libero_spatial", merge_layer=2, tau=2, seed=9))
        out = model.forward_tokens(**inputs)
        runs.append((out.normalized_actions.clone(), model.last_stats.kept_patches))
    compress(model, None)
    assert torch.equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]


@pytest.mark.parametrize("u, kept", [(0.1, 51), (0.25, 128), (0.3, 154), (0.4, 205)])
def test_context_only_counts_in_the_model(model: OpenVLAOFT, u: float, kept: int) -> None:
    inputs = single(batch_inputs(model, 1), 0)
    compress(model, TeamConfig(context_ratio=u, use_anchors=False, merge_budget=None))
    out = model.forward_tokens(**inputs)
    compress(model, None)
    assert sum(model.last_stats.visual_after_stage1[0]) == kept
    assert int(out.layout.count(Role.VISUAL)[0]) == kept
    # layer 0 runs on the pruned sequence: BOS + prompt (ends in 29871) + patches + proprio + 56 + stop
    full_len = int(inputs["attention_mask"].sum()) + 512 + 1 + 56 + 1
    assert inputs["input_ids"][0, -1] == 29871
    assert model.last_stats.seq_len_per_layer[0] == [full_len - 512 + kept]


@pytest.mark.parametrize("m", [50, 80, 110, 130])
def test_exactly_m_visual_tokens_after_merge_layer(model: OpenVLAOFT, m: int) -> None:
    inputs = batch_inputs(model, 2)
    compress(model, TeamConfig(context_ratio=0.4, merge_budget=m, merge_layer=2))
    out = model.forward_tokens(**inputs)
    stats = model.last_stats
    compress(model, None)
    assert stats.visual_after_stage2 == [m, m]
    assert out.layout.count(Role.VISUAL).tolist() == [m, m]
    # sequence shrinks exactly at the merge layer, for each sample
    lens = stats.seq_len_per_layer
    assert lens[0] == lens[1] and lens[2] == lens[3]
    for b in range(2):
        assert lens[1][b] - lens[2][b] == sum(stats.visual_after_stage1[b]) - m
    assert out.actions_hidden_states.shape[1] == 56


def test_readout_is_found_through_the_layout(model: OpenVLAOFT) -> None:
    inputs = single(batch_inputs(model, 1), 0)
    compress(model, TeamConfig.preset("libero_spatial", merge_layer=2))
    out = model.forward_tokens(**inputs)
    compress(model, None)
    readout = out.layout.readout[0]
    roles = out.layout.roles[0][readout]
    assert int(readout.sum()) == 56
    assert int((roles == int(Role.ACTION)).sum()) == 55  # the last prompt token + 55 placeholders
    torch.testing.assert_close(out.final_hidden_states[0][readout], out.actions_hidden_states[0])


def test_predict_action_with_team_and_stats(model: OpenVLAOFT) -> None:
    compress(model, TeamConfig.preset("libero_object", merge_layer=2))
    actions = model.predict_action(frames(0), INSTRUCTIONS[0], proprio(0), unnorm_key="libero_object_no_noops")
    stats = model.last_stats
    compress(model, None)
    assert actions.shape == (8, 7) and np.isfinite(actions).all()
    assert stats.visual_after_stage2 == [130] or sum(stats.visual_after_stage1[0]) <= 130
    assert {"stage1", "vision", "projector", "backbone", "head"} <= set(stats.timings_ms)
    assert len(stats.seq_len_per_layer) == 4


def test_merge_layer_beyond_depth_is_refused(model: OpenVLAOFT) -> None:
    with pytest.raises(ValueError, match=r"merge_layer must be in \[0, 3\]"):
        compress(model, "libero_goal")  # merge_layer 16 on a 4-layer backbone
    assert type(model.compressor) is Compressor
