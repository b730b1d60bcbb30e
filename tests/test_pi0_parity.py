"""pi0 / pi0.5 equal openpi's PyTorch port: golden actions, per-step velocities, intermediates.

Tolerances are the golden README's (float32, CPU): ``assert_close(rtol=2e-3, atol=2e-3)`` and
relative L2 <= 1e-4; every known mistake is off by >= 1e-2 relative. Integer and mask tensors
must match exactly. Each velocity is checked on its own from the stored ``x_t`` (no build-up).
"""

from __future__ import annotations

import json

import pytest
import torch

from team_vla.models.pi0 import Pi0, Pi0Config

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CASES = ["pi0_small", "pi05_small"]


def rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).norm() / b.double().norm())


def assert_golden(ours: torch.Tensor, ref: torch.Tensor, what: str) -> None:
    ours = ours.to(torch.float32)
    assert ours.shape == ref.shape, f"{what}: shape {tuple(ours.shape)} vs {tuple(ref.shape)}"
    torch.testing.assert_close(ours, ref, rtol=2e-3, atol=2e-3, msg=lambda m: f"{what}: {m}")
    assert rel_l2(ours, ref) <= 1e-4, f"{what}: relative L2 {rel_l2(ours, ref):.3g} > 1e-4"


@pytest.mark.parametrize("case", CASES)
def test_names_shapes_and_recipe_weights(pi0_golden, case: str) -> None:
    g = pi0_golden(case)
    ours = {k: list(v.shape) for k, v in g.model.state_dict().items()}
    assert ours == {n: s for n, s in g.meta["state_dict"]}
    sd = g.model.state_dict()
    for name, check in g.meta["weight_checks"].items():
        t = sd[name]
        assert t.double().sum().item() == pytest.approx(check["sum"], rel=1e-5, abs=1e-4), name
        assert t.flatten()[:4].tolist() == pytest.approx(check["first4"], abs=1e-7), name
    # the tied embedding is one tensor under two names
    pg = "paligemma_with_expert.paligemma."
    assert sd[pg + "lm_head.weight"].data_ptr() == sd[pg + "model.language_model.embed_tokens.weight"].data_ptr()


@pytest.mark.parametrize("case", CASES)
def test_actions_match_golden(pi0_golden, case: str) -> None:
    g = pi0_golden(case)
    actions = g.model.sample_actions(**g.inputs())
    assert_golden(actions, g.tensors["actions"], f"{case} actions")


@pytest.mark.parametrize("case", CASES)
def test_every_step_velocity_matches_golden(pi0_golden, case: str) -> None:
    g = pi0_golden(case)
    x = g.inputs()
    t = g.tensors
    with torch.inference_mode():
        cache = g.model.run_prefix(x["images"], x["image_masks"], x["tokens"], x["token_masks"])
        for k in range(t["timesteps"].shape[0]):
            v = g.model.denoise_step(cache, x["state"], t["x_t_steps"][k][None], t["timesteps"][k].expand(1))
            assert_golden(v[0], t["v_t_steps"][k], f"{case} v_t step {k}")


@pytest.mark.parametrize("case", CASES)
def test_intermediates_match_golden(pi0_golden, case: str) -> None:
    """SigLIP, projector, layout integers, every layer's K/V and the prefix output (valid rows)."""
    g = pi0_golden(case)
    x = g.inputs()
    t = g.tensors
    m = g.model
    with torch.inference_mode():
        assert_golden(m.vision(x["images"][0]), t["siglip_last_hidden_state"], "siglip")
        cache = m.run_prefix(
            x["images"], x["image_masks"], x["tokens"], x["token_masks"], drop_masked_slots=False, need_hidden=True
        )
        state, full_layout, _ = m.embed_prefix(
            x["images"], x["image_masks"], x["tokens"], x["token_masks"], drop_masked_slots=False
        )
        suffix = m.embed_suffix(x["state"], t["x_t_steps"][0][None], t["timesteps"][0].expand(1))[0]
    assert_golden(cache.image_tokens[0], t["image_embeddings"], "image_embeddings")
    assert torch.equal(full_layout.valid.to(torch.uint8), t["prefix_pad_masks"])
    assert torch.equal(state.position_ids, t["prefix_position_ids"])
    assert torch.equal(cache.suffix_start[0] + torch.arange(g.config.suffix_len), t["suffix_position_ids"][0])
    assert_golden(state.hidden, t["prefix_embs"], "prefix_embs")
    assert_golden(suffix[0], t["suffix_embs_steps"][0], "suffix_embs step 0")
    valid = t["prefix_pad_masks"][0].bool()
    keys, values = t["prefix_kv_keys"], t["prefix_kv_values"]
    assert len(cache.kv) == keys.shape[0]
    for layer, kv in enumerate(cache.kv):
        assert_golden(kv.key[0][:, valid], keys[layer, 0][:, valid], f"K layer {layer}")
        assert_golden(kv.value[0][:, valid], values[layer, 0][:, valid], f"V layer {layer}")
    assert_golden(cache.hidden[0][valid], t["prefix_last_hidden_state"][0][valid], "prefix_last_hidden_state")


@pytest.mark.parametrize("case", CASES)
def test_time_grid_and_euler_reconstruction(pi0_golden, case: str) -> None:
    """Our float32 loop visits the golden's times exactly; the last step is one Euler update."""
    from team_vla.models.pi0.model import euler_sample

    g = pi0_golden(case)
    seen: list[float] = []
    euler_sample(lambda x, tt: (seen.append(float(tt[0])), torch.zeros_like(x))[1], torch.zeros(1, 2, 3), 10)
    assert torch.tensor(seen, dtype=torch.float32).equal(g.tensors["timesteps"])
    t = g.tensors
    assert torch.equal(t["x_t_steps"][9] + torch.tensor(-0.1) * t["v_t_steps"][9], t["actions"][0])


@pytest.mark.parametrize("case", CASES)
def test_bfloat16_deviation_is_small(pi0_golden, case: str, capsys: pytest.CaptureFixture[str]) -> None:
    """openpi's bf16 policy (norms, SigLIP embeddings and heads stay float32) vs the float32 golden."""
    g = pi0_golden(case)
    m = Pi0.random(g.config, seed=0, fast=False, dtype=torch.bfloat16)
    sd = dict(m.named_parameters())
    assert sd["action_in_proj.weight"].dtype == torch.float32
    assert sd["paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.up_proj.weight"].dtype == torch.bfloat16
    actions = m.sample_actions(**g.inputs())
    err = rel_l2(actions, g.tensors["actions"])
    with capsys.disabled():
        print(f"\n[{case}] bfloat16 vs float32 golden: relative L2 {err:.3g}, "
              f"max abs {(actions - g.tensors['actions']).abs().max().item():.3g}")
    # Bounds near what this CPU measures (pi0_small 0.069, pi05_small 0.0031; docs/history.md),
    # so a precision regression shows; and far above float32's 6e-6 / 2e-7, so bf16 really ran.
    bound = {"pi0_small": 0.085, "pi05_small": 0.004}[case]
    assert 1e-4 < err < bound, f"bf16 deviates by relative L2 {err:.3g} (expected in (1e-4, {bound}))"


@pytest.mark.parametrize("variant", ["pi0_full", "pi05_full"])
def test_full_size_names_and_shapes_on_meta(pi0_golden_dir, variant: str) -> None:
    full = json.loads((pi0_golden_dir / "names_shapes_full.json").read_text())[variant]
    config = Pi0Config.pi05() if variant == "pi05_full" else Pi0Config.pi0()
    with torch.device("meta"):
        model = Pi0(config)
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert ours == {n: s for n, s in full["state_dict"]}
    assert len(ours) == full["n_tensors_state_dict"]
    assert sum(p.numel() for p in model.parameters()) == full["param_counts"]["total_unique"]
    model.apply_dtype(torch.bfloat16)
    f32 = sorted(n for n, p in model.named_parameters() if p.dtype == torch.float32)
    assert f32 == sorted(full["dtypes_when_dtype_bfloat16"]["float32"])
