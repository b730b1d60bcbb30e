"""Parity of team_vla.OpenVLA with the official OpenVLA on the golden vectors (``openvla_golden/``).

Integers (ids, sequences, bins) exactly; every step's logits and hidden states, the prefill
hidden states, the projector and tower outputs at the README's rtol = atol = 1e-4 (random
weights: the ids alone barely react to mistakes); normalised, un-normalised and env actions
exactly in float64. Compression off.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from team_vla import OpenVLA
from team_vla.eval.protocol import gripper_transform

TOL = dict(rtol=1e-4, atol=1e-4)
pytestmark = pytest.mark.usefixtures("one_torch_thread")  # golden README: 1 vs 2 threads differ by <= 4.8e-6


def _golden(golden: Path, case: str) -> dict[str, torch.Tensor]:
    return load_file(str(golden / f"{case}.safetensors"))


def _check_case(model: OpenVLA, g: dict[str, torch.Tensor], golden_cfg: dict) -> None:
    # the eval's own call: the processor's ids (no 29871) and its mask
    out = model.forward_tokens(g["processor_input_ids"], g["pixel_values"], g["processor_attention_mask"])
    assert torch.equal(out.generated_ids, g["generated_ids"])
    assert torch.equal(out.action_token_ids, g["generated_ids"])
    prompt = torch.tensor([list(g["input_ids"][0])])
    assert torch.equal(torch.cat([prompt, out.generated_ids], dim=1), g["sequences"])
    assert np.array_equal(out.bins[0], g["bin_indices"].numpy())
    ids = out.generated_ids[0]
    vocab, bins = model.config.token_vocab_size, model.config.n_action_bins  # the action tokens: the last bins ids
    assert torch.equal(((ids >= vocab - bins) & (ids < vocab)).long(), g["in_action_range"])
    torch.testing.assert_close(out.step_logits[0], g["step_logits"], **TOL)
    torch.testing.assert_close(out.step_hidden_states[0], g["step_last_hidden_states"], **TOL)
    torch.testing.assert_close(out.prefill_final_hidden_states, g["prefill_final_hidden_states"], **TOL)
    torch.testing.assert_close(out.projected_patch_embeddings, g["projected_patch_embeddings"], **TOL)
    if "vision_features" in g:
        torch.testing.assert_close(out.vision_features, g["vision_features"], **TOL)
    else:
        torch.testing.assert_close(out.vision_features[:, ::16], g["vision_features_every16"], **TOL)
    assert out.prefill_lengths == [int(g["multimodal_seq_len"][0])] == [golden_cfg["sequence_layout"]["prefill_len"]]
    torch.testing.assert_close(out.inputs_embeds[0].sum(-1), g["inputs_embeds_row_sums"], rtol=1e-4, atol=5e-4)
    top2 = out.step_logits[0].topk(2, dim=-1).values
    torch.testing.assert_close(top2[:, 0] - top2[:, 1], g["step_top2_margin"], **TOL)
    # actions: same ids -> exact in float64
    np.testing.assert_array_equal(out.normalized_actions[0], g["normalized_actions"].numpy())
    actions = model.unnormalize_actions(out.normalized_actions[0], golden_cfg["unnorm_key"])
    np.testing.assert_allclose(actions, g["actions"].numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(gripper_transform(actions), g["env_action"].numpy(), rtol=0, atol=1e-12)
    assert golden_cfg["checks"]["generated_ids"] == out.generated_ids[0].tolist()


def _with_action_rows_scaled(model: OpenVLA, golden: Path, case: str) -> OpenVLA:
    """The ``*_action`` case: the plain case's weights with lm_head's action rows scaled as
    the golden config says (in place; the towers and the Llama are the same)."""
    scale = json.loads((golden / f"config_{case}.json").read_text())["lm_head_action_rows_scale"]
    lo, hi = scale["rows"]
    model.language_model.lm_head.weight[lo:hi] *= scale["factor"]
    return model


@pytest.fixture(scope="module")
def small_model(openvla_case) -> OpenVLA:
    return OpenVLA.from_pretrained(openvla_case("small"), dtype=torch.float32)


def test_openvla_parity_small_cases(openvla_case, openvla_golden_dir: Path) -> None:
    """``small`` (text-token ids, clipped bins) then ``small_action`` (action-token ids)."""
    model = OpenVLA.from_pretrained(openvla_case("small"), dtype=torch.float32)
    for case in ("small", "small_action"):
        if case == "small_action":
            model = _with_action_rows_scaled(model, openvla_golden_dir, case)
        cfg = json.loads((openvla_golden_dir / f"config_{case}.json").read_text())
        _check_case(model, _golden(openvla_golden_dir, case), cfg)


@pytest.mark.slow
def test_openvla_parity_full_vision_cases(openvla_golden_dir: Path, tmp_path: Path) -> None:
    """The real DINOv2-L/14-reg4 + SigLIP-So400m towers, ``full_vision`` then
    ``full_vision_action``. Slow: a 3 GB float32 folder is written and loaded (163 s for both
    cases on the shared 2-core machine), so it is outside the default run."""
    from conftest import write_openvla_case

    folder = write_openvla_case(openvla_golden_dir, "full_vision", tmp_path / "full_vision")
    model = OpenVLA.from_pretrained(folder, dtype=torch.float32)
    shutil.rmtree(folder)
    for case in ("full_vision", "full_vision_action"):
        if case == "full_vision_action":
            model = _with_action_rows_scaled(model, openvla_golden_dir, case)
        cfg = json.loads((openvla_golden_dir / f"config_{case}.json").read_text())
        _check_case(model, _golden(openvla_golden_dir, case), cfg)


def test_openvla_parity_call_forms_agree(small_model: OpenVLA, openvla_golden_dir: Path) -> None:
    """ids already ending in 29871 with the processor's one-shorter mask (what the official
    predict_action hands to generate), or with no mask: the same output as the eval's call."""
    model = small_model
    g = _golden(openvla_golden_dir, "small")
    runs = [
        model.forward_tokens(g["input_ids"], g["pixel_values"], g["processor_attention_mask"]),
        model.forward_tokens(g["input_ids"], g["pixel_values"]),
    ]
    for out in runs:
        assert torch.equal(out.generated_ids, g["generated_ids"])
        assert torch.equal(out.step_logits, runs[0].step_logits)
        torch.testing.assert_close(out.step_logits[0], g["step_logits"], **TOL)


def test_openvla_parity_detokenisation_probes(small_model: OpenVLA, openvla_golden_dir: Path) -> None:
    """Fixed ids through the official de-tokenisation + un-normalisation + gripper post-processing."""
    model = small_model
    g = _golden(openvla_golden_dir, "small")
    key = json.loads((openvla_golden_dir / "config_small.json").read_text())["unnorm_key"]
    from team_vla.models.openvla.tokens import detokenize

    bins, normalized = detokenize(g["detok_probe_ids"].numpy(), model.config.token_vocab_size, model.config.n_action_bins)
    np.testing.assert_array_equal(bins, g["detok_probe_bin_indices"].numpy())
    np.testing.assert_array_equal(normalized, g["detok_probe_normalized_actions"].numpy())
    actions = model.unnormalize_actions(normalized, key)
    np.testing.assert_allclose(actions, g["detok_probe_actions"].numpy(), rtol=0, atol=1e-12)
    env = np.stack([gripper_transform(a) for a in actions])
    np.testing.assert_allclose(env, g["detok_probe_env_actions"].numpy(), rtol=0, atol=1e-12)
