"""Parity with the official implementation on the golden vectors (``oft_golden/``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from team_vla.compress.layout import Role
from team_vla.models.openvla_oft import OpenVLAOFT
from team_vla.models.prismatic.recipe import recipe_tensor

TOL = dict(rtol=1e-4, atol=1e-4)  # the golden README's recommended float32 tolerance


def _run(model: OpenVLAOFT, g: dict[str, torch.Tensor]):
    return model.forward_tokens(g["input_ids"], g["pixel_values"], g["proprio"][None], g["attention_mask"])


def _check_case(model: OpenVLAOFT, g: dict[str, torch.Tensor]) -> None:
    out = _run(model, g)
    torch.testing.assert_close(out.projected_patch_embeddings, g["projected_patch_embeddings"], **TOL)
    torch.testing.assert_close(out.proprio_embedding, g["proprio_embedding"], **TOL)
    torch.testing.assert_close(out.final_hidden_states, g["final_hidden_states"], **TOL)
    torch.testing.assert_close(out.actions_hidden_states, g["actions_hidden_states"], **TOL)
    torch.testing.assert_close(out.normalized_actions[0], g["normalized_actions"], **TOL)
    actions = torch.from_numpy(model.unnormalize_actions(out.normalized_actions[0].numpy()))
    torch.testing.assert_close(actions, g["actions"].double(), **TOL)
    if "vision_features" in g:
        torch.testing.assert_close(out.vision_features, g["vision_features"], **TOL)
    else:
        torch.testing.assert_close(out.vision_features[:, ::32], g["vision_features_every32"], **TOL)
    # layer-0 input: per-position sums (exact zeros on the placeholders); sums of 256 values
    # differ from the official summation order by a few ulps of the sum.
    sums = out.inputs_embeds[0].sum(-1)
    torch.testing.assert_close(sums, g["inputs_embeds_row_sums"], rtol=1e-4, atol=5e-4)
    # integer facts (the case's own): sequence length, read-out span, counts
    n, readout = int(g["multimodal_seq_len"][0]), model.config.num_readout  # chunk x action_dim
    assert bool((out.inputs_embeds[0, n - 1 - readout : n - 1] == 0).all())  # the placeholders before the stop token
    layout = out.layout
    assert layout.seq_len == n
    start = int(g["readout_start"][0])
    assert torch.nonzero(layout.readout[0]).flatten().tolist() == list(range(start, start + readout))
    assert int(layout.count(Role.VISUAL, Role.PROPRIO)[0]) == int(g["num_patches_incl_proprio"][0])
    n_prompt = int(layout.count(Role.TEMPLATE, Role.INSTRUCTION)[0])
    assert n_prompt == int(g["num_prompt_tokens"][0])
    assert model.last_stats.seq_len_per_layer == [[n]] * model.config.text.num_hidden_layers
    assert set(model.last_stats.timings_ms) >= {"vision", "projector", "backbone", "head"}


def test_recipe_matches_weight_checks(golden_dir: Path) -> None:
    cfg = json.loads((golden_dir / "config_small.json").read_text())
    shapes = {(g, n): s for g in ("vla", "action_head", "proprio_projector") for n, s in cfg["state_dict"][g]}
    assert len(cfg["weight_checks"]) >= 12
    for key, chk in cfg["weight_checks"].items():
        group, _, name = key.rpartition(":")
        t = recipe_tensor(name, shapes[(group or "vla", name)])
        assert list(t.shape) == chk["shape"]
        assert abs(t.double().sum().item() - chk["sum"]) < 1e-6, key  # the same recipe in float64: exact but for the sum order
        assert t.flatten()[:4].tolist() == pytest.approx(chk["first4"], abs=1e-7)


def test_small_parity_float32(small_checkpoint: Path, golden_dir: Path) -> None:
    model = OpenVLAOFT.from_pretrained(small_checkpoint, dtype=torch.float32)
    _check_case(model, load_file(str(golden_dir / "small.safetensors")))


def test_small_ids_without_final_empty_piece(small_checkpoint: Path, golden_dir: Path) -> None:
    """The model appends 29871 itself, as the official predict_action does."""
    model = OpenVLAOFT.from_pretrained(small_checkpoint, dtype=torch.float32)
    g = load_file(str(golden_dir / "small.safetensors"))
    out = model.forward_tokens(g["input_ids"][:, :-1], g["pixel_values"], g["proprio"][None])
    torch.testing.assert_close(out.normalized_actions[0], g["normalized_actions"], **TOL)


def test_small_bfloat16_deviation(small_checkpoint: Path, golden_dir: Path) -> None:
    """bf16 cannot meet the float32 tolerance; bound and report the deviation."""
    model = OpenVLAOFT.from_pretrained(small_checkpoint, dtype=torch.bfloat16)
    g = load_file(str(golden_dir / "small.safetensors"))
    out = _run(model, g)
    assert out.normalized_actions.dtype == torch.bfloat16
    ref = g["normalized_actions"].double()
    got = out.normalized_actions[0].double()
    rel = ((got - ref).norm() / ref.norm()).item()
    mx = (got - ref).abs().max().item()
    ref_h = g["final_hidden_states"].double()
    rel_h = ((out.final_hidden_states.double() - ref_h).norm() / ref_h.norm()).item()
    print(f"\nbf16 vs golden float32 (small): normalized_actions rel L2 {rel:.3e} (max abs {mx:.3e}); "
          f"final_hidden_states rel L2 {rel_h:.3e}")
    # bf16 stores each activation to 2**-9 relative; over the small model's layers that is percents, a
    # wrong weight layout or missing scale is O(1)
    assert rel < 5e-2
    assert rel_h < 5e-2


@pytest.mark.slow  # real full-size towers: ~1 min on 2 cores; CI's slow pass runs it (README)
def test_full_vision_parity(golden_dir: Path, write_golden_case, tmp_path: Path) -> None:
    """Real DINOv2-L/14-reg4 + SigLIP-So400m towers: float32 parity, bf16 report.

    About 20 s on 2 cores with a 5 GB peak, so it stays in the default run (the brief's limit
    for the default run is about 60 s).
    """
    folder = write_golden_case("full_vision", tmp_path / "full_vision")
    g = load_file(str(golden_dir / "full_vision.safetensors"))
    model = OpenVLAOFT.from_pretrained(folder, dtype=torch.bfloat16)
    got = _run(model, g).normalized_actions[0].double()
    ref = g["normalized_actions"].double()
    rel = ((got - ref).norm() / ref.norm()).item()
    print(f"\nbf16 vs golden float32 (full_vision): normalized_actions rel L2 {rel:.3e} "
          f"(max abs {(got - ref).abs().max().item():.3e})")
    assert rel < 5e-2
    del model
    model = OpenVLAOFT.from_pretrained(folder, dtype=torch.float32)
    shutil.rmtree(folder)
    _check_case(model, g)
